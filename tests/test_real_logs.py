"""The real logs in ../shared/real (Argoverse 2 and ScenarioNet nuScenes; skipped when absent): sample counts, frames
checked against the raw files, the recording car as the ego, expert NC = DAC = 1, every log folder accounted for,
the cache they feed; and broken copies of them, each counted or named in one line."""
import dataclasses
import hashlib
import pickle
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
import data  # noqa: E402
import evaluate  # noqa: E402
import real.av2  # noqa: E402
import real.logs  # noqa: E402
import real.nuscenes  # noqa: E402
import real.openscene  # noqa: E402
import real.scene  # noqa: E402
import scorer  # noqa: E402

REAL = REPO.parent / "shared" / "real"
CFG = data.DataConfig(image_hw=None)



def sha1_tree(root):
    """{relative path: sha1} of every file under root: what must not change."""
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(Path(root).rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------------------------ real logs
needs_real = pytest.mark.skipif(not (REAL / "av2").is_dir(), reason=f"real logs not found at {REAL}")


def skip_without_real():
    """For fixtures, which a skipif mark does not reach (a module-scoped one is set up before the test's marks)."""
    if not (REAL / "av2").is_dir():
        pytest.skip(f"real logs not found at {REAL}")


@pytest.fixture(scope="module")
def real_scenes():
    skip_without_real()
    av2 = real.av2.load_av2(next((REAL / "av2").iterdir()), CFG)
    nus = {n: real.nuscenes.load_scenarionet(REAL / "nuscenes_scenarionet" / f"sd_nuscenes_v1.0-mini_scene-{n}.pkl",
                                             CFG)
           for n in ("0103", "0553")}
    return av2, nus


@needs_real
def test_real_sample_counts_and_frames(real_scenes):
    av2, nus = real_scenes
    # 19 AV2 samples with a 5 s window; nuScenes 5 s clean: 0103 26, 0553 28 (no fall-back steps reached)
    assert len(av2) == 19 and len(nus["0103"]) == 26 and len(nus["0553"]) == 28
    # independent transcription of the local-frame transform on the raw ScenarioNet file, sample i = 40
    sd = real.scene.safe_load(REAL / "nuscenes_scenarionet" / "sd_nuscenes_v1.0-mini_scene-0103.pkl")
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
    """Real drivers rarely crash or leave the road. The ego is the car that recorded the log (docs/real-data.md:
    AV2 Ford Fusion 4.869 x 1.852 m; nuScenes Renault Zoe 4.084 x 1.730 m, whose length and width ScenarioNet swaps).
    The logged expert footprint is clear in every pose (docs/real-data.md's independent check); under the scorer (LQR
    re-simulation) the expert scores NC = DAC = 1 on every sample of AV2 + scenes 0103, 0553 but one: 0103-130, where a
    car's annotation ends at t = 0 and NAVSIM freezes such a single-keyframe track in all frames (metric_cache_processor.py,
    _interpolate_gt_observation). The
    full-set rate is printed by `python evaluate.py --source real`. Constant Velocity scores clearly below the expert where the ego
    moves (parked, both plans stand still)."""
    av2, nus = real_scenes
    scenes = av2 + nus["0103"] + nus["0553"]
    sd = real.scene.safe_load(REAL / "nuscenes_scenarionet" / "sd_nuscenes_v1.0-mini_scene-0103.pkl")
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
    root = real.logs.build_cache("av2", REAL, cfg, anchors_root=anchors, n_anchors=16)
    scenes = data.load_scenes(root, "test")
    assert len(scenes) == 19 and scenes[0].metric_cache.reference is not None
    ds = data.SceneDataset(root, "test", n_anchors=16)
    item = ds[3]
    assert set(item) >= {"bev", "status", "expert", "S_star", "index"} and "camera" not in item
    assert item["S_star"].shape == (16, 5) and np.allclose(item["expert"].numpy(), scenes[3].expert, atol=1e-6)
    r = scorer.score(scenes[3].metric_cache, straight)                        # targets = the scorer on those anchors
    np.testing.assert_allclose(item["S_star"][:, 0].numpy(), r.no_at_fault_collisions, atol=1e-6)
    np.testing.assert_allclose(item["S_star"][:, 2].numpy(), r.ego_progress, atol=1e-6)
    assert real.logs.build_cache("av2", REAL, cfg, anchors_root=anchors, n_anchors=16) == root  # cached: no reload


# ------------------------------------------------------------------------------------------------ broken real logs
AV2_LOG = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SN_FILE = "sd_nuscenes_v1.0-mini_scene-0796.pkl"


def cut(path, n=1000):
    path.write_bytes(path.read_bytes()[:n])


def feather_edit(path, fn):
    import pyarrow.feather as feather
    feather.write_feather(fn(feather.read_table(path)), str(path))


def bad_string_column(path):
    """The category column rewritten with bytes that are not UTF-8 (a damaged string column: the file's schema and
    every other column read, this one does not)."""
    import pyarrow as pa
    import pyarrow.feather as feather
    t = feather.read_table(path)
    i = t.column_names.index("category")
    raw = pa.array([b"\xff\xfe" + s.encode() for s in t.column("category").to_pylist()], pa.binary())
    bad = pa.Array.from_buffers(pa.string(), len(raw), raw.buffers())                  # no UTF-8 check on this path
    feather.write_feather(t.set_column(i, "category", bad), str(path))


# (case, breakage of the copied AV2 log folder `d` / ScenarioNet folder `n`, the unit it hits, expected skip kind,
#  text of the one-line error naming the file: (file, message))
REAL_CASES = [
    ("av2_annotations_truncated", lambda d, n: cut(d / "annotations.feather"), "unreadable_log",
     ("annotations.feather", "not a readable feather file")),
    ("av2_annotations_empty", lambda d, n: (d / "annotations.feather").write_bytes(b""), "unreadable_log",
     ("annotations.feather", "not a readable feather file")),
    ("av2_annotations_no_tx", lambda d, n: feather_edit(d / "annotations.feather", lambda t: t.drop(["tx_m"])),
     "unreadable_log", ("annotations.feather", "missing column(s) tx_m")),
    ("av2_annotations_text_tx", lambda d, n: feather_edit(d / "annotations.feather", lambda t: t.set_column(
        t.column_names.index("tx_m"), "tx_m", __import__("pyarrow").array(["x"] * t.num_rows))), "unreadable_log",
     ("annotations.feather", "column(s) tx_m are not numeric")),
    ("av2_annotations_bad_string_column", lambda d, n: bad_string_column(d / "annotations.feather"),
     "unreadable_log", ("annotations.feather", "a column that cannot be read")),
    ("av2_poses_truncated", lambda d, n: cut(d / "city_SE3_egovehicle.feather"), "unreadable_log",
     ("city_SE3_egovehicle.feather", "not a readable feather file")),
    ("av2_poses_missing", lambda d, n: (d / "city_SE3_egovehicle.feather").unlink(), "unreadable_log",
     ("city_SE3_egovehicle.feather", "missing")),
    ("av2_map_truncated", lambda d, n: cut(next((d / "map").iterdir())), "unreadable_log",
     ("log_map_archive_", "not a readable AV2 map archive (JSONDecodeError")),
    ("av2_map_not_an_archive", lambda d, n: next((d / "map").iterdir()).write_text('{"lane_segments": 3}'),
     "unreadable_log", ("log_map_archive_", "not an AV2 map archive of the expected layout")),
    ("av2_without_map", lambda d, n: shutil.rmtree(d / "map"), "unreadable_log",
     ("/map", "no log_map_archive_*.json")),
    ("av2_without_annotations", lambda d, n: (d / "annotations.feather").unlink(), "no_annotations", None),
    ("av2_stray_file", lambda d, n: (d.parent / "notes.txt").write_text("x"), "not_a_log_folder", None),
    ("sn_truncated", lambda d, n: cut(n / SN_FILE, 5000), "unreadable_log",
     (SN_FILE, "not a readable ScenarioNet scenario pickle")),
    ("sn_not_a_pickle", lambda d, n: (n / SN_FILE).write_text("id,ts\n1,2\n"), "unreadable_log",
     (SN_FILE, "not a readable ScenarioNet scenario pickle")),
    ("sn_not_a_scenario", lambda d, n: (n / SN_FILE).write_bytes(pickle.dumps({"id": "x"})), "unreadable_log",
     (SN_FILE, "not a ScenarioNet scenario of the expected layout (KeyError")),
    ("sn_index_file", lambda d, n: (n / "dataset_summary.pkl").write_bytes(pickle.dumps({})), "scenarionet_index",
     None),
    ("sn_other_file", lambda d, n: (n / "README.txt").write_text("x"), "not_a_scenario", None),
]


@pytest.fixture
def real_copy(tmp_path):
    """../shared/real's AV2 log and one ScenarioNet scene, copied (the originals are never touched)."""
    skip_without_real()
    shutil.copytree(REAL / "av2" / AV2_LOG, tmp_path / "src" / "av2" / AV2_LOG)
    (tmp_path / "src" / "nuscenes_scenarionet").mkdir()
    shutil.copy(REAL / "nuscenes_scenarionet" / SN_FILE, tmp_path / "src" / "nuscenes_scenarionet")
    return tmp_path / "src"


@pytest.mark.parametrize("case, breakage, kind, error", REAL_CASES, ids=[c[0] for c in REAL_CASES])
def test_broken_real_logs_are_counted_or_named(real_copy, case, breakage, kind, error):
    """The real-log cases of the bad-input matrix: each broken AV2 / ScenarioNet file or folder is reported (skip kind, one line)
    while the others are read; the loader of that file stops with one line naming it; no file changes."""
    d, n = real_copy / "av2" / AV2_LOG, real_copy / "nuscenes_scenarionet"
    breakage(d, n)
    before = sha1_tree(real_copy)
    report = real.logs.Report()
    units = real.logs.real_units("real", real_copy, "test", CFG, report)
    hit = [u for u in units if (SN_FILE if case.startswith("sn_") else AV2_LOG) in u.name]
    for u in hit if kind == "unreadable_log" else []:   # the broken log (loading a healthy one costs seconds)
        assert u.load() == []
    assert report.counts() == {kind: 1}, report.rows
    line = report.line("real")
    assert "\n" not in line and f"{kind} 1" in line
    if error is not None:
        load = real.nuscenes.load_scenarionet if case.startswith("sn_") else real.av2.load_av2
        with pytest.raises(real.scene.LogFormatError) as e:
            load(n / SN_FILE if case.startswith("sn_") else d, CFG)
        msg = str(e.value)
        assert "\n" not in msg and error[0] in msg.split(": ")[0] and error[1] in msg, msg
    assert sha1_tree(real_copy) == before


def test_av2_annotation_table_recognised_by_its_columns(real_copy, real_scenes):
    """An AV2 log is read by what its annotation table holds, whatever the file is called (AV2's scenario-mining
    sm_annotations.feather, val_annotations.feather, annotations_v2.feather, boxes.feather) and whatever extra
    columns it has: each name is the table load_av2 reads, and under the least telling name (no "annotation" in it,
    an extra column) the log gives the same samples as the shared one. A folder with no table is listed as skipped in
    the one line build_cache prints; a table that lacks a needed column is skipped and counted, with the column named."""
    import pyarrow as pa
    d = real_copy / "av2" / AV2_LOG
    want = real.av2.AV2_COLUMNS["annotations"]
    table = real.av2.read_feather(d / "annotations.feather", want)
    old = d / "annotations.feather"
    for name in ("sm_annotations.feather", "val_annotations.feather", "annotations_v2.feather", "boxes.feather"):
        old = old.rename(d / name)
        found, why = real.av2.av2_annotations(d)
        assert (found, why) == (old, "")
        got = real.av2.read_feather(found, want)
        assert all(np.array_equal(got[c], table[c]) for c in want)
    name = "boxes.feather"
    feather_edit(d / name, lambda t: t.append_column("num_interior_pts", pa.array(np.arange(t.num_rows))))
    (real_copy / "av2" / "not-a-log").mkdir()
    (real_copy / "nuscenes_scenarionet" / SN_FILE).unlink()
    report = real.logs.Report()
    got = real.logs.load_source("real", real_copy, cfg=CFG, report=report)
    assert [s.token for s in got] == [s.token for s in real_scenes[0]]
    np.testing.assert_array_equal(np.stack([s.expert for s in got]), np.stack([s.expert for s in real_scenes[0]]))
    for a, b in zip(got, real_scenes[0]):
        np.testing.assert_array_equal(a.metric_cache.obj_boxes, b.metric_cache.obj_boxes)
    line = report.line("real")
    assert "read test 1 logs (av2 1) / 19 scenes" in line and "no_annotations 1" in line and "av2/not-a-log" in line
    feather_edit(d / name, lambda t: t.drop(["tz_m"]))
    (real_copy / "av2" / "not-a-log").rmdir()
    report = real.logs.Report()
    with pytest.raises(FileNotFoundError):
        real.logs.real_units("real", real_copy, "test", CFG, report)
    assert report.counts() == {"no_annotations": 1}
    assert f"{name} lacks column(s) tz_m" in report.rows[0][3], report.rows
    with pytest.raises(real.scene.LogFormatError, match=f"{name} lacks column.s. tz_m; it needs timestamp_ns"):
        real.av2.load_av2(d, CFG)
