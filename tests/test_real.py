"""real.py: OpenScene round trip (synthetic scenes exported as OpenScene logs and read back), malformed logs, the
restricted unpickler, missing-NAVSIM errors, TransFuser camera stitching, and the real logs in ../shared/real (AV2 and
ScenarioNet nuScenes; skipped when absent): sample counts, frames checked against the raw files, the recording car as the
ego, expert NC = DAC = 1."""
import dataclasses
import importlib.util
import os
import pickle
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
import data  # noqa: E402
import evaluate  # noqa: E402
import world as world_lib  # noqa: E402
import real  # noqa: E402
import scorer  # noqa: E402

REAL = REPO.parent / "shared" / "real"
CFG = data.DataConfig(image_hw=None)


# ------------------------------------------------------------------------------------------------ OpenScene exporter
def export_log(scenes, log_name="synthetic_log", origin=(664_000.0, 3_997_000.0, 0.7), t0_us=1_600_000_000_000_000):
    """Data.Scenes -> one OpenScene-format log (14 frames per scene, concatenated), following the OpenScene log format NAVSIM reads (navsim/common/dataloader.py).
    Each scene is placed at its own global pose; frames 12, 13 (4.5, 5.0 s) continue the expert at constant
    velocity; frames 3..13 carry the objects of keyframes 0..10 in their own ego frame. -> (frames, {token: map})."""
    frames, maps = [], {}
    for n, s in enumerate(scenes):
        p0 = np.array([origin[0] + 500.0 * n, origin[1] - 70.0 * n, origin[2] + 0.9 * n])
        loc = np.concatenate([s.ego_history, s.expert, s.expert[-1] + np.outer([1, 2], s.expert[-1] - s.expert[-2])])
        world = real.to_global(loc, p0)                                              # (14, 3)
        c = s.metric_cache
        for k in range(14):
            pose, j = world[k], k - 3
            m = np.flatnonzero(c.obj_present[:, j]) if 0 <= j < 11 else np.zeros(0, int)
            b = c.obj_boxes[m, j] if len(m) else np.zeros((0, 7))
            lb = world_lib.to_local(real.to_global(b[:, :3], p0), pose)                  # -> this frame's ego frame
            frames.append(dict(
                token=s.token if j == 0 else f"{s.token}_f{k}", frame_idx=len(frames), log_name=log_name,
                timestamp=t0_us + 500_000 * len(frames), log_token=log_name, scene_name=f"scene_{n}",
                scene_token=f"scene_{n}", map_location="synthetic", roadblock_ids=["rb_0"], vehicle_name="sim",
                ego2global_translation=np.r_[pose[:2], 0.0], driving_command=np.asarray(s.command, np.float64),
                ego2global_rotation=np.r_[np.cos(pose[2] / 2), 0.0, 0.0, np.sin(pose[2] / 2)],
                ego_dynamic_state=np.r_[s.velocity, s.acceleration] if j == 0 else np.zeros(4),
                anns=dict(gt_boxes=np.c_[lb[:, :2], np.zeros(len(m)), b[:, 3:5], np.full(len(m), 1.5), lb[:, 2]],
                          gt_names=np.array([c.obj_types[i] for i in m], dtype=object),
                          gt_velocity_3d=np.c_[real.rotate(real.rotate(b[:, 5:7], p0[2]), -pose[2]), np.zeros(len(m))],
                          track_tokens=np.array([c.obj_tokens[i] for i in m], dtype=object))))
        g = lambda p: real.to_global(np.asarray(p, np.float64), p0)
        maps[s.token] = real._map_dict(
            drivable=[g(p) for p in c.drivable_polygons], drivable_types=list(c.drivable_types),
            lanes=[g(p) for p in c.lane_polygons], lane_ids=list(c.lane_ids),
            lane_centers=[g(np.c_[p, np.zeros(len(p))]) for p in c.lane_polygons], centerline=g(c.centerline),
            route_lane_ids=list(c.route_lane_ids), speed_limit=c.speed_limit,
            red_lights=[g(p) for p in c.red_light_polygons])
    return frames, maps


@pytest.fixture(scope="module")
def synthetic():
    scenes = [data.build_scene(CFG, np.random.default_rng([7, i]), f"tok{i:02d}") for i in range(3)]
    frames, maps = export_log(scenes)
    return scenes, frames, maps


def test_openscene_round_trip(synthetic, tmp_path):
    scenes, frames, maps = synthetic
    path = tmp_path / "synthetic_log.pkl"
    path.write_bytes(pickle.dumps(frames))
    windows = real.scene_windows(real.read_log(path))
    assert [t for t, _ in windows] == [s.token for s in scenes]              # SceneFilter: token = frame index 3
    assert len(real.scene_windows(frames, frame_interval=1)) == len(frames) - 13
    assert [t for t, _ in real.scene_windows(frames, tokens={"tok01"})] == ["tok01"]
    for (token, w), s in zip(windows, scenes):
        got = real.scene_from_window(token, w, CFG, real.static_maps(maps))
        for field in ("ego_history", "expert", "velocity", "acceleration", "command"):
            d = np.asarray(getattr(got, field), np.float64) - getattr(s, field)
            if d.ndim == 2:
                d[:, 2] = real.wrap(d[:, 2])
            np.testing.assert_allclose(d, 0, atol=1e-6, err_msg=field)
        a, b = got.metric_cache, s.metric_cache
        order = [b.obj_tokens.index(t) for t in a.obj_tokens]
        assert sorted(a.obj_tokens) == sorted(b.obj_tokens) and [b.obj_types[i] for i in order] == a.obj_types
        np.testing.assert_array_equal(a.obj_present, b.obj_present[order])
        d = a.obj_boxes - b.obj_boxes[order]
        d[..., 2] = real.wrap(d[..., 2])                                      # headings equal modulo 2 pi
        np.testing.assert_allclose(d, 0, atol=1e-6)
        np.testing.assert_allclose(a.centerline, b.centerline, atol=1e-6)
        np.testing.assert_allclose(a.ego, b.ego, atol=1e-9)
        ref = scorer.pdm_closed(b)
        np.testing.assert_allclose(a.reference, ref, atol=1e-4)              # same map, objects -> same PDM-Closed
        ra, rb = (scorer.score(c, np.stack([s.expert, ref])) for c in (a, b))
        np.testing.assert_allclose(ra.score, rb.score, atol=1e-6)
        assert got.bev.shape == tuple(CFG.bev_hw) and got.camera is None


def test_navsim_source_and_token_lists(synthetic, tmp_path):
    """load_source("navsim") reads navsim_logs/<split>/*.pkl; build_cache writes them for data.SceneDataset."""
    scenes, frames, maps = synthetic
    (tmp_path / "navsim_logs" / "test").mkdir(parents=True)
    (tmp_path / "navsim_logs" / "test" / "log.pkl").write_bytes(pickle.dumps(frames))
    (tmp_path / "navtest.yaml").write_text("_target_: x\nframe_interval: 1\ntokens:\n  - tok02\n  - 'tok00'\n"
                                           "log_names:\n  - log\n")
    assert real.read_tokens(tmp_path / "navtest.yaml") == {"tok00", "tok02"}
    got = real.load_source("navsim", tmp_path, "test", CFG, tokens=tmp_path / "navtest.yaml", frame_interval=1,
                           provider=real.static_maps(maps))
    assert [s.token for s in got] == ["tok00", "tok02"] and all(s.family == "navsim-synthetic" for s in got)
    cfg = data.DataConfig(root=str(tmp_path / "cache"), image_hw=None, anchor_sizes=(4,))
    root = real.build_cache("navsim", tmp_path, cfg, {"train": dict(split="test"), "test": dict(split="test", tokens=
                            tmp_path / "navtest.yaml")}, n_anchors=4, provider=real.static_maps(maps))
    assert len(data.SceneDataset(root, "train", 4)) == 3 and len(data.load_scenes(root, "test")) == 2
    np.testing.assert_allclose(np.load(root / "anchors_4.npy").shape, (4, 8, 3))      # fitted on the train split
    if importlib.util.find_spec("nuplan") is None:
        with pytest.raises(RuntimeError, match="pip install"):
            real.load_source("navsim", tmp_path, "test", CFG)                          # no nuPlan: one-line error


@pytest.mark.parametrize("breakage, expect", [
    (lambda f: f[5].pop("ego2global_translation"), "frame 5 (token tok00_f5): missing key 'ego2global_translation'"),
    (lambda f: f[2].update(ego_dynamic_state=np.zeros(3)), "frame 2 (token tok00_f2): ego_dynamic_state has shape"),
    (lambda f: f[4]["anns"].update(gt_boxes=np.zeros((len(f[4]["anns"]["gt_names"]), 6))), "frame 4 (token tok00_f4): anns.gt_boxes has shape ("),
    (lambda f: f[9]["anns"].pop("track_tokens"), "frame 9 (token tok00_f9): missing key 'anns.track_tokens'"),
    (lambda f: f.pop(7), "frame 7 (token tok00_f8): frame gap of 1.00 s"),
])
def test_malformed_logs_name_log_and_frame(synthetic, tmp_path, breakage, expect):
    frames = [dict(f, anns=dict(f["anns"])) for f in synthetic[1]]
    breakage(frames)
    path = tmp_path / "broken_log.pkl"
    path.write_bytes(pickle.dumps(frames))
    with pytest.raises(real.LogFormatError) as e:
        real.read_log(path)
    assert str(path) in str(e.value) and expect in str(e.value)


def test_restricted_unpickler(tmp_path):
    ok = {"a": np.arange(3.0), "b": [np.float32(1)], "c": "x"}
    (tmp_path / "ok.pkl").write_bytes(pickle.dumps(ok))
    np.testing.assert_array_equal(real.safe_load(tmp_path / "ok.pkl", real.OPENSCENE_GLOBALS)["a"], ok["a"])
    for obj in (os.system, Path("x"), {"inner": pickle.loads}):
        (tmp_path / "evil.pkl").write_bytes(pickle.dumps(obj))
        with pytest.raises(pickle.UnpicklingError, match="blocked global"):
            real.safe_load(tmp_path / "evil.pkl")
    with pytest.raises(real.LogFormatError, match="not a readable OpenScene log"):
        real.read_log(tmp_path / "evil.pkl")


def test_missing_navsim_gives_one_line_error(tmp_path):
    if importlib.util.find_spec("navsim") is not None:
        pytest.skip("navsim is installed")
    calls = (lambda: real.nuplan_maps(str(tmp_path)), lambda: real.metric_cache_maps(tmp_path),
             lambda: evaluate.write_submission(tmp_path / "s.pkl", ["t"], np.zeros((1, 8, 3)), "t", "a", "e", "i", "c"))
    for call in calls:
        with pytest.raises((RuntimeError, SystemExit)) as e:
            call()
        msg = str(e.value)
        assert "\n" not in msg and "pip install" in msg and "navsim" in msg and "NUPLAN_MAPS_ROOT" in msg


def test_missing_pyarrow_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow.feather", None)                 # import -> ImportError
    with pytest.raises(RuntimeError, match="^reading Argoverse 2 feather files needs pyarrow: pip install pyarrow$"):
        real.load_av2(REAL / "av2" / "any", CFG)


def test_transfuser_camera_stitch(tmp_path):
    """Crops L0[28:-28, 416:-416] | F0[28:-28] | R0[28:-28, 416:-416] (1088 + 1920 + 1088 columns), then resize."""
    cams = {}
    for cam, colour in (("CAM_L0", (0, 0, 200)), ("CAM_F0", (0, 200, 0)), ("CAM_R0", (200, 0, 0))):   # BGR
        img = np.zeros((1080, 1920, 3), np.uint8)
        img[:, 416:-416] = colour
        img[:28], img[-28:] = 255, 255                                         # must be cropped away
        cv2.imwrite(str(tmp_path / f"{cam}.png"), img)
        cams[cam] = {"data_path": f"{cam}.png"}
    strip = real.stitch_cameras({"cams": cams, "log_name": "l", "token": "t"}, tmp_path, (64, 256))
    assert strip.shape == (64, 256, 3) and strip.max() < 255
    left, front, right = round(256 * 1088 / 4096), round(256 * 1920 / 4096), round(256 * 1088 / 4096)
    np.testing.assert_array_equal(strip[:, 2:left - 2].reshape(-1, 3).max(0), [200, 0, 0])   # RGB: L0 red
    assert (strip[:, left + 30:left + front - 30, 1] == 200).all()                       # F0 green in the middle
    assert (strip[:, left + 2:left + 20] == 0).all()                                     # F0's own dark border
    np.testing.assert_array_equal(strip[:, -right + 2:-2].reshape(-1, 3).max(0), [0, 0, 200])
    with pytest.raises(FileNotFoundError, match="sensor blob"):
        real.stitch_cameras({"cams": {**cams, "CAM_F0": {"data_path": "nope.jpg"}}, "log_name": "l", "token": "t"},
                            tmp_path, (64, 256))


# ------------------------------------------------------------------------------------------------ real logs
needs_real = pytest.mark.skipif(not (REAL / "av2").is_dir(), reason=f"real logs not found at {REAL}")


@pytest.fixture(scope="module")
def real_scenes():
    av2 = real.load_av2(next((REAL / "av2").iterdir()), CFG)
    nus = {n: real.load_scenarionet(REAL / "nuscenes_scenarionet" / f"sd_nuscenes_v1.0-mini_scene-{n}.pkl", CFG)
           for n in ("0103", "0553")}
    return av2, nus


@needs_real
def test_real_sample_counts_and_frames(real_scenes):
    av2, nus = real_scenes
    # 19 AV2 samples with a 5 s window; nuScenes 5 s clean: 0103 26, 0553 28 (no fall-back steps reached)
    assert len(av2) == 19 and len(nus["0103"]) == 26 and len(nus["0553"]) == 28
    # independent transcription of the local-frame transform on the raw ScenarioNet file, sample i = 40
    sd = real.safe_load(REAL / "nuscenes_scenarionet" / "sd_nuscenes_v1.0-mini_scene-0103.pkl")
    st = sd["tracks"]["ego"]["state"]
    (x0, y0), psi0 = st["position"][40, :2], st["heading"][40]
    x, y, psi = st["position"][45:81:5, 0], st["position"][45:81:5, 1], st["heading"][45:81:5]
    dx, dy = x - x0, y - y0
    want = np.stack([np.cos(psi0) * dx + np.sin(psi0) * dy, -np.sin(psi0) * dx + np.cos(psi0) * dy,
                     np.arctan2(np.sin(psi - psi0), np.cos(psi - psi0))], 1)
    s = next(s for s in nus["0103"] if s.token.endswith("-040"))
    np.testing.assert_allclose(s.expert, want, atol=1e-9)
    np.testing.assert_allclose(s.ego_history[-1], 0, atol=1e-12)
    assert np.allclose([s.expert for s in nus["0553"]], 0, atol=0.05)           # parked ego
    for s in av2 + nus["0103"]:
        c = s.metric_cache
        assert s.camera is None and s.bev.shape == tuple(CFG.bev_hw) and (s.bev == 1).mean() > 0.05
        assert c.reference.shape == (8, 3) and len(c.drivable_polygons) and len(c.lane_polygons)
        assert set(c.obj_types) <= set(scorer.OBJECT_TYPES) and np.abs(np.diff(s.ego_history[:, 0])).max() < 10
    # AV2 boxes in the city frame: a static bollard keeps its t0-frame position across keyframes to < 0.3 m
    c = av2[10].metric_cache
    static = [m for m, t in enumerate(c.obj_types) if t == "barrier" and c.obj_present[m].all()]
    assert static and max(np.ptp(c.obj_boxes[m, :, :2], axis=0).max() for m in static) < 0.3


@needs_real
def test_real_expert_scores(real_scenes):
    """Real drivers rarely crash or leave the road. The ego is the car that recorded the log (README, "Real data":
    AV2 Ford Fusion 4.869 x 1.852 m; nuScenes Renault Zoe 4.084 x 1.730 m, whose length and width ScenarioNet swaps).
    The logged expert footprint is clear in every pose (the README's independent check); under the scorer (LQR
    re-simulation) the expert scores NC = DAC = 1 on every sample of AV2 + scenes 0103, 0553 but one: 0103-130, where a
    car's annotation ends at t = 0 and NAVSIM freezes such a single-keyframe track in all frames (metric_cache_processor.py,
    _interpolate_gt_observation). The
    full-set rate is printed by `python evaluate.py --source real`. Constant Velocity scores clearly below the expert where the ego
    moves (parked, both plans stand still)."""
    av2, nus = real_scenes
    scenes = av2 + nus["0103"] + nus["0553"]
    sd = real.safe_load(REAL / "nuscenes_scenarionet" / "sd_nuscenes_v1.0-mini_scene-0103.pkl")
    size = sd["tracks"]["ego"]["state"]["length"][0, 0], sd["tracks"]["ego"]["state"]["width"][0, 0]
    assert np.allclose(size, (1.73, 4.08), atol=0.01)                              # the swap is in the file
    for s in scenes:
        c = s.metric_cache
        want = (4.869, 1.852, 1.339, 2.850) if s.family == "av2" else (4.084, 1.730, 1.385, 2.588)
        assert (c.ego_length, c.ego_width, c.ego_rear_axle_to_center, c.ego_wheel_base) == want
        assert evaluate.footprint_ok(s).all()
    cv = lambda s: np.stack([np.arange(1, 9) * 0.5 * np.hypot(*s.velocity), np.zeros(8), np.zeros(8)], 1)
    res = [scorer.score(s.metric_cache, np.stack([s.expert, cv(s)])) for s in scenes]
    bad = [s.token for s, r in zip(scenes, res) if r.no_at_fault_collisions[0] < 1 or r.drivable_area_compliance[0] < 1]
    assert bad == ["nus-scene-0103-130"], bad
    s = scenes[[s.token for s in scenes].index(bad[0])]
    many = s.metric_cache.obj_present.sum(1) > 1                                   # without single-keyframe tracks
    clean = dataclasses.replace(s.metric_cache, obj_present=s.metric_cache.obj_present & many[:, None])
    assert scorer.score(clean, s.expert[None]).no_at_fault_collisions[0] == 1
    moving = [r.score for s, r in zip(scenes, res) if "0553" not in s.token]      # 0553's ego is parked
    human, const = np.mean(moving, axis=0)
    assert human > const + 0.05, (human, const)


@needs_real
def test_real_log_notes(real_scenes):
    """The lines under evaluate.py's real-log table, on a few AV2 samples: the human's NC = DAC = 1 rate, the
    recording car and the logged footprint check per source."""
    scenes = real_scenes[0][:3]
    human = [scorer.score(s.metric_cache, s.expert[None]) for s in scenes]
    lines = evaluate.real_log_notes(scenes, human, {"Human": np.array([r.score[0] for r in human])})
    assert lines[0] == "Human NC = 1 and DAC = 1: 3/3 = 100.0% of samples"
    assert "av2 (3 samples; ego 4.869 x 1.852 m" in lines[1] and "clear of objects in 24/24 poses" in lines[1]


def test_build_cache_feeds_the_dataset(tmp_path):
    if not (REAL / "av2").is_dir():
        pytest.skip(f"real logs not found at {REAL}")
    anchors = tmp_path / "anchors"
    anchors.mkdir()
    straight = np.stack([np.stack([np.arange(1, 9) * v, np.zeros(8), np.zeros(8)], 1) for v in np.linspace(0, 7, 16)])
    np.save(anchors / "anchors_16.npy", straight)                             # 16 straight anchors, 0..14 m/s
    cfg = data.DataConfig(root=str(tmp_path / "real"), image_hw=None, anchor_sizes=(16,), workers=1)
    root = real.build_cache("av2", REAL, cfg, anchors_root=anchors, n_anchors=16)
    scenes = data.load_scenes(root, "test")
    assert len(scenes) == 19 and scenes[0].metric_cache.reference is not None
    ds = data.SceneDataset(root, "test", n_anchors=16)
    item = ds[3]
    assert set(item) >= {"bev", "status", "expert", "S_star", "index"} and "camera" not in item
    assert item["S_star"].shape == (16, 5) and np.allclose(item["expert"].numpy(), scenes[3].expert, atol=1e-6)
    r = scorer.score(scenes[3].metric_cache, straight)                        # targets = the scorer on those anchors
    np.testing.assert_allclose(item["S_star"][:, 0].numpy(), r.no_at_fault_collisions, atol=1e-6)
    np.testing.assert_allclose(item["S_star"][:, 2].numpy(), r.ego_progress, atol=1e-6)
    assert real.build_cache("av2", REAL, cfg, anchors_root=anchors, n_anchors=16) == root   # cached: no reload
