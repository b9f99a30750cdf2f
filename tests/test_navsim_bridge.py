"""NAVSIM v1.1 bridge: the recorded in-environment run (tests/fixtures/navsim_v11_check.json, written by
tests/navsim_v11_check.py) checked without NAVSIM, and, where NAVSIM v1.1 is importable, the same checks live.

    python -m pytest -q tests/test_navsim_bridge.py                     # project env: the fixture checks
    PYTHONPATH=$NAVSIM:$NUPLAN $NAVSIM_PY -m pytest -q tests/test_navsim_bridge.py   # NAVSIM env: + live checks
"""
import importlib.util
import json
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
import navsim_v11_check as check  # noqa: E402

HAS_NAVSIM = importlib.util.find_spec("navsim") is not None and importlib.util.find_spec("nuplan") is not None
needs_navsim = pytest.mark.skipif(not HAS_NAVSIM, reason="NAVSIM v1.1 + nuplan-devkit not importable (a separate "
                                  "environment: shared/spec/navsim_env.md)")


@pytest.fixture(scope="module")
def fx():
    return json.loads(check.FIXTURE.read_text())


# ------------------------------------------------------------------------------------------------ without NAVSIM
def test_scorer_reproduces_navsim_pdm_score(fx):
    """Our scorer on the recorded inputs gives NAVSIM's recorded pdm_score: discrete sub-scores exactly, EP and score
    within 1e-6 (spec tolerance), for every candidate of every scene, in NAVSIM's global frame and in our local one."""
    import scorer
    n = 0
    for sc in fx["scenes"]:
        cands = check.candidates(sc, fx["anchors"])
        for frame in ("global", "local"):
            got = check.results_dict(scorer.score(check.scene_cache(sc, frame), cands))
            for k in check.KEYS:
                want, have = np.asarray(sc["navsim"][k]), np.asarray(got[k])
                if k in check.DISCRETE:
                    np.testing.assert_array_equal(have, want, err_msg=f"{sc['token']} {k} ({frame})")
                else:
                    np.testing.assert_allclose(have, want, atol=1e-6, rtol=0, err_msg=f"{sc['token']} {k} ({frame})")
        n += len(cands)
    assert n == fx["agreement"]["global_frame"]["n"] == 680


def test_recorded_in_env_checks(fx):
    """What NAVSIM's own code said in the recorded run."""
    assert fx["versions"]["numpy"] == "1.23.4" and fx["versions"]["navsim"].startswith("3e8291b")
    logs = fx["logs"]
    assert logs["protocol"] == 5 and "numpy.core.numeric._frombuffer" in logs["globals_numpy_1_23"]
    assert {"can_bus", "cams", "lidar2global", "traffic_lights", "sample_next"} <= set(logs["frame_keys"])
    sl = fx["scene_loader"]
    assert sl["tokens_equal"] and sl["windows_default"] == 20 and sl["windows_frame_interval_1"] == 4 * (70 - 13)
    assert max(sl["max_abs_diff"][k] for k in ("history", "human")) < 1e-8
    assert sl["camera_image_shape"] == [1080, 1920, 3]
    ex = fx["export"]
    assert ex["first"]["written"] == 20 and ex["resumed"]["resumed"] == 20 and ex["resumed"]["written"] == 0
    assert ex["broken"]["written"] == 17 and ex["broken"]["skipped"] == {"frame_gap": 1, "missing_sensor_blob": 1,
                                                                         "no_metric_cache": 1, "unreadable_log": 1}
    assert all(v < 1e-8 for k, v in ex["max_abs_diff_vs_inputs"].items())
    sub = fx["submission"]
    assert sub["rc"] == 0 and sub["plans_equal"] and all(sub["metadata_equal"].values()) and sub["tokens"] == 20
    assert sub["authors"] == "A. One, B. Two" and sub["bytes_equal_in_navsim_order"]
    direct = fx["scripts"]["direct_pdm_score"]
    for name in ("run_pdm_score", "run_pdm_score_from_submission"):
        got = fx["scripts"][name]
        assert got["rc"] == 0 and set(got["scores"]) == set(direct)
        assert max(abs(got["scores"][t] - direct[t]) for t in direct) < 1e-12, name


@pytest.mark.xfail(strict=False, reason="real.py's restricted unpickler does not yet allow numpy's protocol-5 "
                                        "global numpy.(_)core.numeric._frombuffer (issue 15)")
def test_real_reads_protocol5_logs(tmp_path):
    import real
    frames = [dict(token="t", ego2global_translation=np.zeros(3))]
    (tmp_path / "log.pkl").write_bytes(pickle.dumps(frames, protocol=5))
    real.safe_load(tmp_path / "log.pkl", real.OPENSCENE_GLOBALS)


# ------------------------------------------------------------------------------------------------ with NAVSIM
@needs_navsim
def test_live_scene_loader_metric_cache_and_pdm_score(fx, tmp_path):
    """Two recorded scenes again through NAVSIM: logs -> SceneLoader -> MetricCache -> pdm_score, and export."""
    import cv2
    from navsim.common.dataclasses import SceneFilter, Trajectory
    from navsim.common.dataloader import MetricCacheLoader, SceneLoader
    from navsim.evaluate.pdm_score import pdm_score
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer, PDMScorerConfig
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    import navsim_bridge as nb
    scenes = fx["scenes"][:2]
    jpeg = cv2.imencode(".jpg", np.zeros((1080, 1920, 3), np.uint8))[1].tobytes()
    check.write_logs(scenes, tmp_path / "logs", tmp_path / "blobs", jpeg)
    filt = SceneFilter(frame_interval=None)
    loader = SceneLoader(tmp_path / "logs", tmp_path / "blobs", filt)
    assert sorted(loader.tokens) == sorted(sc["token"] for sc in scenes)
    paths = []
    for sc in scenes:
        path = tmp_path / "cache" / "log" / "unknown" / sc["token"] / "metric_cache.pkl"
        check.navsim_metric_cache(nb.scene_without_map(loader, sc["token"]), sc, path).dump()
        paths.append(str(path))
    (tmp_path / "cache" / "metadata").mkdir()
    (tmp_path / "cache" / "metadata" / "m.csv").write_text("file_name\n" + paths[0] + "\n")   # scene 1: no cache
    sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
    sim, scorer = PDMSimulator(sampling), PDMScorer(sampling, PDMScorerConfig())
    mc, sc = MetricCacheLoader(tmp_path / "cache").get_from_token(scenes[0]["token"]), scenes[0]
    for i, cand in enumerate(check.candidates(sc, fx["anchors"])[:4]):
        r = pdm_score(mc, Trajectory(cand), sampling, sim, scorer)
        assert r.no_at_fault_collisions == sc["navsim"]["nc"][i]
        assert r.time_to_collision_within_bound == sc["navsim"]["ttc"][i]
        assert abs(r.score - sc["navsim"]["score"][i]) < 1e-9
    s = nb.export(tmp_path / "logs", tmp_path / "blobs", tmp_path / "cache", filt, tmp_path / "out")
    assert s["written"] == 1 and s["skipped"] == {"no_metric_cache": 1}
    z = np.load(tmp_path / "out" / f"{sc['token']}.npz", allow_pickle=False)
    np.testing.assert_allclose(z["future"][:8], sc["human"], atol=1e-8)


@needs_navsim
def test_live_submission_and_agent(fx, tmp_path):
    """Submission checks (token set, NaN, authors) and EMPlanAgent's two plan sources."""
    import torch
    import navsim_bridge as nb
    tokens, plans = ["a", "b"], np.zeros((2, 8, 3), np.float32)
    with pytest.raises(nb.BridgeError, match="1 missing"):
        nb.write_submission(tmp_path / "s.pkl", tokens, plans, "t", "x", "e", "i", "c", expected=["a", "b", "c"])
    with pytest.raises(nb.BridgeError, match="finite"):
        nb.write_submission(tmp_path / "s.pkl", tokens, plans * np.nan, "t", "x", "e", "i", "c")
    assert not (tmp_path / "s.pkl").exists()
    nb.write_submission(tmp_path / "s.pkl", tokens, plans, "t", ["A. One", "B. Two"], "e", "i", "c", expected=tokens)
    sub = pickle.loads((tmp_path / "s.pkl").read_bytes())
    assert sub["authors"] == "A. One, B. Two" and sub["predictions"][0]["b"].poses.dtype == np.float32
    bev = dict(state_dict={"w": torch.zeros(2)}, anchors=torch.zeros(4, 8, 3), config=json.dumps({"input_mode": "bev"}))
    torch.save(bev, tmp_path / "bev.pt")
    with pytest.raises(nb.BridgeError, match="privileged"):
        nb.load_checkpoint(tmp_path / "bev.pt")
    torch.save(dict(bev, config=json.dumps({"input_mode": "camera"})), tmp_path / "cam.pt")
    agent = nb.EMPlanAgent(checkpoint_path=str(tmp_path / "cam.pt"))
    agent.initialize()
    assert agent.get_sensor_config().cam_f0 == [3] and agent.get_sensor_config().lidar_pc is False
    with pytest.raises(nb.BridgeError, match="exactly one"):
        nb.EMPlanAgent()
