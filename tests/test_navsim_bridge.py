"""NAVSIM v1.1 bridge: the recorded in-environment run (tests/fixtures/navsim_v11_check.json and the export fixture
tests/fixtures/navsim_export/, written by tests/navsim_v11_check.py) checked without NAVSIM, the planner export of
`evaluate.py --export`, the rules that keep navsim_bridge.py runnable under NAVSIM's pins, and, where NAVSIM v1.1 is
importable, the bridge's own checks live.

    python -m pytest -q tests/test_navsim_bridge.py                     # project env: the fixture checks
    PYTHONPATH=$NAVSIM:$NUPLAN $NAVSIM_PY -m pytest -q tests/test_navsim_bridge.py -k live   # NAVSIM env
"""
import ast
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
needs_navsim = pytest.mark.skipif(not HAS_NAVSIM, reason="NAVSIM v1.1 + nuplan-devkit not importable (they need their "
                                  "own environment: docs/navsim.md)")
needs_project = pytest.mark.skipif(HAS_NAVSIM, reason="the project's environment (numpy 2, torch 2.13) only")


@pytest.fixture(scope="module")
def fx():
    return json.loads(check.FIXTURE.read_text())


# ------------------------------------------------------------------------------------------------ without NAVSIM
@needs_project
def test_scorer_reproduces_navsim_pdm_score(fx):
    """Our scorer on the recorded inputs gives NAVSIM's recorded pdm_score: discrete sub-scores exactly, EP and score
    within 1e-6 (spec tolerance), for every candidate of every scene (human, constant velocity, 32 anchors) and for
    the plans EMPlanAgent (our network) made inside NAVSIM, in NAVSIM's global frame and in our local one."""
    import scorer
    n = 0
    for sc in fx["scenes"]:
        for cands, navsim in ((check.candidates(sc, fx["anchors"]), sc["navsim"]),
                              (np.asarray(sc["agent_plan"], np.float64)[None], sc["agent_navsim"])):
            for frame in ("global", "local"):
                got = check.results_dict(scorer.score(check.scene_cache(sc, frame), cands))
                for k in check.KEYS:
                    want, have = np.asarray(navsim[k]), np.asarray(got[k])
                    if k in check.DISCRETE:
                        np.testing.assert_array_equal(have, want, err_msg=f"{sc['token']} {k} ({frame})")
                    else:
                        np.testing.assert_allclose(have, want, atol=1e-6, rtol=0, err_msg=f"{sc['token']} {k}")
            n += len(cands)
    assert n == fx["agreement"]["global_frame"]["n"] + 20 == 700
    assert len({round(sc["agent_navsim"]["score"][0], 3) for sc in fx["scenes"]}) > 5      # plans that differ


def test_recorded_in_env_checks(fx):
    """What NAVSIM's own code said in the recorded run, and what real.py made of NAVSIM's files there."""
    assert fx["versions"]["numpy"] == "1.23.4" and fx["versions"]["navsim"].startswith("3e8291b")
    assert fx["versions"]["nuplan_devkit"].startswith("ce3c323")
    logs = fx["logs"]
    assert logs["protocol"] == 5 and "numpy.core.numeric._frombuffer" in logs["globals_numpy_1_23"]
    assert {"can_bus", "cams", "lidar2global", "traffic_lights", "sample_next"} <= set(logs["frame_keys"])
    assert logs["real_read_log"] == "read" and logs["real_windows_frame_interval_1_equal"]     # protocol 5 read
    assert max(v for k, v in logs["real_scenes_max_abs_diff"].items()) < 1e-8             # camera exact too
    sl = fx["scene_loader"]
    assert sl["tokens_equal"] and sl["windows_default"] == 20 and sl["windows_frame_interval_1"] == 4 * (70 - 13)
    assert max(sl["max_abs_diff"][k] for k in ("history", "human")) < 1e-8
    assert sl["camera_image_shape"] == [1080, 1920, 3]
    ex = fx["export"]
    assert ex["first"]["written"] == 20 and ex["resumed"]["resumed"] == 20 and ex["resumed"]["written"] == 0
    assert ex["broken"]["written"] == 17 and ex["broken"]["skipped"] == {"frame_gap": 1, "missing_sensor_blob": 1,
                                                                         "no_metric_cache": 1, "unreadable_log": 1}
    assert ex["read"]["n"] == 20 and ex["read"]["tokens_equal"] and "skipped 0" in ex["read"]["report"]
    assert all(v < 1e-8 for v in ex["max_abs_diff_vs_inputs"].values()) and ex["strip_export_camera"] == 0
    for name, n in (("ours_vs_navsim", 680), ("agent_plans_ours_vs_navsim", 20)):      # export -> real.py -> scorer
        a = ex["scores"][name]
        assert a["n"] == n and all(v == n for v in a["discrete_exact"].values()) and a["max_abs_diff"]["score"] < 1e-6
    ag = fx["agent"]
    assert ag["sensor_config"] == {"cam_f0": [3], "cam_l0": [3], "cam_r0": [3]}
    assert "privileged" in ag["bev_checkpoint_refused"] and ag["export_keys"] == ["anchors", "config", "state_dict"]
    assert ag["strip_max_abs_diff_vs_project_camera"] == 0 and ag["plans_max_abs_diff_vs_project_env"] < 1e-4
    assert all(v == 20 for v in ag["ours_vs_navsim_global_frame"]["discrete_exact"].values())
    sub = fx["submission"]
    assert sub["rc"] == 0 and sub["plans_equal"] and all(sub["metadata_equal"].values()) and sub["tokens"] == 20
    assert sub["authors"] == "A. One, B. Two" and sub["bytes_equal"] and sub["cli_rc"] == 0 and sub["cli_bytes_equal"]
    direct = fx["scripts"]["direct_pdm_score"]
    for name in ("run_pdm_score", "run_pdm_score_from_submission"):
        got = fx["scripts"][name]
        assert got["rc"] == 0 and set(got["scores"]) == set(direct)
        assert max(abs(got["scores"][t] - direct[t]) for t in direct) < 1e-12, name
    assert all(fx["scene_filters"].values()) and len(fx["scene_filters"]) >= 7           # real.read_scene_filter
    nav = fx["scene_filter_values"]
    assert nav["navtrain"]["frame_interval"] == 1 and nav["navtrain"]["lengths"] == {"log_names": 1192,
                                                                                    "tokens": 103288}
    assert nav["navtest"]["frame_interval"] == 1 and nav["navtest"]["lengths"]["tokens"] == 12146


@needs_project
def test_export_fixture_reads_back_to_navsim_scores(fx, tmp_path):
    """Three tokens as navsim_bridge.py exported them inside NAVSIM (tests/fixtures/navsim_export/) -> real.py ->
    the recorded scenes, and scorer.py on them gives NAVSIM's pdm_score of every candidate and of the agent's plan."""
    import data
    from real import logs as real
    import scorer
    (tmp_path / f"{check.SPLIT}.yaml").write_text("num_history_frames: 4\n")      # only its name finds the folder
    cfg = data.DataConfig(image_hw=None)
    report = real.Report()
    got = real.load_source("navsim", check.EXPORT_FIXTURE, check.SPLIT, cfg,
                           scene_filter=tmp_path / f"{check.SPLIT}.yaml", report=report)
    by_token = {sc["token"]: sc for sc in fx["scenes"]}
    assert sorted(s.token for s in got) == sorted(fx["export_fixture"]["tokens"]) and report.counts() == {}
    for s in got:
        sc = by_token[s.token]
        assert max(check.scene_diffs(s, sc).values()) < 1e-8
        for cands, navsim in ((check.candidates(sc, fx["anchors"]), sc["navsim"]),
                              (np.asarray(sc["agent_plan"], np.float64)[None], sc["agent_navsim"])):
            have = check.results_dict(scorer.score(s.metric_cache, cands))
            for k in check.KEYS:
                if k in check.DISCRETE:
                    np.testing.assert_array_equal(have[k], navsim[k], err_msg=f"{s.token} {k}")
                else:
                    np.testing.assert_allclose(have[k], navsim[k], atol=1e-6, rtol=0, err_msg=f"{s.token} {k}")
        assert s.bev.shape == tuple(cfg.bev_hw) and s.family == "navsim-las_vegas"


def imports(path):
    names = set()
    for node in ast.walk(ast.parse(Path(path).read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_bridge_runs_under_navsims_pins():
    """navsim_bridge.py runs inside NAVSIM v1.1 (Python 3.9, torch 2.0.1, numpy 1.23): of this project it imports
    model.py and config.py only, model.py only torch, config.py and the standard library, config.py only the standard
    library; all three parse as Python 3.9; nothing of ours imports the bridge."""
    if not hasattr(sys, "stdlib_module_names"):
        pytest.skip("needs Python >= 3.10 (sys.stdlib_module_names)")
    ours = {p.stem for p in REPO.glob("*.py")} | {"pdm", "analysis", "real"}
    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    bridge = REPO / "real" / "navsim_bridge.py"
    assert imports(bridge) & ours == {"config", "model"}
    assert imports(REPO / "model.py") - stdlib == {"torch", "config"}
    assert imports(REPO / "config.py") - stdlib == set()
    for path in (bridge, REPO / "real" / "__init__.py", REPO / "model.py", REPO / "config.py"):
        ast.parse(path.read_text(), feature_version=(3, 9))
    assert not [n for n in ast.walk(ast.parse((REPO / "real" / "__init__.py").read_text()))     # the package loads
                if isinstance(n, (ast.Import, ast.ImportFrom))]                                    # nothing
    files = [p for p in REPO.rglob("*.py") if p != bridge and "tests" not in p.parts]
    assert not [p.name for p in files if "navsim_bridge" in {a for n in ast.walk(ast.parse(p.read_text()))
                                                             if isinstance(n, ast.ImportFrom) for a in
                                                             [n.module or ""] + [x.name for x in n.names]}]


@needs_project
def test_evaluate_export_is_weights_only_and_refuses_bev(tmp_path, capsys):
    """`python evaluate.py --export` writes tensors and one JSON string only (torch.load(weights_only=True), no numpy
    arrays: NAVSIM's numpy 1.23 reads it); the network rebuilt from it plans exactly as the checkpoint's; a planner
    that reads the ground-truth BEV is refused in one line."""
    import torch
    import common
    import config
    import evaluate
    import model
    import pretrain
    cfg = pretrain.parse(["--model.d_model", "32", "--model.n_heads", "2", "--model.n_layers", "1", "--model.d_ffn",
                          "64", "--model.cnn_channels", "8", "16", "16", "32", "--model.n_anchors", "16"])
    torch.manual_seed(0)
    anchors = torch.randn(16, 8, 3)
    net = model.build_model(cfg.model, anchors)
    common.save_checkpoint(tmp_path / "ck" / "pretrain.pt", "pretrain", net, torch.optim.AdamW(net.parameters()), 1,
                           anchors, cfg, [])
    evaluate.main(["--ckpt_dir", str(tmp_path / "ck"), "--export", str(tmp_path / "agent.pt")])
    assert "exported" in capsys.readouterr().out
    ex = torch.load(tmp_path / "agent.pt", weights_only=True)
    assert sorted(ex) == ["anchors", "config", "state_dict"] and isinstance(ex["config"], str)
    assert all(isinstance(v, torch.Tensor) for v in ex["state_dict"].values())
    meta = json.loads(ex["config"])
    again = model.build_model(config.from_dict(model.ModelConfig, meta["model"]), ex["anchors"])
    again.load_state_dict(ex["state_dict"])
    batch = {"camera": torch.rand(2, 3, *cfg.model.image_hw), "status": torch.randn(2, 8)}
    assert torch.equal(again.eval().plan(batch), net.eval().plan(batch))
    assert meta["data"]["image_hw"] == list(cfg.data.image_hw) and meta["format"] == "emplan-navsim-agent/1"
    cfg.model.input_mode = "bev"
    common.save_checkpoint(tmp_path / "bev" / "pretrain.pt", "pretrain", model.build_model(cfg.model, anchors),
                           torch.optim.AdamW(net.parameters()), 1, anchors, cfg, [])
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--ckpt_dir", str(tmp_path / "bev"), "--export", str(tmp_path / "bev.pt")])
    assert "privileged" in str(e.value) and "\n" not in str(e.value) and not (tmp_path / "bev.pt").exists()
    with pytest.raises(SystemExit, match="no finetune.pt or pretrain.pt in"):
        evaluate.main(["--ckpt_dir", str(tmp_path / "none"), "--export", str(tmp_path / "x.pt")])


# ------------------------------------------------------------------------------------------------ with NAVSIM
@needs_navsim
def test_live_submission_checks(tmp_path):
    """The checks NAVSIM's run_create_submission_pickle.py does not make: token set, NaN, duplicates, metadata
    (authors with commas kept whole, a list of names joined); nothing is written when one fails."""
    from real import navsim_bridge as nb
    tokens, plans = ["a", "b"], np.zeros((2, 8, 3), np.float32)
    meta = ("t", "A. One, B. Two", "e", "i", "c")
    for kw, says in ((dict(expected=["a", "b", "c"]), "1 missing"), (dict(plans=plans * np.nan), "NaN"),
                     (dict(tokens=["a", "a"]), "duplicate"), (dict(plans=plans[:, :4]), "expected (2, 8, 3)"),
                     (dict(meta=("t", "", "e", "i", "c")), "authors")):
        args = {**dict(tokens=tokens, plans=plans, meta=meta, expected=tokens), **kw}
        with pytest.raises(nb.BridgeError, match=says.replace("(", r"\(").replace(")", r"\)")):
            nb.write_submission(tmp_path / "s.pkl", args["tokens"], args["plans"], *args["meta"],
                                expected=args["expected"])
        assert not (tmp_path / "s.pkl").exists()
    nb.write_submission(tmp_path / "s.pkl", tokens, plans, "t", ["A. One", "B. Two"], "e", "i", "c", expected=tokens)
    sub = pickle.loads((tmp_path / "s.pkl").read_bytes())
    assert sub["authors"] == "A. One, B. Two" and sub["predictions"][0]["b"].poses.dtype == np.float32


@needs_navsim
def test_live_agent_refuses_bad_checkpoints(fx, tmp_path):
    import torch
    from real import navsim_bridge as nb
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(nb.BridgeError, match="not a weights-only planner export"):
        nb.EMPlanAgent(str(tmp_path / "junk.pt"))
    torch.save(dict(state_dict={}, anchors=torch.zeros(1, 8, 3), config=json.dumps({"model": {"input_mode": "bev"}})),
               tmp_path / "bev.pt")
    with pytest.raises(nb.BridgeError, match="privileged"):
        nb.EMPlanAgent(str(tmp_path / "bev.pt"))
