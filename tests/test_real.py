"""real.py: OpenScene round trip (synthetic scenes exported as OpenScene logs, pickle protocol 4 and 5, and read back),
NAVSIM's scene-filter YAMLs, the navsim_bridge.py export format read back, streamed and resumed conversions, the
malformed-input matrix (every broken log or file gives a count or a one-line error naming it and changes no file),
the restricted unpickler, missing-NAVSIM errors, TransFuser camera stitching. The real logs of ../shared/real (AV2
and nuScenes) are tests/test_real_logs.py's."""
import dataclasses
import hashlib
import importlib.util
import json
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
import world as world_lib  # noqa: E402
import real.av2  # noqa: E402
import real.logs  # noqa: E402
import real.nuscenes  # noqa: E402
import real.openscene  # noqa: E402
import real.scene  # noqa: E402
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
        world = real.scene.to_global(loc, p0)                                        # (14, 3)
        c = s.metric_cache
        for k in range(14):
            pose, j = world[k], k - 3
            m = np.flatnonzero(c.obj_present[:, j]) if 0 <= j < 11 else np.zeros(0, int)
            b = c.obj_boxes[m, j] if len(m) else np.zeros((0, 7))
            lb = world_lib.to_local(real.scene.to_global(b[:, :3], p0), pose)            # -> this frame's ego frame
            frames.append(dict(
                token=s.token if j == 0 else f"{s.token}_f{k}", frame_idx=len(frames), log_name=log_name,
                timestamp=t0_us + 500_000 * len(frames), log_token=log_name, scene_name=f"scene_{n}",
                scene_token=f"scene_{n}", map_location="synthetic", roadblock_ids=["rb_0"], vehicle_name="sim",
                ego2global_translation=np.r_[pose[:2], 0.0], driving_command=np.asarray(s.command, np.float64),
                ego2global_rotation=np.r_[np.cos(pose[2] / 2), 0.0, 0.0, np.sin(pose[2] / 2)],
                ego_dynamic_state=np.r_[s.velocity, s.acceleration] if j == 0 else np.zeros(4),
                anns=dict(gt_boxes=np.c_[lb[:, :2], np.zeros(len(m)), b[:, 3:5], np.full(len(m), 1.5), lb[:, 2]],
                          gt_names=np.array([c.obj_types[i] for i in m], dtype=object),
                          gt_velocity_3d=np.c_[real.scene.rotate(real.scene.rotate(b[:, 5:7], p0[2]), -pose[2]),
                                               np.zeros(len(m))],
                          track_tokens=np.array([c.obj_tokens[i] for i in m], dtype=object))))
        g = lambda p: real.scene.to_global(np.asarray(p, np.float64), p0)
        maps[s.token] = real.scene._map_dict(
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


@pytest.mark.parametrize("protocol", [4, 5])
def test_openscene_round_trip(synthetic, tmp_path, protocol):
    """OpenScene's generator pickles with pickle.HIGHEST_PROTOCOL (5): numpy arrays then need numpy's _frombuffer."""
    scenes, frames, maps = synthetic
    path = tmp_path / "synthetic_log.pkl"
    path.write_bytes(pickle.dumps(frames, protocol=protocol))
    windows = real.openscene.scene_windows(real.openscene.read_log(path))
    assert [t for t, _ in windows] == [s.token for s in scenes]              # SceneFilter: token = frame index 3
    assert len(real.openscene.scene_windows(frames, frame_interval=1)) == len(frames) - 13
    assert [t for t, _ in real.openscene.scene_windows(frames, tokens={"tok01"})] == ["tok01"]
    for (token, w), s in zip(windows, scenes):
        got = real.openscene.scene_from_window(token, w, CFG, real.openscene.static_maps(maps))
        for field in ("ego_history", "expert", "velocity", "acceleration", "command"):
            d = np.asarray(getattr(got, field), np.float64) - getattr(s, field)
            if d.ndim == 2:
                d[:, 2] = real.scene.wrap(d[:, 2])
            np.testing.assert_allclose(d, 0, atol=1e-6, err_msg=field)
        a, b = got.metric_cache, s.metric_cache
        order = [b.obj_tokens.index(t) for t in a.obj_tokens]
        assert sorted(a.obj_tokens) == sorted(b.obj_tokens) and [b.obj_types[i] for i in order] == a.obj_types
        np.testing.assert_array_equal(a.obj_present, b.obj_present[order])
        d = a.obj_boxes - b.obj_boxes[order]
        d[..., 2] = real.scene.wrap(d[..., 2])                                # headings equal modulo 2 pi
        np.testing.assert_allclose(d, 0, atol=1e-6)
        np.testing.assert_allclose(a.centerline, b.centerline, atol=1e-6)
        np.testing.assert_allclose(a.ego, b.ego, atol=1e-9)
        ref = scorer.pdm_closed(b)
        np.testing.assert_allclose(a.reference, ref, atol=1e-4)              # same map, objects -> same PDM-Closed
        ra, rb = (scorer.score(c, np.stack([s.expert, ref])) for c in (a, b))
        np.testing.assert_allclose(ra.score, rb.score, atol=1e-6)
        assert got.bev.shape == tuple(CFG.bev_hw) and got.camera is None


NAVTEST_YAML = """_target_: navsim.common.dataclasses.SceneFilter
_convert_: 'all'

num_history_frames: 4 # number of past frames
num_future_frames: 10
frame_interval: 1
has_route: True

max_scenes: Null
log_names:
  - 'log'
# a comment between the lists
tokens:  
  - tok02
  - 'tok00'
"""


def test_scene_filter_yaml(tmp_path):
    """NAVSIM's scene-filter YAMLs read without PyYAML (their subset: comments, Null / True, quotes, trailing blanks);
    the same values as PyYAML where it is installed."""
    (tmp_path / "navtest.yaml").write_text(NAVTEST_YAML)
    filt = real.openscene.read_scene_filter(tmp_path / "navtest.yaml")
    assert filt == dict(num_history_frames=4, num_future_frames=10, frame_interval=1, has_route=True, max_scenes=None,
                        log_names=["log"], tokens=["tok02", "tok00"])
    assert real.openscene.read_tokens(tmp_path / "navtest.yaml") == {"tok00", "tok02"}
    if importlib.util.find_spec("yaml") is not None:
        import yaml
        want = yaml.safe_load(NAVTEST_YAML)
        assert {k: want[k] for k in filt} == filt
    (tmp_path / "bad.yaml").write_text("num_history_frames: four\n")
    with pytest.raises(real.scene.LogFormatError, match="bad.yaml: num_history_frames 'four' is not a count"):
        real.openscene.read_scene_filter(tmp_path / "bad.yaml")
    with pytest.raises(FileNotFoundError, match="NAVSIM_DEVKIT_ROOT"):
        real.openscene.read_scene_filter(tmp_path / "missing.yaml")


def test_navsim_source_and_token_lists(synthetic, tmp_path):
    """load_source("navsim") reads navsim_logs/<split>/*.pkl with the scene filter's frame interval and tokens;
    build_cache writes them for data.SceneDataset."""
    scenes, frames, maps = synthetic
    (tmp_path / "navsim_logs" / "test").mkdir(parents=True)
    (tmp_path / "navsim_logs" / "test" / "log.pkl").write_bytes(pickle.dumps(frames, protocol=5))
    (tmp_path / "navtest.yaml").write_text(NAVTEST_YAML)
    got = real.logs.load_source("navsim", tmp_path, "test", CFG, scene_filter=tmp_path / "navtest.yaml",
                                provider=real.openscene.static_maps(maps))
    assert [s.token for s in got] == ["tok00", "tok02"] and all(s.family == "navsim-synthetic" for s in got)
    report = real.logs.Report()
    every = real.logs.load_source("navsim", tmp_path, "test", CFG, frame_interval=14,
                                  provider=real.openscene.static_maps(maps), report=report)
    assert len(every) == 3 and report.counts() == {}
    cfg = data.DataConfig(root=str(tmp_path / "cache"), image_hw=None, anchor_sizes=(4,))
    root = real.logs.build_cache("navsim", tmp_path, cfg, {"train": dict(split="test"), "test": dict(
        split="test", scene_filter=tmp_path / "navtest.yaml")}, n_anchors=4, provider=real.openscene.static_maps(maps))
    assert len(data.SceneDataset(root, "train", 4)) == 3 and len(data.load_scenes(root, "test")) == 2
    np.testing.assert_allclose(np.load(root / "anchors_4.npy").shape, (4, 8, 3))      # fitted on the train split
    meta = json.loads((root / "meta.json").read_text())
    assert meta["report"]["skipped"] == {} and (root / "skipped.tsv").read_text().startswith("split\tlog")
    if importlib.util.find_spec("nuplan") is None:
        with pytest.raises(RuntimeError, match="python -m real.navsim_bridge export"):
            real.logs.load_source("navsim", tmp_path, "test", CFG)                     # no nuPlan: one-line error


def test_navsim_splits_hold_out_navtrain_logs():
    """Validation comes from held-out navtrain logs; navtest is only the test split."""
    sp = real.logs.navsim_splits("/devkit")
    assert [sp[k]["split"] for k in ("train", "val", "test")] == ["trainval", "trainval", "test"]
    assert sp["test"]["scene_filter"].name == "navtest.yaml" and "holdout" not in sp["test"]
    logs = [f"2021.05.12.22.00.38_veh-35_{i:05d}_{i + 9:05d}" for i in range(2000)]
    val, train = real.logs.held_out(logs, sp["val"]["holdout"]), real.logs.held_out(logs, sp["train"]["holdout"])
    assert not val & train and len(val) + len(train) == len(logs) and 5 <= len(val) <= 40
    assert real.logs.held_out(logs[:1500], sp["val"]["holdout"]) == {lg for lg in val if lg in logs[:1500]}  # per log
    few = logs[:3]                                         # a small export: still one validation log
    assert len(real.logs.held_out(few, ("val", 100))) == 1 and len(real.logs.held_out(few, ("train", 100))) == 2


# ------------------------------------------------------------------------------------------------ malformed inputs
def sha1_tree(root):
    """{relative path: sha1} of every file under root: what must not change."""
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(Path(root).rglob("*")) if p.is_file()}


def frames_of(scenes, log_name):
    frames, maps = export_log(scenes, log_name=log_name)
    return [dict(f, anns=dict(f["anns"])) for f in frames], maps


@pytest.fixture(scope="module")
def two_logs(synthetic):
    """Two OpenScene logs of three scenes each (pickle protocol 5), their maps, 4 straight anchors."""
    more = [data.build_scene(CFG, np.random.default_rng([8, i]), f"tik{i:02d}") for i in range(3)]
    a, maps_a = frames_of(synthetic[0], "log_a")
    b, maps_b = frames_of(more, "log_b")
    return a, b, {**maps_a, **maps_b}


def write_tree(root, a, b, maps_dir=True):
    (root / "navsim_logs" / "test").mkdir(parents=True)
    for name, frames in (("log_a", a), ("log_b", b)):
        (root / "navsim_logs" / "test" / f"{name}.pkl").write_bytes(pickle.dumps(frames, protocol=5))
    (root / "anchors").mkdir()
    np.save(root / "anchors" / "anchors_4.npy",
            np.stack([np.stack([np.arange(1, 9) * v, np.zeros(8), np.zeros(8)], 1) for v in (0, 2, 4, 6)]))


def shifted(frames, at, by_us=500_000):
    """A 2 Hz frame lost before frame `at`: the later timestamps move by one frame (the log goes on)."""
    return [dict(f, timestamp=f["timestamp"] + by_us) if i >= at else f for i, f in enumerate(frames)]


def retyped(frames, i, **kw):
    return [dict(f, **kw) if j == i else f for j, f in enumerate(frames)]


def with_anns(frames, i, **kw):
    return [dict(f, anns=dict(f["anns"], **kw)) if j == i else f for j, f in enumerate(frames)]


BLOB = "CAM_F0"
# (case, what to do to log_b (frames -> frames, or bytes for the file), expected skip counts, text in the TSV)
LOG_CASES = [
    ("protocol_4", "protocol 4", {}, None),
    ("frame_gap", lambda b: shifted(b, 7), {"frame_gap": 1}, "frame_gap: 1.00 s"),
    ("missing_blob", "blob", {"missing_sensor_blob": 1}, BLOB),
    ("no_map_entry", "no map", {"no_map": 1}, "tik01"),
    ("truncated_pickle", lambda b: pickle.dumps(b, protocol=5)[:5000], {"unreadable_log": 1}, "not a readable"),
    ("not_a_pickle", lambda b: b"token,timestamp\n1,2\n", {"unreadable_log": 1}, "not a readable"),
    ("blocked_global", lambda b: pickle.dumps(os.system), {"unreadable_log": 1}, "blocked global posix.system"),
    ("frames_not_a_list", lambda b: {"frames": b}, {"unreadable_log": 1}, "expected a non-empty list"),
    ("missing_key", lambda b: retyped(b, 5, ego2global_translation=None) and
     [{k: v for k, v in f.items() if k != "ego2global_translation" or j != 5} for j, f in enumerate(b)],
     {"unreadable_log": 1}, "frame 5 (token tik00_f5): missing key 'ego2global_translation'"),
    ("timestamp_a_string", lambda b: retyped(b, 4, timestamp="1600000000000000"), {"unreadable_log": 1},
     "frame 4 (token tik00_f4): timestamp is a str"),
    ("pose_wrong_shape", lambda b: retyped(b, 2, ego_dynamic_state=np.zeros(3)), {"unreadable_log": 1},
     "frame 2 (token tik00_f2): ego_dynamic_state has shape (3,)"),
    ("pose_not_finite", lambda b: retyped(b, 2, ego2global_translation=np.array([np.nan, 0, 0])),
     {"unreadable_log": 1}, "ego2global_translation has shape (3,) and dtype float64, expected (3,) (finite"),
    ("boxes_as_text", lambda b: with_anns(b, 4, gt_boxes=np.full((len(b[4]["anns"]["gt_names"]), 7), "x")),
     {"unreadable_log": 1}, "frame 4 (token tik00_f4): anns.gt_boxes has shape"),
    ("boxes_wrong_shape", lambda b: with_anns(b, 4, gt_boxes=np.zeros((len(b[4]["anns"]["gt_names"]), 6))),
     {"unreadable_log": 1}, "anns.gt_boxes has shape"),
    ("anns_not_a_dict", lambda b: retyped(b, 9, anns=[1, 2]), {"unreadable_log": 1}, "anns is a list"),
    ("missing_track_tokens", lambda b: with_anns(b, 9) and [dict(f, anns={k: v for k, v in f["anns"].items()
                                                                          if k != "track_tokens" or j != 9})
                                                             for j, f in enumerate(b)],
     {"unreadable_log": 1}, "missing key 'anns.track_tokens'"),
]


@pytest.mark.parametrize("case, breakage, counts, says", LOG_CASES, ids=[c[0] for c in LOG_CASES])
def test_malformed_navsim_logs_are_counted(two_logs, tmp_path, case, breakage, counts, says):
    """Each broken log / window / blob / map entry is skipped and counted (meta.json, skipped.tsv, the printed line);
    the rest is converted; every file that was there before is byte-identical afterwards."""
    a, b, maps = two_logs
    write_tree(tmp_path, a, b)
    log_b, cfg = tmp_path / "navsim_logs" / "test" / "log_b.pkl", data.DataConfig(
        root=str(tmp_path / "cache"), image_hw=None, anchor_sizes=(4,), workers=1, shard_size=2)
    kw = dict(provider=real.openscene.static_maps(maps))
    if breakage == "protocol 4":
        log_b.write_bytes(pickle.dumps(b, protocol=4))
    elif breakage == "no map":
        kw = dict(provider=real.openscene.static_maps({k: v for k, v in maps.items() if k != "tik01"}))
    elif breakage == "blob":                         # camera input: every blob there but one
        cfg = dataclasses.replace(cfg, image_hw=(16, 64))
        img = np.zeros((1080, 1920, 3), np.uint8)
        for f in a + b:
            for cam in ("CAM_L0", "CAM_F0", "CAM_R0"):
                f.setdefault("cams", {})[cam] = {"data_path": f"{f['log_name']}/{cam}/{f['token']}.png"}
        for name, frames in (("log_a", a), ("log_b", b)):
            (tmp_path / "navsim_logs" / "test" / f"{name}.pkl").write_bytes(pickle.dumps(frames, protocol=5))
        for f in (f for f in a + b if "_f" not in f["token"]):
            for cam in ("CAM_L0", "CAM_F0", "CAM_R0"):
                if not (f["token"] == "tik02" and cam == BLOB):
                    path = tmp_path / "sensor_blobs" / "test" / f["cams"][cam]["data_path"]
                    path.parent.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(path), img)
    else:
        broken = breakage(b)
        log_b.write_bytes(broken if isinstance(broken, bytes) else pickle.dumps(broken, protocol=5))
    before = sha1_tree(tmp_path)
    root = real.logs.build_cache("navsim", tmp_path, cfg, {"test": dict(split="test")},
                                 anchors_root=tmp_path / "anchors", n_anchors=4, **kw)
    meta = json.loads((root / "meta.json").read_text())
    assert meta["report"]["skipped"] == counts, meta["report"]
    n_lost = {"unreadable_log": 3}.get(next(iter(counts), None), sum(counts.values()))
    assert meta["counts"]["test"] == 6 - n_lost == len(data.load_scenes(root, "test"))
    tsv = (root / "skipped.tsv").read_text().splitlines()
    assert len(tsv) == 1 + sum(counts.values()) and all(len(r.split("\t")) == 4 for r in tsv)
    if says:
        assert says in tsv[1], tsv
    assert "\n" not in meta["report"]["line"] and f"skipped {sum(counts.values())}" in meta["report"]["line"]
    assert {k: v for k, v in sha1_tree(tmp_path).items() if not k.startswith("cache")} == before


@pytest.mark.parametrize("case", [c[0] for c in LOG_CASES if c[2].get("unreadable_log")])
def test_malformed_log_is_a_one_line_error_naming_it(two_logs, tmp_path, case):
    """real.openscene.read_log on the same broken files: one line naming the file (and the frame where there is one)."""
    _, b, _ = two_logs
    breakage, _, says = next(c[1:] for c in LOG_CASES if c[0] == case)
    broken = breakage(b)
    path = tmp_path / "log_b.pkl"
    path.write_bytes(broken if isinstance(broken, bytes) else pickle.dumps(broken, protocol=5))
    with pytest.raises(real.scene.LogFormatError) as e:
        real.openscene.read_log(path)
    assert str(e.value).startswith(str(path)) and "\n" not in str(e.value) and says in str(e.value)


def test_nothing_readable_is_one_line_and_keeps_the_old_cache(two_logs, tmp_path):
    """Every log broken: one line naming them; the cache built before from good logs stays byte-identical and no
    .building folder is left; no logs at all: one line saying where it looked."""
    a, b, maps = two_logs
    write_tree(tmp_path, a, b)
    cfg = data.DataConfig(root=str(tmp_path / "cache"), image_hw=None, anchor_sizes=(4,), workers=1)
    kw = dict(anchors_root=tmp_path / "anchors", n_anchors=4, provider=real.openscene.static_maps(maps))
    real.logs.build_cache("navsim", tmp_path, cfg, {"test": dict(split="test")}, **kw)
    for name in ("log_a", "log_b"):
        p = tmp_path / "navsim_logs" / "test" / f"{name}.pkl"
        p.write_bytes(p.read_bytes()[:3000])
    before = sha1_tree(tmp_path)
    with pytest.raises(real.scene.LogFormatError) as e:
        real.logs.build_cache("navsim", tmp_path, cfg, {"test": dict(split="test")}, **kw)
    msg = str(e.value)
    assert "\n" not in msg and "no scene of split test" in msg and "unreadable_log 2" in msg and "log_a" in msg
    assert sha1_tree(tmp_path) == before and not (tmp_path / "cache.building").exists()
    with pytest.raises(FileNotFoundError, match="no OpenScene logs in .*nowhere/navsim_logs/test") as e:
        real.logs.build_cache("navsim", tmp_path / "nowhere", cfg, {"test": dict(split="test")}, **kw)
    assert "\n" not in str(e.value) and sha1_tree(tmp_path) == before


def test_interrupted_conversion_resumes_to_the_same_cache(two_logs, tmp_path, monkeypatch):
    """A conversion stopped half-way (Ctrl-C: one line saying so) keeps its complete shards; run again, it converts
    only the rest and ends with the cache an uninterrupted run writes."""
    a, b, maps = two_logs
    write_tree(tmp_path, a, b)
    kw = dict(anchors_root=tmp_path / "anchors", n_anchors=4, provider=real.openscene.static_maps(maps))
    cfg = data.DataConfig(root=str(tmp_path / "ref"), image_hw=None, anchor_sizes=(4,), workers=1, shard_size=2)
    ref = real.logs.build_cache("navsim", tmp_path, cfg, {"test": dict(split="test")}, **kw)
    cfg = dataclasses.replace(cfg, root=str(tmp_path / "cache"))
    calls, convert = [], real.openscene.scene_from_window

    def stop_at_the_fifth(*args, **kwargs):
        calls.append(args[0])
        if len(calls) == 5:
            raise KeyboardInterrupt
        return convert(*args, **kwargs)
    monkeypatch.setattr(real.logs, "scene_from_window", stop_at_the_fifth)
    with pytest.raises(RuntimeError, match="interrupted; its complete shards are kept in .*cache.building: run the "
                       "same command again to continue"):
        real.logs.build_cache("navsim", tmp_path, cfg, {"test": dict(split="test")}, **kw)
    building = tmp_path / "cache.building" / "test"                        # log_a's 3 scenes: one shard of 2
    assert sorted(f.name for f in building.iterdir()) == ["S_star_4.part_000.npy", "shard_000.npz"]
    assert not (tmp_path / "cache").exists()
    calls.clear()
    root = real.logs.build_cache("navsim", tmp_path, cfg, {"test": dict(split="test")}, **kw)
    assert len(calls) == 4                                                   # the 2 scenes of the shard were kept
    got, want = data.SceneDataset(root, "test", 4), data.SceneDataset(ref, "test", 4)
    for k in ("bev", "status", "expert", "S_star"):
        np.testing.assert_array_equal(getattr(got, k), getattr(want, k), err_msg=k)
    assert [s.token for s in data.load_scenes(root, "test")] == [s.token for s in data.load_scenes(ref, "test")]
    assert not (tmp_path / "cache.building").exists() and not list(Path(root).rglob("*.part_*"))


# ------------------------------------------------------------------------------------------------ the bridge's export
def write_export(folder, scenes, log="log_x", origin=(664_000.0, 3_997_000.0, 0.7)):
    """Scenes -> navsim_bridge.py's export format (its module docstring; NAVSIM's own output in the recorded run of
    tests/navsim_v11_check.py): global-frame arrays, one npz per token, index.tsv, summary.json."""
    folder = Path(folder)
    (folder / log).mkdir(parents=True, exist_ok=True)
    rows = []
    for n, s in enumerate(scenes):
        c, p0 = s.metric_cache, np.array([origin[0] + 300.0 * n, origin[1] + 40.0 * n, origin[2] - 1.1 * n])
        g = lambda a: real.scene.to_global(np.asarray(a, np.float64), p0)            # noqa: E731
        polys = [(f"d{i}", t, p) for i, (t, p) in enumerate(zip(c.drivable_types, c.drivable_polygons))] + \
            [(i, "LANE", p) for i, p in zip(c.lane_ids, c.lane_polygons)]
        boxes = np.concatenate([g(c.obj_boxes[..., :3]), c.obj_boxes[..., 3:5],
                                real.scene.rotate(c.obj_boxes[..., 5:7], p0[2])], -1) * c.obj_present[..., None]
        meta = dict(format="emplan-navsim-export/2", token=s.token, log_name=log, map_location="synthetic",
                    cameras=[{} for _ in range(4)])
        arrays = dict(meta=np.array(json.dumps(meta)), history=s.ego_history, future=np.r_[s.expert, s.expert[-2:]],
                      ego_velocity=np.tile(s.velocity, (4, 1)), ego_acceleration=np.tile(s.acceleration, (4, 1)),
                      driving_command=np.tile(np.asarray(s.command, np.float32), (4, 1)),
                      mc_ego=np.r_[p0, c.ego[3:7]], obj_tokens=np.array(c.obj_tokens, dtype=str),
                      obj_types=np.array(c.obj_types, dtype=str), obj_boxes=boxes, obj_present=c.obj_present,
                      map_ids=np.array([str(i) for i, _, _ in polys]), map_types=np.array([t for _, t, _ in polys]),
                      ring_xy=np.concatenate([g(p) for *_, p in polys]),
                      ring_sizes=np.array([len(p) for *_, p in polys]), ring_owner=np.arange(len(polys)),
                      ring_is_hole=np.zeros(len(polys), bool), centerline=g(c.centerline),
                      route_lane_ids=np.array(c.route_lane_ids, dtype=str), pdm_closed=c.reference)
        np.savez(folder / log / f"{s.token}.npz", **arrays)
        rows.append(f"{s.token}\t{log}\t{1_600_000_000_000_000 + n}\n")
    with open(folder / "index.tsv", "a") as fh:
        fh.write("token\tlog_name\ttimestamp_us\n" * (fh.tell() == 0) + "".join(rows))
    (folder / "summary.json").write_text(json.dumps(dict(format="emplan-navsim-export/2", sensor_blobs="")))
    return folder


def test_export_reads_back_to_the_same_scenes(synthetic, tmp_path):
    """navsim_bridge.py's export (global frame, every object and polygon NAVSIM scores against) -> real.py -> the
    scenes it came from, and scorer.py gives the same scores on them."""
    scenes = [dataclasses.replace(s, metric_cache=dataclasses.replace(s.metric_cache, reference=scorer.pdm_closed(
        s.metric_cache))) for s in synthetic[0]]
    write_export(tmp_path / "navtest", scenes)
    (tmp_path / "navtest" / "skipped.tsv").write_text("log_name\ttoken\treason\nlog_x\tgone\tno_metric_cache\n")
    report = real.logs.Report()
    got = real.logs.load_source("navsim", tmp_path, "test", CFG, scene_filter=tmp_path / "navtest.yaml", report=report)
    assert [s.token for s in got] == [s.token for s in scenes]
    assert report.counts() == {"no_metric_cache": 1} and "navsim_bridge.py export" in report.rows[0][3]
    for a, b in zip(got, scenes):
        for k in ("ego_history", "expert", "velocity", "acceleration", "command"):
            np.testing.assert_allclose(getattr(a, k), getattr(b, k), atol=1e-9, err_msg=k)
        ca, cb = a.metric_cache, b.metric_cache
        assert ca.obj_tokens == cb.obj_tokens and ca.lane_ids == cb.lane_ids and ca.drivable_types == cb.drivable_types
        for x, y in ((ca.obj_boxes, cb.obj_boxes), (ca.centerline, cb.centerline)):
            d = x - y
            d[..., 2] = real.scene.wrap(d[..., 2])                            # headings equal modulo 2 pi
            np.testing.assert_allclose(d, 0, atol=1e-8)
        for pa, pb in zip(ca.drivable_polygons + ca.lane_polygons, cb.drivable_polygons + cb.lane_polygons):
            np.testing.assert_allclose(pa, pb, atol=1e-8)
        cand = np.stack([b.expert, cb.reference, np.zeros((8, 3))])
        ra, rb = scorer.score(ca, cand), scorer.score(cb, cand)
        np.testing.assert_array_equal(ra.subscores()[:, [0, 1, 3, 4]], rb.subscores()[:, [0, 1, 3, 4]])
        np.testing.assert_allclose(ra.score, rb.score, atol=1e-9)
        assert a.bev.shape == tuple(CFG.bev_hw) and (a.bev == 1).any() and a.camera is None
    (tmp_path / "navtest" / "log_x" / f"{scenes[1].token}.npz").write_bytes(b"PK\x03\x04 cut")
    report = real.logs.Report()
    assert len(real.logs.load_source("navsim", tmp_path, "test", CFG, scene_filter=tmp_path / "navtest.yaml",
                                     report=report)) == 2
    assert report.counts() == {"no_metric_cache": 1, "unreadable_export": 1}
    with pytest.raises(real.scene.LogFormatError, match=f"{scenes[1].token}.npz: not a readable export file"):
        real.openscene.scene_from_export(tmp_path / "navtest" / "log_x" / f"{scenes[1].token}.npz", CFG)
    with pytest.raises(real.openscene.SkipScene, match="missing_sensor_blob"):    # camera input, no blobs
        real.openscene.scene_from_export(tmp_path / "navtest" / "log_x" / f"{scenes[0].token}.npz", data.DataConfig())


def exportable(scenes):
    """Scenes with their PDM-Closed reference, as an export holds them."""
    return [dataclasses.replace(s, metric_cache=dataclasses.replace(s.metric_cache, reference=scorer.pdm_closed(
        s.metric_cache))) for s in scenes]


def edit_export(path, **changes):
    """Rewrite one exported token's npz with some arrays changed (changes: name -> fn(array) -> array)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(path, **{k: changes[k](v) if k in changes else v for k, v in arrays.items()})


def set_at(index, value):
    def fn(a):
        a = np.array(a, np.float64)
        a[index] = value
        return a
    return fn


@pytest.mark.parametrize("field, change, says", [
    ("mc_ego", set_at(0, np.nan), "mc_ego holds NaN or inf"),
    ("ego_velocity", set_at((-1, 0), np.nan), "ego_velocity holds NaN or inf"),
    ("history", set_at((0, 0), 1e300), "history holds 1e+300, beyond 1e+07"),
    ("future", set_at((3, 1), np.inf), "future holds NaN or inf"),
    ("obj_boxes", set_at((0, 0, 3), -2.0), "obj_boxes holds an object sized -2"),
    ("mc_ego", set_at(3, 400.0), "a velocity or acceleration beyond 100"),
    ("history", set_at((0, 0), 5e3), "history holds a local pose 5e+03 m from the ego, beyond 1000"),
    ("future", set_at((2, 2), 40.0), "future holds a heading of 40 rad"),
    ("mc_ego", set_at(2, -9.0), "an ego heading of 9 rad"),
    ("driving_command", set_at((3, 1), 0.5), "driving_command is not one-hot")])
def test_export_values_are_checked(synthetic, tmp_path, field, change, says):
    """A non-finite or absurd number in an exported token (a pose, a velocity, a box size) skips that token, named
    with the field, and the others are read; nothing reaches the anchors or the scorer."""
    scenes = exportable(synthetic[0][:3])
    write_export(tmp_path / "navtest", scenes)
    edit_export(tmp_path / "navtest" / "log_x" / f"{scenes[1].token}.npz", **{field: change})
    report = real.logs.Report()
    got = real.logs.load_source("navsim", tmp_path, "test", CFG, scene_filter=tmp_path / "navtest.yaml", report=report)
    assert [s.token for s in got] == [scenes[0].token, scenes[2].token] and report.counts() == {"bad_value": 1}
    assert scenes[1].token in report.rows[0][3] and says in report.rows[0][3], report.rows


def test_a_skipped_tokens_future_never_reaches_the_anchors(synthetic, tmp_path):
    """The expert futures the anchors are fitted on (a unit's experts()) are those of the tokens load() keeps: a
    token skipped for a NaN or absurd value feeds nothing to the k-means."""
    scenes = exportable(synthetic[0][:3])
    write_export(tmp_path / "navtest", scenes)
    edit_export(tmp_path / "navtest" / "log_x" / f"{scenes[1].token}.npz", future=set_at((0, 0), np.nan))
    edit_export(tmp_path / "navtest" / "log_x" / f"{scenes[2].token}.npz", mc_ego=set_at(0, 1e300))
    units = real.logs.export_units(tmp_path / "navtest", "navsim", CFG, real.logs.Report())
    experts = np.concatenate([u.experts() for u in units])
    assert experts.shape == (1, 8, 3) and np.allclose(experts[0], scenes[0].expert, atol=1e-4)


def test_a_token_in_two_logs_is_read_once(synthetic, tmp_path):
    """The same token exported from two logs: read once, from the first log, and the second counted, so that it
    never lands in two splits (train and val hold out by log)."""
    scenes = exportable(synthetic[0][:3])
    write_export(tmp_path / "navtest", scenes, log="log_a")
    write_export(tmp_path / "navtest", scenes[1:2], log="log_b")
    report = real.logs.Report()
    got = real.logs.load_source("navsim", tmp_path, "test", CFG, scene_filter=tmp_path / "navtest.yaml", report=report)
    assert [s.token for s in got] == [s.token for s in scenes] and report.counts() == {"duplicate_token": 1}
    assert report.rows[0][1:3] == ("log_b", scenes[1].token) and "also in log log_a" in report.rows[0][3]


def test_restricted_unpickler(tmp_path):
    ok = {"a": np.arange(3.0), "b": [np.float32(1)], "c": "x"}
    (tmp_path / "ok.pkl").write_bytes(pickle.dumps(ok))
    np.testing.assert_array_equal(real.scene.safe_load(tmp_path / "ok.pkl", real.openscene.OPENSCENE_GLOBALS)["a"],
                                  ok["a"])
    for obj in (os.system, Path("x"), {"inner": pickle.loads}):
        (tmp_path / "evil.pkl").write_bytes(pickle.dumps(obj))
        with pytest.raises(pickle.UnpicklingError, match="blocked global"):
            real.scene.safe_load(tmp_path / "evil.pkl")
    with pytest.raises(real.scene.LogFormatError, match="not a readable OpenScene log"):
        real.openscene.read_log(tmp_path / "evil.pkl")


def test_missing_navsim_gives_one_line_error(tmp_path):
    if importlib.util.find_spec("navsim") is not None:
        pytest.skip("navsim is installed")
    for call in (lambda: real.openscene.nuplan_maps(str(tmp_path)), lambda: real.openscene.metric_cache_maps(tmp_path)):
        with pytest.raises(RuntimeError) as e:
            call()
        msg = str(e.value)
        assert "\n" not in msg and "python -m real.navsim_bridge export" in msg and "NUPLAN_MAPS_ROOT" in msg


def test_missing_pyarrow_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow.feather", None)                 # import -> ImportError
    with pytest.raises(RuntimeError, match="^reading Argoverse 2 feather files needs pyarrow: pip install pyarrow$"):
        real.av2.load_av2(REAL / "av2" / "any", CFG)


def test_transfuser_camera_stitch(tmp_path):
    """Crops L0[28:-28, 416:-416] | F0[28:-28] | R0[28:-28, 416:-416] (1088 + 1920 + 1088 columns), then resize."""
    cams = {}
    for cam, colour in (("CAM_L0", (0, 0, 200)), ("CAM_F0", (0, 200, 0)), ("CAM_R0", (200, 0, 0))):   # BGR
        img = np.zeros((1080, 1920, 3), np.uint8)
        img[:, 416:-416] = colour
        img[:28], img[-28:] = 255, 255                                         # must be cropped away
        cv2.imwrite(str(tmp_path / f"{cam}.png"), img)
        cams[cam] = {"data_path": f"{cam}.png"}
    strip = real.openscene.stitch_cameras({"cams": cams, "log_name": "l", "token": "t"}, tmp_path, (64, 256))
    assert strip.shape == (64, 256, 3) and strip.max() < 255
    left, front, right = round(256 * 1088 / 4096), round(256 * 1920 / 4096), round(256 * 1088 / 4096)
    np.testing.assert_array_equal(strip[:, 2:left - 2].reshape(-1, 3).max(0), [200, 0, 0])   # RGB: L0 red
    assert (strip[:, left + 30:left + front - 30, 1] == 200).all()                       # F0 green in the middle
    assert (strip[:, left + 2:left + 20] == 0).all()                                     # F0's own dark border
    np.testing.assert_array_equal(strip[:, -right + 2:-2].reshape(-1, 3).max(0), [0, 0, 200])
    with pytest.raises(FileNotFoundError, match="sensor blob"):
        real.openscene.stitch_cameras({"cams": {**cams, "CAM_F0": {"data_path": "nope.jpg"}}, "log_name": "l",
                                       "token": "t"}, tmp_path, (64, 256))
