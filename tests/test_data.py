"""tests for data.py and world.py: determinism, NAVSIM conventions, sensors, metric caches, anchors, cache integrity.

    python -m pytest -q tests/test_data.py
"""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import data  # noqa: E402
import scorer  # noqa: E402
import world  # noqa: E402

TINY = dict(n_train=16, n_val=4, n_test=6, anchor_sizes=(8, 16), shard_size=10)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Two builds of the same tiny config, one with 1 worker and one with 2."""
    roots = []
    for w in (1, 2):
        cfg = data.DataConfig(root=str(tmp_path_factory.mktemp(f"w{w}")), workers=w, **TINY)
        roots.append(data.build_cache(cfg, n_anchors=16))
    return cfg, roots


def test_deterministic_and_independent_of_workers(tiny):
    cfg, (a, b) = tiny
    for split in ("train", "val", "test"):
        da, db = data.SceneDataset(a, split, 16), data.SceneDataset(b, split, 16)
        for k in ("camera", "bev", "status", "expert", "S_star"):
            assert np.array_equal(getattr(da, k), getattr(db, k)), (split, k)
    assert np.array_equal(data.load_anchors(a, 16), data.load_anchors(b, 16))
    s1 = data.build_scene(cfg, np.random.default_rng([0, 9, 1, 0]), "x")
    s2 = data.build_scene(cfg, np.random.default_rng([0, 9, 1, 0]), "x")
    assert np.array_equal(s1.camera, s2.camera) and np.array_equal(s1.metric_cache.obj_boxes, s2.metric_cache.obj_boxes)


def test_dataset_tensors_and_splits_disjoint(tiny):
    cfg, (root, _) = tiny
    ds = data.SceneDataset(root, "train", 16)
    item = ds[3]
    H, W = cfg.image_hw
    assert item["camera"].shape == (3, H, W) and 0 <= item["camera"].min() and item["camera"].max() <= 1
    assert item["bev"].shape == tuple(cfg.bev_hw) and str(item["bev"].dtype) == "torch.int64"
    assert item["status"].shape == (8,) and item["expert"].shape == (8, 3) and item["S_star"].shape == (16, 5)
    assert int(item["index"]) == 3 and len(ds) == cfg.n_train
    toks = {s: {x.token for x in data.load_scenes(root, s)} for s in ("train", "val", "test")}
    assert not (toks["train"] & toks["test"]) and not (toks["train"] & toks["val"])
    S = ds.S_star                                          # NC, DAC, TTC, C in {0, 0.5, 1}; EP in [0, 1]
    assert np.isin(S[..., [0, 1, 3, 4]], [0, 0.5, 1]).all() and (S[..., 2] >= 0).all() and (S[..., 2] <= 1).all()


def test_navsim_conventions(tiny):
    _, (root, _) = tiny
    for s in data.load_scenes(root, "train"):
        assert np.allclose(s.ego_history[-1], 0) and s.ego_history.shape == (4, 3) and s.expert.shape == (8, 3)
        assert s.command.sum() == 1 and s.command[3] == 0
        if s.velocity[0] > 1.0:
            assert s.expert[0, 0] > 0.3                  # first future pose ahead of the rear axle
            assert s.ego_history[0, 0] < 0               # and the past behind it
        s.metric_cache.validate()
        assert set(s.metric_cache.route_lane_ids) <= set(s.metric_cache.lane_ids)
        assert s.metric_cache.reference.shape == (8, 3)


@pytest.mark.parametrize("arm,expected", [("N", 0), ("E", 1), ("S", 2)])
def test_command_follows_route_turn(arm, expected):
    """A route that turns left at a junction 5 m ahead gives 'left' (NAVSIM: y >= 2 m at 20 m), right gives 'right'."""
    M = world.Map()
    world.junction(M, "ENWS", 1, 1, 3.5, 8.0, {})
    j = 0 if arm != "S" else 0
    path = world.route(M, ["W_b0", f"c_W0_{arm}{j}", f"{arm}_f{j}"])
    L_in = len(M.lanes["W_b0"]["pts"]) - 1
    pose = path[L_in - 5]
    cmd = world.driving_command(world.to_local(path, pose))
    assert cmd.argmax() == expected


def test_driving_command_hand_computed():
    s = np.arange(0, 60.0)
    straight = np.stack([s - 10, np.zeros_like(s), np.zeros_like(s)], 1)
    assert world.driving_command(straight).argmax() == 1
    R = 30.0                                              # left arc: y(20 m) = R (1 - cos(20/R)) = 6.4 m
    arc = np.stack([R * np.sin(s / R), R * (1 - np.cos(s / R)), s / R], 1)
    assert world.driving_command(arc).argmax() == 0
    assert world.driving_command(arc * np.array([1, -1, -1])).argmax() == 2


def _render(objs, hw=(64, 256)):
    return world.render_cameras([], objs, hw).astype(int)


def test_camera_vehicle_ahead_centered_and_larger_when_nearer():
    H, W = 64, 256
    wf = int(round(W * 1920 / 4096)); ws = (W - wf) // 2
    bg = _render([])
    areas = []
    for x in (12.0, 30.0):
        img = _render([(x, 0.0, 0.0, 4.6, 1.9, 0.0, 1.6, (200, 30, 30), None)])
        diff = np.abs(img - bg).sum(-1) > 30
        rows, cols = np.nonzero(diff)
        assert ws <= cols.min() and cols.max() < ws + wf                  # only in F0
        assert abs(cols.mean() - (ws + wf / 2)) < 3                       # in its middle columns
        assert rows.max() >= H // 2                                       # touches the ground below the horizon
        areas.append(diff.sum())
    assert areas[0] > 3 * areas[1]                                        # ~ (30/12)^2 larger


def test_camera_red_light_changes_expected_pixels():
    H, W = 64, 256
    wf = int(round(W * 1920 / 4096)); ws = (W - wf) // 2
    light = lambda rgb: [(35.0, 1.0, np.pi, 0.5, 1.0, 4.6, 5.8, (40, 40, 40), rgb)]   # faces the ego
    red, green = _render(light((255, 30, 30))), _render(light((40, 220, 80)))
    rows, cols = np.nonzero(np.abs(red - green).sum(-1) > 30)
    assert len(rows) > 0 and rows.max() < H // 2 and ws <= cols.min() and cols.max() < ws + wf
    # projected position of the light's centre: u = cx - f * y / x, v = cy - f * (z - 1.6) / x
    fx = 1545.0 * W / 4096
    u = ws + wf / 2 - fx * 1.0 / (35.0 - world.CAM_XYZ[0])
    assert abs(cols.mean() - u) < 2
    assert red[rows, cols, 0].mean() > red[rows, cols, 1].mean() + 100


def test_bev_agrees_with_object_boxes(tiny):
    cfg, (root, _) = tiny
    Hb, Wb = cfg.bev_hw
    res, checked = cfg.bev_res, 0
    for s in data.load_scenes(root, "train") + data.load_scenes(root, "val"):
        c = s.metric_cache
        polys = {5: [], 6: []}
        for t, b in zip(c.obj_types, c.obj_boxes[:, 0]):
            cls = {"vehicle": 5, "pedestrian": 6}.get(t)
            if cls:
                polys[cls].append(Polygon(world.box_corners(b[0], b[1], b[2], b[3], b[4])))
            if cls == 5 and 2 < b[0] < Hb * res - 3 and abs(b[1]) < Wb / 2 * res - 3:
                assert s.bev[int(round(b[0] / res)), int(round(b[1] / res + Wb / 2))] in (5, 6)
                checked += 1
        for cls in (5, 6):                # every labelled pixel centre lies in a box or within 1.5 px of it (cv2 edges)
            rr, cc = np.nonzero(s.bev == cls)
            for r, q in zip(rr, cc):
                p = Point(r * res, (q - Wb / 2) * res)
                assert any(P.distance(p) < 1.5 * res for P in polys[cls])
    assert checked > 5


def test_expert_scores_nc_dac_one_and_few_redraws(tiny):
    _, (root, _) = tiny
    meta = json.loads((root / "meta.json").read_text())
    assert sum(meta["redraws"].values()) <= 0.2 * sum(meta["counts"].values())
    for s in data.load_scenes(root, "test") + data.load_scenes(root, "val"):
        r = scorer.score(s.metric_cache, s.expert[None])
        assert r.no_at_fault_collisions[0] == 1 and r.drivable_area_compliance[0] == 1


def test_kmeans_recovers_blobs_and_anchors_cover_experts(tiny):
    rng = np.random.default_rng(0)
    centres = np.array([[0, 0], [10, 0], [0, 10]], float)
    X = np.concatenate([c + 0.1 * rng.standard_normal((50, 2)) for c in centres])
    C = data.kmeans(X, 3, seed=0)
    assert np.abs(np.sort(C, 0) - np.sort(centres, 0)).max() < 0.1
    _, (root, _) = tiny
    experts = data.SceneDataset(root, "train", 16).expert
    for n in (8, 16):
        A = data.load_anchors(root, n)
        assert A.shape == (n, 8, 3)
        # mean over experts of the min over anchors of the mean xy distance: stated bound 2 m (16 anchors, 24 experts)
        ade = np.linalg.norm(experts[:, None, :, :2] - A[None, :, :, :2], axis=-1).mean(-1).min(1).mean()
        assert ade < (3.0 if n == 8 else 2.0)


def test_corrupt_or_truncated_shard_raises_naming_file(tiny, tmp_path):
    import shutil
    _, (root, _) = tiny
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    shard = sorted((bad / "train").glob("shard_*.npz"))[1]
    raw = shard.read_bytes()
    shard.write_bytes(raw[: len(raw) // 2])               # truncated
    with pytest.raises(data.CacheError, match=shard.name):
        data.SceneDataset(bad, "train", 16)
    shard.write_bytes(raw[:1000] + bytes(b ^ 0xFF for b in raw[1000:1100]) + raw[1100:])   # flipped bytes
    with pytest.raises(data.CacheError, match=shard.name):
        data.load_scenes(bad, "train")


def test_config_change_regenerates(tiny, tmp_path):
    cfg, (_, root) = tiny                                 # cfg is the config of the second build
    m0 = (root / "meta.json").stat().st_mtime_ns
    assert data.build_cache(cfg, 16) == root and (root / "meta.json").stat().st_mtime_ns == m0     # cached: untouched
    small = data.DataConfig(**{**cfg.__dict__, "root": str(tmp_path / "c"), "n_train": 4, "n_val": 2, "n_test": 2})
    data.build_cache(small, 16)
    changed = data.DataConfig(**{**small.__dict__, "n_test": 3})
    data.build_cache(changed, 16)
    assert len(data.load_scenes(changed.root, "test")) == 3


def test_missing_anchors_and_targets_are_added_by_the_writer_only(tiny, tmp_path):
    """Readers never write: a missing anchor vocabulary or target file is an error naming the command; build_cache
    (the writer) adds exactly those files, with the values a fresh build gives."""
    import shutil
    cfg, (root, _) = tiny
    c = tmp_path / "copy"
    shutil.copytree(root, c)
    with pytest.raises(data.CacheError, match="anchors_4.npy is missing.*--model.n_anchors 4"):
        data.load_anchors(c, 4)
    with pytest.raises(data.CacheError, match="no anchor targets for N = 8"):
        data.SceneDataset(c, "val", 8)
    before = sorted(p.name for p in c.rglob("*"))
    data.build_cache(data.DataConfig(**{**cfg.__dict__, "root": str(c)}), n_anchors=8)
    assert sorted(p.name for p in c.rglob("*")) == sorted(before + ["S_star_8.npz"] * 3)
    S = data.SceneDataset(c, "val", 8).S_star
    A = data.load_anchors(c, 8)
    want = np.stack([data.anchor_targets(s.metric_cache, A) for s in data.load_scenes(c, "val")])
    assert np.array_equal(S, want)
    (c / "anchors_8.npy").unlink()                        # targets without their anchors: never refitted silently
    with pytest.raises(data.CacheError, match="anchors_8.npy is missing"):
        data.build_cache(data.DataConfig(**{**cfg.__dict__, "root": str(c)}), n_anchors=8)


def test_failing_rebuild_leaves_the_old_cache_intact(tiny, tmp_path, monkeypatch):
    cfg, _ = tiny
    small = data.DataConfig(**{**cfg.__dict__, "root": str(tmp_path / "c"), "n_train": 4, "n_val": 2, "n_test": 2,
                               "workers": 1})
    root = data.build_cache(small, 16)
    before = {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    make_scene = data.make_scene

    def dies_on_test(args):
        if args[1] == "test":
            raise RuntimeError("killed mid-build")
        return make_scene(args)
    monkeypatch.setattr(data, "make_scene", dies_on_test)
    with pytest.raises(RuntimeError, match="killed mid-build"):
        data.build_cache(data.DataConfig(**{**small.__dict__, "n_test": 3}), 16)
    after = {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    assert after == before and len(data.load_scenes(root, "test")) == 2


def test_a_folder_that_is_not_a_cache_is_never_replaced(tiny, tmp_path):
    cfg, _ = tiny
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(data.CacheError, match="holds no dataset cache"):
        data.build_cache(data.DataConfig(**{**cfg.__dict__, "root": str(tmp_path)}), 16)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"] and (tmp_path / "notes.txt").read_text() == "mine"


def test_world_never_imports_data():
    """Data flows one way: world.py never imports data.py."""
    import subprocess
    code = "import sys, world; sys.exit(int('data' in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1]).returncode == 0


def test_past_frame_is_the_previous_observation_and_round_trips(tmp_path):
    """--data.past_frame: a sample's past camera strip and BEV are what the ego saw one 2 Hz frame earlier, so they
    equal the sensors of the same scene's previous observation (NAVSIM v2's previous token, built by world.observe
    at that step). Moving agents make them differ from the current frame. The cache keeps them per split (and for
    the previous observations), SceneDataset serves them, and the current frame is the same as without the flag."""
    cfg = data.DataConfig(root=str(tmp_path / "past"), workers=1, past_frame=True,
                          **{**TINY, "n_train": 4, "n_val": 2, "n_test": 3})
    plain = data.DataConfig(image_hw=cfg.image_hw)
    s = data.build_scene(cfg, np.random.default_rng([0, 3, 5, 0]), "x", previous=True)
    s0 = data.build_scene(plain, np.random.default_rng([0, 3, 5, 0]), "x", previous=True)
    assert np.array_equal(s.past_camera, s.previous.camera) and np.array_equal(s.past_bev, s.previous.bev)
    assert np.array_equal(s.camera, s0.camera) and np.array_equal(s.bev, s0.bev) and s0.past_bev is None
    assert s.previous.past_bev is not None and not np.array_equal(s.previous.past_bev, s.previous.bev)
    assert not np.array_equal(s.past_camera, s.camera)
    root = data.build_cache(cfg, n_anchors=16)
    for split in ("train", "test"):
        scenes, ds = data.load_scenes(root, split), data.SceneDataset(root, split)
        assert np.array_equal(scenes[2].past_bev, ds.past_bev[2]) and ds[2]["past_camera"].shape == (3, *cfg.image_hw)
        assert ds[2]["past_bev"].shape == tuple(cfg.bev_hw) and ds[2]["past_bev"].dtype == ds[2]["bev"].dtype
    prev = data.SceneDataset(root, "test", previous=True)
    assert np.array_equal(prev.past_bev[1], data.load_scenes(root, "test")[1].previous.past_bev)


def test_a_field_added_later_keeps_old_caches_at_its_default(tiny):
    """A cache whose meta.json predates a config field (past_frame) reads as built at the field's default."""
    cfg, (root, _) = tiny
    meta = json.loads((Path(root) / "meta.json").read_text())
    old = {k: v for k, v in meta["config"].items() if k != "past_frame"}
    assert data.config_changes(old, data.cache_config(cfg)) == []
    assert data.config_changes(old, data.cache_config(data.DataConfig(**{**cfg.__dict__, "past_frame": True}))) \
        == ["past_frame False -> True"]
    assert data.config_changes(old, {**old, "n_test": 9}) == [f"n_test {old['n_test']} -> 9"]
