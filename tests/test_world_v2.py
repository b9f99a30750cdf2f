"""tests for the NAVSIM v2 inputs of the synthetic world (world.py, data.py): traffic lights on the junction
connectors, the ego's 2 Hz past, the test split's scenes 0.5 s earlier, and anchor targets with --data.metric v2.

    python -m pytest -q tests/test_world_v2.py
"""
import pickle
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import data  # noqa: E402
import scorer  # noqa: E402
from pdm.simulation import wrap  # noqa: E402
import world  # noqa: E402

NO_CAMERA = SimpleNamespace(image_hw=None, bev_hw=(64, 128), bev_res=0.5)
WITH_CAMERA = SimpleNamespace(image_hw=(32, 128), bev_hw=(32, 64), bev_res=1.0)


def seeds_of(family, n, start=0):
    """The first n seeds [0, 9, i, 0] whose scene is of this family (the family is the scene's first draw)."""
    names, p = list(world.FAMILIES), np.array(list(world.FAMILIES.values()))
    out, i = [], start
    while len(out) < n:
        if str(np.random.default_rng([0, 9, i, 0]).choice(names, p=p / p.sum())) == family:
            out.append(i)
        i += 1
    return out


def scene(i, cfg=NO_CAMERA, previous=False):
    return world.build_scene(cfg, np.random.default_rng([0, 9, i, 0]), f"s{i}", previous=previous)


def to_current(poses, frame):
    """Poses (..., 3) given in `frame` (x, y, heading in the current frame) -> the current frame."""
    c, s = np.cos(frame[2]), np.sin(frame[2])
    x, y = poses[..., 0], poses[..., 1]
    return np.stack([frame[0] + c * x - s * y, frame[1] + s * x + c * y, wrap(poses[..., 2] + frame[2])], -1)


@pytest.fixture(scope="module")
def red_scenes():
    return [scene(i) for i in seeds_of("red_light", 6)]


def test_lights_on_every_connector_ego_red_cross_off_route(red_scenes):
    """A red-light scene: every junction connector has a light (its own polygon), the ego's route connectors are red
    in all 11 keyframes, the crossing axis' connectors are green then (its traffic flows) and off the route."""
    for s in red_scenes:
        c = s["metric_cache"].validate()
        lanes = dict(zip(c.lane_ids, c.lane_polygons))
        connectors = {i for i in c.lane_ids if i.startswith("c_")}
        assert set(c.light_lane_ids) == connectors and c.light_red.shape == (len(connectors), 11)
        for i, poly, red in zip(c.light_lane_ids, c.light_polygons, c.light_red):
            assert np.array_equal(poly, lanes[i])
            arm = i[2]                                                   # c_<arm><lane>_<arm><lane>
            assert red.all() if arm in "EW" else not red.any()            # the ego approaches from W
            if arm in "NS":
                assert i not in c.route_lane_ids                          # crossing traffic is never on our route
        on_route = [i for i in c.light_lane_ids if i in c.route_lane_ids]
        assert on_route and all(c.light_red[c.light_lane_ids.index(i)].all() for i in on_route)


def test_red_light_expert_scores_tlc_one_and_running_it_zero(red_scenes):
    """The expert stops before the line: TLC = 1; a plan along the route centerline through the junction (40 m
    at 10 m/s) touches the red connector: TLC = 0."""
    ran = 0
    for s in red_scenes:
        c = s["metric_cache"]
        c.reference = scorer.pdm_closed(c)
        r = scorer.score(c, s["expert"][None], version="v2")
        assert r.traffic_light_compliance[0] == 1
        cl = c.centerline[c.centerline[:, 0] >= 0]
        d = np.r_[0, np.cumsum(np.hypot(*np.diff(cl[:, :2], axis=0).T))]
        s_plan = 10.0 * 0.5 * np.arange(1, 9)
        if d[-1] < s_plan[-1]:
            continue
        run = np.stack([np.interp(s_plan, d, cl[:, k]) for k in range(3)], -1)
        assert scorer.score(c, run[None], version="v2").traffic_light_compliance[0] == 0
        ran += 1
    assert ran >= 3


def test_green_junction_lights_off_route_red():
    """A green junction: the route connectors' light is green, the crossing axis is red; TLC = 1 for the expert."""
    for i in seeds_of("junction", 3):
        s = scene(i)
        c = s["metric_cache"]
        red = {i: r for i, r in zip(c.light_lane_ids, c.light_red)}
        assert all(not red[i].any() for i in c.route_lane_ids if i in red)
        assert any(r.all() for r in red.values())                         # somebody waits
        c.reference = scorer.pdm_closed(c)
        assert scorer.score(c, s["expert"][None], version="v2").traffic_light_compliance[0] == 1


def test_roads_have_no_lights():
    s = scene(seeds_of("cruise", 1)[0])
    c = s["metric_cache"].validate()
    assert c.light_lane_ids == [] and c.light_red.shape == (0, 11)


def test_past_is_the_experts_history():
    """past_ego_states (3, 7): the expert at -1.5, -1.0, -0.5 s: its poses are ego_history[:3]; consecutive states
    are 0.5 s of driving apart (displacement = the mean of the two speeds * 0.5 s, within 0.1 m: the IDM's 0.25 s steps);
    body-frame velocity and acceleration as the current ego's (vy = 0)."""
    for i in range(12):
        s = scene(i)
        past, hist = s["metric_cache"].past_ego_states, s["ego_history"]
        assert past.shape == (3, 7) and np.allclose(past[:, :3], hist[:3], atol=1e-12)
        states = np.concatenate([past, s["metric_cache"].ego[None]])
        step = np.hypot(*np.diff(states[:, :2], axis=0).T)
        assert np.allclose(step, 0.25 * (states[:-1, 3] + states[1:, 3]), atol=0.1), (i, step, states[:, 3])
        assert (states[:, 3] >= 0).all() and (states[:, 4] == 0).all()


def test_previous_frame_is_the_same_world_half_a_second_earlier():
    """The scene at -0.5 s: its ego is past_ego_states[-1] (pose = ego_history[2]); its expert, seen from the
    current frame, starts at the current pose and follows the current expert; every object's box at its keyframe
    1 (t = 0) is the current keyframe 0 and moving vehicles were behind it; the map is the same map. The current
    frame is bit-identical with and without it (no rng draw)."""
    moved = 0
    for i in list(range(6)) + seeds_of("red_light", 1):
        s, plain = scene(i, WITH_CAMERA, previous=True), scene(i, WITH_CAMERA)
        for k in plain:
            assert pickle.dumps(plain[k]) == pickle.dumps(s[k]), k
        p, c = s["previous"], s["metric_cache"]
        pc, frame = p["metric_cache"].validate(), c.past_ego_states[-1]
        assert np.allclose(frame[:3], s["ego_history"][2], atol=1e-12)
        assert np.allclose(pc.ego[3:], frame[3:]) and np.allclose(p["velocity"][0], frame[3])
        assert np.allclose(p["acceleration"], frame[5:7])
        ahead = to_current(p["expert"], frame)
        assert np.allclose(ahead[0], 0, atol=1e-9) and np.allclose(ahead[1:], s["expert"][:-1], atol=1e-9)
        assert np.allclose(to_current(p["ego_history"][1:], frame), s["ego_history"][:3], atol=1e-9)
        now = dict(zip(c.obj_tokens, c.obj_boxes))
        for tok, box in zip(pc.obj_tokens, pc.obj_boxes):
            if tok not in now:
                continue
            assert np.allclose(to_current(box[1, :3], frame), now[tok][0, :3], atol=1e-9), tok
            back = to_current(box[0, :3], frame)[:2] - now[tok][0, :2]
            h, v = now[tok][0, 2], np.hypot(*now[tok][0, 5:7])
            if v > 1.0:
                assert back @ [np.cos(h), np.sin(h)] < -0.3 * v
                moved += 1
        assert set(pc.lane_ids) == set(c.lane_ids) and pc.light_lane_ids == c.light_lane_ids
        assert np.array_equal(pc.light_red, c.light_red)
        for a, b in zip(pc.lane_polygons, c.lane_polygons):
            assert np.allclose(to_current(np.c_[a, np.zeros(len(a))], frame)[:, :2], b, atol=1e-9)
        assert p["camera"].shape == s["camera"].shape and p["bev"].shape == s["bev"].shape
        assert p["command"].sum() == 1 and p["token"] == s["token"] + "_prev"
        assert pc.past_ego_states.shape == (3, 7)
    assert moved >= 5


def test_cache_metric_v2_and_previous_frames_only_in_test(tmp_path):
    """--data.metric v2: S*_sim are the v2 sub-scores (human filter with the expert) mapped onto the five heads;
    the test split has its scenes 0.5 s earlier (arrays, Scenes with PDM-Closed), train and val have none."""
    cfg = data.DataConfig(root=str(tmp_path / "v2"), n_train=6, n_val=2, n_test=3, anchor_sizes=(8,),
                          image_hw=(32, 128), bev_hw=(32, 64), bev_res=1.0, workers=1, metric="v2")
    root = data.build_cache(cfg, n_anchors=8)
    A = data.load_anchors(root, 8)
    for split in ("train", "val", "test"):
        S, scenes = data.load_targets(root, split, 8), data.load_scenes(root, split)
        for sc, s in zip(scenes, S):
            r = scorer.score(sc.metric_cache, A, version="v2", human=sc.expert)
            v2 = r.subscores()
            assert np.array_equal(s, data.heads_from_v2(v2)) and np.all((s >= 0) & (s <= 1))
            assert np.array_equal(s[:, 1], (v2[:, 1] * v2[:, 2] * v2[:, 3]).astype(np.float32))
            assert (sc.previous is not None) == (split == "test")
        if split == "test":
            prev = data.SceneDataset(root, split, previous=True)
            item, now = prev[0], data.SceneDataset(root, split)[0]
            assert item["camera"].shape == now["camera"].shape and not np.array_equal(item["camera"], now["camera"])
            assert np.allclose(item["expert"].numpy(), scenes[0].previous.expert)
            assert scenes[0].previous.metric_cache.reference.shape == (8, 3)
            assert np.array_equal(scenes[0].previous.camera, prev.camera[0])
        else:
            with pytest.raises(data.CacheError, match="0.5 s earlier"):
                data.SceneDataset(root, split, previous=True)
    v1 = data.anchor_targets(scenes[0].metric_cache, A)                   # the default stays v1.1's five
    assert np.array_equal(v1, scorer.score(scenes[0].metric_cache, A).subscores().astype(np.float32))
