"""NAVSIM v1.1 bridge: the recorded in-environment run (tests/fixtures/navsim_v11_check.json and the export fixture
tests/fixtures/navsim_export/, written by tests/navsim_v11_check.py) checked without NAVSIM, the planner export of
`evaluate.py --export`, the rules that keep real/navsim_bridge.py runnable under NAVSIM's pins, and, inside a NAVSIM
v1.1 environment, the live path: synthetic OpenScene logs, NAVSIM's SceneLoader and pdm_score, the export, and
EMPlanAgent in NAVSIM's agent interface, each against our side.

    python -m pytest -q tests/test_navsim_bridge.py                                  # project env (live: skipped)
    source $NV/env.sh && $NV/venv/bin/python -m pytest -q tests/test_navsim_bridge.py   # NAVSIM env (docs/navsim.md)
"""
import ast
import importlib.util
import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
import navsim_v11_check as check  # noqa: E402

# NAVSIM's environment: navsim and nuplan importable under NAVSIM's numpy 1.23 (a project shell with env.sh sourced
# has them on PYTHONPATH but numpy 2: that is not NAVSIM's environment, and its live tests would fail there)
HAS_NAVSIM = importlib.util.find_spec("navsim") is not None and importlib.util.find_spec("nuplan") is not None \
    and int(np.__version__.split(".")[0]) < 2
LIVE = "source $NV/env.sh && $NV/venv/bin/python -m pytest -q tests/test_navsim_bridge.py"
needs_navsim = pytest.mark.skipif(not HAS_NAVSIM, reason="NAVSIM v1.1 + nuplan-devkit not importable here: build their "
                                  f"environment as docs/navsim.md says, then run `{LIVE}`")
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
    assert all(fx["scene_filters"].values()) and len(fx["scene_filters"]) >= 7  # real.openscene.read_scene_filter
    nav = fx["scene_filter_values"]
    assert nav["navtrain"]["frame_interval"] == 1 and nav["navtrain"]["lengths"] == {"log_names": 1192,
                                                                                    "tokens": 103288}
    assert nav["navtest"]["frame_interval"] == 1 and nav["navtest"]["lengths"]["tokens"] == 12146


@needs_project
def test_export_fixture_reads_back_to_navsim_scores(fx, tmp_path):
    """Three tokens as navsim_bridge.py exported them inside NAVSIM (tests/fixtures/navsim_export/) -> real.py ->
    the recorded scenes, and scorer.py on them gives NAVSIM's pdm_score of every candidate and of the agent's plan."""
    import data
    import real.logs
    import scorer
    (tmp_path / f"{check.SPLIT}.yaml").write_text("num_history_frames: 4\n")      # only its name finds the folder
    cfg = data.DataConfig(image_hw=None)
    report = real.logs.Report()
    got = real.logs.load_source("navsim", check.EXPORT_FIXTURE, check.SPLIT, cfg,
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
        assert s.bev.shape == tuple(cfg.bev_hw) and s.family.startswith("navsim-")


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
    ours = {p.stem for p in REPO.glob("*.py")} | {"pdm", "store", "analysis", "real"}
    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    bridge = REPO / "real" / "navsim_bridge.py"
    assert imports(bridge) & ours == {"config", "model"}
    assert imports(REPO / "model.py") - stdlib == {"torch", "config"}
    assert imports(REPO / "config.py") - stdlib == set()
    for path in (bridge, REPO / "real" / "__init__.py", REPO / "model.py", REPO / "config.py"):
        ast.parse(path.read_text(), feature_version=(3, 9))
    assert not [n for n in ast.walk(ast.parse((REPO / "real" / "__init__.py").read_text()))     # the package loads
                if isinstance(n, (ast.Import, ast.ImportFrom))]                                    # nothing
    files = [p for p in project_files("*.py") if p != bridge and "tests" not in p.relative_to(REPO).parts]
    assert not [p.name for p in files if "navsim_bridge" in {a for n in ast.walk(ast.parse(p.read_text()))
                                                             if isinstance(n, ast.ImportFrom) for a in
                                                             [n.module or ""] + [x.name for x in n.names]}]


def project_files(pattern):
    """The project's files matching pattern: what git tracks (never a .venv, site-packages or a build folder), or,
    outside a git checkout, the top level and the project's folders."""
    git = subprocess.run(["git", "ls-files", "-z", "--", pattern], cwd=REPO, capture_output=True)
    if git.returncode == 0 and git.stdout:
        return [REPO / f for f in git.stdout.decode().split("\0") if f and (REPO / f).is_file()]
    return [p for d in ("", "pdm", "store", "analysis", "real", "tests") for p in (REPO / d).glob(pattern)]


def python39():
    """A Python 3.9 interpreter (NAVSIM v1.1's), on PATH or in pyenv's folder; None if there is none."""
    import glob
    import shutil
    found = [shutil.which("python3.9")] + sorted(glob.glob(str(Path.home() / ".pyenv/versions/3.9*/bin/python3.9")))
    for exe in filter(None, found):
        if subprocess.run([exe, "-c", "import sys; assert sys.version_info[:2] == (3, 9)"],
                          capture_output=True).returncode == 0:
            return exe
    return None


def runtime_annotations_39(path):
    """Annotations Python 3.9 evaluates at import and cannot: `X | Y` and builtin generics such as list[int], in a file
    without `from __future__ import annotations`."""
    tree = ast.parse(Path(path).read_text())
    if any(isinstance(n, ast.ImportFrom) and n.module == "__future__" and any(a.name == "annotations" for a in n.names)
           for n in tree.body):
        return []
    notes = [n.annotation for n in ast.walk(tree) if isinstance(n, (ast.arg, ast.AnnAssign)) and n.annotation]
    notes += [n.returns for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.returns]
    bad = []
    for note in notes:
        for n in ast.walk(note):
            if isinstance(n, ast.BinOp) and isinstance(n.op, ast.BitOr):
                bad.append(f"{path.name}:{n.lineno} X | Y")
            if isinstance(n, ast.Subscript) and isinstance(n.value, ast.Name) and \
                    n.value.id in ("list", "dict", "tuple", "set", "frozenset", "type"):
                bad.append(f"{path.name}:{n.lineno} {n.value.id}[...]")
    return bad


def test_bridge_compiles_and_imports_under_python_39(tmp_path):
    """Everything of ours the bridge loads compiles under a real Python 3.9, config.py imports there and builds a
    config, and no annotation needs a newer Python at import. (torch and NAVSIM are not installed for 3.9 here, so
    model.py and the bridge are compiled, not imported; inside a NAVSIM environment test_live_* import them.)"""
    exe = python39()
    if exe is None:
        pytest.skip("no Python 3.9 interpreter (pyenv install 3.9 or a NAVSIM environment provides one)")
    files = [REPO / "config.py", REPO / "model.py", REPO / "real" / "__init__.py", REPO / "real" / "navsim_bridge.py"]
    code = ("import sys; [compile(open(f).read(), f, 'exec') for f in sys.argv[1:]]; "
            "sys.path.insert(0, {repo!r}); import config, dataclasses; "
            "C = dataclasses.make_dataclass('C', [('x', int, config.arg(1, 'x', lo=0))]); "
            "assert config.parse_config(C, ['--x', '3']).x == 3").format(repo=str(REPO))
    done = subprocess.run([exe, "-c", code, *map(str, files)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert [b for f in files for b in runtime_annotations_39(f)] == []
    (tmp_path / "new.py").write_text("def f(x: int | None) -> list[int]:\n    return [x]\n")   # 3.9 fails at import
    assert runtime_annotations_39(tmp_path / "new.py") == ["new.py:1 X | Y", "new.py:1 list[...]"]
    assert subprocess.run([exe, str(tmp_path / "new.py")], capture_output=True).returncode != 0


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


def assert_scores_equal(have, want, where):
    """Discrete sub-scores exactly, EP and the score within 1e-6 (the spec's tolerance)."""
    for k in check.KEYS:
        if k in check.DISCRETE:
            np.testing.assert_array_equal(have[k], want[k], err_msg=f"{where} {k}")
        else:
            np.testing.assert_allclose(have[k], want[k], atol=1e-6, rtol=0, err_msg=f"{where} {k}")


@needs_navsim
def test_live_logs_export_agent_and_pdm_score(fx, tmp_path):
    """Inside NAVSIM v1.1, on one synthetic OpenScene log of five recorded scenes (map "us-nv-las-vegas-strip", a
    random camera strip each): NAVSIM's SceneLoader reads every token; NAVSIM's pdm_score on real NAVSIM metric caches
    agrees with our scorer on every candidate (the human, constant velocity, 32 anchors); `export` -> real/logs.py
    gives scenes that our scorer scores the same, with the strip exact; EMPlanAgent, built from what `python
    evaluate.py --export` writes and run through NAVSIM's agent interface on the log's camera blobs, plans what our
    network plans on the same strip, and pdm_score of its plan agrees with our scorer."""
    import cv2
    import torch
    import navsim
    from hydra.utils import instantiate
    from omegaconf import OmegaConf
    from navsim.common.dataclasses import SceneFilter, Trajectory
    from navsim.common.dataloader import MetricCacheLoader, SceneLoader
    from navsim.evaluate.pdm_score import pdm_score
    import common
    import data
    import evaluate
    import pretrain
    import scorer
    import real.logs
    from real import navsim_bridge as nb
    torch.set_num_threads(1)
    scenes, anchors = [dict(sc) for sc in fx["scenes"][:check.LOG_SCENES]], np.asarray(fx["anchors"])
    tokens, rng = [sc["token"] for sc in scenes], np.random.default_rng(0)
    strips = {}
    for sc in scenes:                                            # the current frame's L0, F0, R0 blobs of each scene
        strips[sc["token"]] = rng.integers(0, 256, (64, 256, 3), dtype=np.uint8)
        sc["blobs"] = {cam: f"blobs/{sc['token']}/{cam}.png" for cam in check.STRIP_CAMS}
        for cam, img in zip(check.STRIP_CAMS, check.blow_up(strips[sc["token"]])):
            (tmp_path / sc["blobs"][cam]).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(tmp_path / sc["blobs"][cam]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    logs, blobs = tmp_path / "navsim_logs" / check.SPLIT, tmp_path / "sensor_blobs" / check.SPLIT
    jpeg = cv2.imencode(".jpg", np.full((1080, 1920, 3), 90, np.uint8))[1].tobytes()
    names = check.write_logs(scenes, logs, blobs, jpeg, tmp_path)
    assert pickle.loads((logs / f"{names[0]}.pkl").read_bytes())[0]["map_location"] == "us-nv-las-vegas-strip"
    filt = SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=None, has_route=True)
    loader = SceneLoader(logs, blobs, filt)
    assert sorted(loader.tokens) == sorted(tokens)

    # NAVSIM's pdm_score on NAVSIM metric caches against our scorer, every candidate
    cache_dir, paths = tmp_path / "metric_cache", []
    for sc in scenes:
        scene = nb.scene_without_map(loader, sc["token"])
        path = cache_dir / scene.scene_metadata.log_name / "unknown" / sc["token"] / "metric_cache.pkl"
        check.navsim_metric_cache(scene, sc, path).dump()
        paths.append(str(path))
    (cache_dir / "metadata").mkdir()
    (cache_dir / "metadata" / "metric_cache_metadata_node_0.csv").write_text("file_name\n" + "\n".join(paths) + "\n")
    devkit = Path(navsim.__file__).resolve().parents[1]
    cfg = OmegaConf.load(devkit / "navsim/planning/script/config/pdm_scoring/default_scoring_parameters.yaml")
    simulator, pdm_scorer, mc_loader = instantiate(cfg.simulator), instantiate(cfg.scorer), MetricCacheLoader(cache_dir)

    def navsim_scores(token, trajectories):
        rows = [list(map(float, __import__("dataclasses").astuple(pdm_score(
            mc_loader.get_from_token(token), Trajectory(np.asarray(t)), simulator.proposal_sampling, simulator,
            pdm_scorer)))) for t in trajectories]
        return {k: [r[i] for r in rows] for i, k in enumerate(check.KEYS)}
    theirs = {}
    for sc in scenes:
        cands = check.candidates(sc, anchors)
        theirs[sc["token"]] = navsim_scores(sc["token"], cands)
        assert_scores_equal(check.results_dict(scorer.score(check.scene_cache(sc), cands)), theirs[sc["token"]],
                            sc["token"])
        assert_scores_equal(theirs[sc["token"]], sc["navsim"], f"{sc['token']} (recorded)")

    # the export, read back with real/logs.py: the same scenes, the same scores, the strip exact
    filter_yaml = tmp_path / f"{check.SPLIT}.yaml"
    filter_yaml.write_text("num_history_frames: 4\nnum_future_frames: 10\nframe_interval: null\nhas_route: true\n"
                           "tokens:\n" + "".join(f"  - '{t}'\n" for t in tokens))
    summary = nb.export(logs, blobs, cache_dir, nb.load_scene_filter(filter_yaml), tmp_path / "exports" / check.SPLIT)
    assert (summary["written"], summary["skipped"]) == (len(scenes), {})
    none = tmp_path / "none.yaml"                                  # a filter that matches no token: an error, no folder
    none.write_text("num_history_frames: 4\nnum_future_frames: 10\nframe_interval: null\ntokens:\n  - 'nope'\n")
    with pytest.raises(nb.BridgeError, match=f"the scene filter {none} matches no token of the 1 log.s. in {logs}"):
        nb.export(logs, blobs, cache_dir, nb.load_scene_filter(none), tmp_path / "nothing",
                  filter_name=f"the scene filter {none}")
    assert not (tmp_path / "nothing").exists()
    got = real.logs.load_source("navsim", tmp_path / "exports", check.SPLIT, data.DataConfig(image_hw=(64, 256)),
                                scene_filter=filter_yaml, sensor_root=blobs)
    assert sorted(s.token for s in got) == sorted(tokens)
    by_token = {sc["token"]: sc for sc in scenes}
    for s in got:
        np.testing.assert_array_equal(s.camera, strips[s.token])
        assert_scores_equal(check.results_dict(scorer.score(s.metric_cache, check.candidates(by_token[s.token],
                                                                                             anchors))),
                            theirs[s.token], f"{s.token} (export)")

    # EMPlanAgent from `python evaluate.py --export` in NAVSIM's agent interface, against our network on the strip
    flags = ["--model.d_model", "32", "--model.n_heads", "2", "--model.n_layers", "1", "--model.d_ffn", "64",
             "--model.cnn_channels", "8", "16", "16", "32", "--model.n_anchors", str(len(anchors))]
    run = pretrain.parse(flags)
    torch.manual_seed(0)
    net = pretrain.model_lib.build_model(run.model, torch.as_tensor(anchors).float()).eval()
    common.save_checkpoint(tmp_path / "ck" / "pretrain.pt", "pretrain", net, torch.optim.AdamW(net.parameters()), 1,
                           torch.as_tensor(anchors).float(), run, [])
    evaluate.main(["--ckpt_dir", str(tmp_path / "ck"), "--export", str(tmp_path / "emplan_navsim.pt")])
    agent = nb.EMPlanAgent(str(tmp_path / "emplan_navsim.pt"))
    agent.initialize()
    with_cams = SceneLoader(logs, blobs, filt, agent.get_sensor_config())
    for sc in scenes:
        plan = agent.compute_trajectory(with_cams.get_agent_input_from_token(sc["token"])).poses
        status = torch.tensor(np.r_[sc["command"], sc["ego"][3:7]], dtype=torch.float32)[None]
        camera = torch.from_numpy(strips[sc["token"]]).permute(2, 0, 1).float()[None] / 255.0
        ours = net.plan({"camera": camera, "status": status})[0].numpy()
        assert np.abs(plan - ours).max() < 1e-4, sc["token"]
        assert_scores_equal(check.results_dict(scorer.score(check.scene_cache(sc), plan[None].astype(np.float64))),
                            navsim_scores(sc["token"], [plan]), f"{sc['token']} (agent)")
