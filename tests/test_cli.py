"""The project's layout and its one command line: no file imports a file above it (no script imports a script),
every flag a script shows reaches its config, and each Eq. (6) / Stage I / Stage II knob set on the command line
arrives where it is used (the losses, the model's reward, the optimiser) in tiny real runs."""
import ast
import json
import math
import subprocess
import sys
import typing
from dataclasses import fields, is_dataclass
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
import config  # noqa: E402
import data  # noqa: E402
import evaluate  # noqa: E402
import finetune  # noqa: E402
import losses  # noqa: E402
import model  # noqa: E402
import pretrain  # noqa: E402

# the pipeline, bottom to top (README "Files"), by module name (a folder's file is folder.file): a file may import
# only files of a lower layer; the top level holds the design card's files and three more
LAYERS = [{"config"}, {"pdm.simulation", "pdm.geometry", "pdm.comfort"}, {"pdm.metrics"}, {"pdm.closed"}, {"scorer", "model"},
          {"world", "losses", "real.navsim_bridge"}, {"store.cache"}, {"data"}, {"real.scene"},
          {"real.av2", "real.nuscenes", "real.openscene"}, {"real.logs"}, {"common"}, {"real.export"},
          {"analysis.diagnosis", "analysis.figures", "analysis.experiments"}, {"analysis.tables"},
          {"pretrain", "finetune", "evaluate"}]
LAYER = {name: i for i, group in enumerate(LAYERS) for name in group}
FOLDERS = ("pdm", "store", "analysis", "real")
DESIGN_CARD = {"model", "losses", "scorer", "data", "pretrain", "finetune", "evaluate"}


def our_modules():
    """{module name: path} of every .py file of the project outside tests/ (folders' __init__.py left out)."""
    files = {p.stem: p for p in REPO.glob("*.py")}
    for folder in FOLDERS:
        files.update({f"{folder}.{p.stem}": p for p in (REPO / folder).glob("*.py") if p.stem != "__init__"})
    return files


def module_imports(path, ours):
    """The project modules a file imports, anywhere in it (a function's import counts too): `import scorer` ->
    scorer, `from pdm import geometry` and `from pdm.geometry import boxes_overlap` -> pdm.geometry."""
    names = set()
    for node in ast.walk(ast.parse(Path(path).read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return names & set(ours)


def test_no_file_imports_a_file_above_it():
    files = our_modules()
    assert set(files) <= set(LAYER), f"a file without a layer: {set(files) - set(LAYER)}"
    for name, path in files.items():
        for dep in module_imports(path, files):
            assert LAYER[dep] < LAYER[name], f"{name} imports {dep} (layer {LAYER[dep]} >= {LAYER[name]})"


def test_top_level_is_the_design_card_and_three_more():
    """The top level holds the files of the paper's stages and the benchmark, plus at most three that a reader needs
    to follow one run; everything else sits in a folder named for its tier."""
    top = {p.stem for p in REPO.glob("*.py")}
    assert DESIGN_CARD <= top and len(top - DESIGN_CARD) <= 3, sorted(top - DESIGN_CARD)


def test_stages_load_no_real_log_reader():
    """A stage that does not read real data never loads real/logs.py: Stage II, the run machinery and the synthetic
    default of Stage I and the evaluation (checked in a fresh interpreter, after importing each)."""
    code = ("import sys; sys.path.insert(0, {repo!r}); import pretrain, finetune, evaluate, common; "
            "bad = sorted(m for m in sys.modules if m.startswith('real') or m.startswith('analysis.diagnosis')); "
            "print(bad); sys.exit(1 if bad else 0)").format(repo=str(REPO))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def other_value(v, meta, item=int):
    """A valid non-default value for a field (None if its bounds allow only the default); item: the element type of
    an empty tuple field."""
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if isinstance(v, bool):
        return not v
    if choices:
        return next((c for c in choices if c != v), None)
    if isinstance(v, str):
        return v + "_x"
    if isinstance(v, tuple):
        if not v:
            return (item(1),)
        items = [other_value(x, meta) for x in v]
        return None if None in items else tuple(items)
    if isinstance(v, int):
        for x in (2 * v, v + 1, v - 1):                                      # 2 v keeps d_model % n_heads == 0
            if x != v and (lo is None or x >= lo) and (hi is None or x <= hi):
                return x
        return None
    x = v * 0.9 if v else 0.5
    return x if x != v and (lo is None or x >= lo) and (hi is None or x <= hi) else None


def field_info(cls, dotted):
    """(metadata, element type of a tuple field) of a dotted field."""
    *path, name = dotted.split(".")
    for p in path:
        cls = next(f for f in fields(cls) if f.name == p).default_factory
    item = [a for a in typing.get_args(typing.get_type_hints(cls).get(name)) if a is not Ellipsis]
    return next(f for f in fields(cls) if f.name == name).metadata, (item[0] if item else int)


def get(cfg, dotted):
    for p in dotted.split("."):
        cfg = getattr(cfg, p)
    return cfg


def flag_args(dotted, value):
    items = value if isinstance(value, tuple) else (value,)
    return ["--" + dotted, *map(str, items)]


@pytest.fixture(scope="module")
def stage1(tmp_path_factory):
    """A tiny cache and a one-epoch Stage I checkpoint (the --init of the Stage II runs below)."""
    tmp = tmp_path_factory.mktemp("cli")
    args = ["--data.root", tmp / "data", "--data.anchor_pool", "64",
            "--data.n_train", "8", "--data.n_val", "2", "--data.n_test", "2",
            "--data.anchor_sizes", "32", "--model.n_anchors", "32", "--model.d_model", "32", "--model.n_heads", "2",
            "--model.n_layers", "1", "--model.d_ffn", "64", "--model.cnn_channels", "8", "16", "16", "32",
            "--epochs", "1", "--batch_size", "4", "--workers", "1", "--device", "cpu",
            "--out", tmp / "pre.pt", "--run_dir", tmp / "run_pre"]
    torch.set_num_threads(1)
    pretrain.main([str(a) for a in args])
    return tmp, [str(a) for a in args]


@pytest.mark.parametrize("script", ["pretrain", "finetune", "evaluate", "data", "model"])
def test_every_flag_reaches_the_config(script, stage1):
    """Each flag the script shows, set alone to another valid value, is in the resolved config: nothing is
    overwritten after parsing (the trap of the earlier --loss.w, --model.variant and --model.image_hw flags)."""
    tmp, _ = stage1
    mod = {"pretrain": pretrain, "finetune": finetune, "evaluate": evaluate, "data": data, "model": model}[script]
    parse = {"pretrain": pretrain.parse, "finetune": finetune.parse}.get(script,
                                                                          lambda a: config.parse_config(mod.Config, a))
    extra = ["--init", str(tmp / "pre.pt")] if script == "finetune" else []
    names = config.flag_names(mod.Config)
    assert names, script
    for dotted in names:
        if dotted in ("config", "init"):
            continue
        value = other_value(get(mod.Config(), dotted), *field_info(mod.Config, dotted))
        if value is None:
            continue
        cfg = parse(extra + flag_args(dotted, value))
        assert get(cfg, dotted) == value, f"{script}.py --{dotted} {value} did not arrive: {get(cfg, dotted)}"


def test_impossible_values_stop_before_any_work(capsys):
    for argv, says in ((["--epochs", "0"], "--epochs must be >= 1"), (["--batch_size", "0"], "--batch_size"),
                       (["--model.n_anchors", "0"], "--model.n_anchors must be >= 1"),
                       (["--loss.q_low", "0.9"], "q_low 0.9 must be below q_high"),
                       (["--loss.sup", "none", "--loss.sup_heads", "im"], "sup_heads im needs sup reward"),
                       (["--data.image_hw", "64"], "--data.image_hw takes 2 values"),
                       (["--model.w", "0.1", "0.5"], "--model.w takes 4 values"),
                       (["--loss.sup", "bogus"], "invalid choice: 'bogus'"),
                       (["--variant", "hydra"], "invalid choice: 'hydra'"),
                       (["--lr", "nan"], "--lr must be a finite number")):
        with pytest.raises(SystemExit) as e:
            pretrain.parse(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and says in err[0], (argv, err)


def test_presets_and_config_replay(stage1):
    tmp, args = stage1
    assert pretrain.parse([]).epochs == 12 and pretrain.parse(["--preset", "paper"]).epochs == 35
    assert pretrain.parse(["--preset", "paper"]).model.d_model == 256
    dense = pretrain.parse(["--variant", "dense"]).model
    assert (dense.n_anchors, dense.use_offset, dense.anchor_self_attn, dense.variant) == (8192, False, False, "emplan")
    assert pretrain.parse(["--variant", "dense", "--model.n_anchors", "512"]).model.n_anchors == 512
    saved = json.loads((tmp / "run_pre" / "config.json").read_text())
    new = ["--out", str(tmp / "replay.pt")]
    replay = config.to_dict(pretrain.parse(["--config", str(tmp / "run_pre" / "config.json"), *new]))
    assert {k: v for k, v in replay.items() if k not in ("out", "run_dir")} == \
        {k: v for k, v in saved.items() if k not in ("out", "run_dir")}
    assert (replay["out"], replay["run_dir"]) == (str(tmp / "replay.pt"), str(tmp / "replay_run"))   # not replayed:
    # the run folder follows --out (outside checkpoints/: beside it, named after it)
    assert pretrain.parse(["--config", str(tmp / "run_pre" / "config.json"), "--lr", "0.001", *new]).lr == 0.001


def non_default(cls, skip=()):
    """{dotted field: another valid value} for every non-nested field of cls (as flags: --loss.<field>)."""
    out = {}
    for f in fields(cls):
        if f.name in skip or is_dataclass(getattr(cls(), f.name)):
            continue
        v = other_value(getattr(cls(), f.name), f.metadata)
        if v is not None:
            out[f.name] = v
    return out


def capture(monkeypatch, module, name):
    """Patch module.<name> to record its arguments on every call."""
    seen, fn = [], getattr(module, name)

    def recording(*a, **k):
        seen.append((a, k))
        return fn(*a, **k)
    monkeypatch.setattr(module, name, recording)
    return seen


def test_stage1_knobs_and_reward_weights_arrive(stage1, monkeypatch):
    """Every --loss.* field of Eq. (4)-(5) and --model.w reach L_total's config and the model's R (Eq. 6)."""
    tmp, args = stage1
    knobs = non_default(losses.LossConfig)
    w = (0.2, 0.4, 0.6, 0.8)
    seen = capture(monkeypatch, losses, "L_total")
    flags = [a for k, v in knobs.items() for a in flag_args("loss." + k, v)] + flag_args("model.w", w)
    pretrain.main(args + ["--out", str(tmp / "knobs.pt"), "--run_dir", str(tmp / "run_knobs"), "--lr", "3e-4",
                          "--weight_decay", "0.05"] + flags)
    (out, batch, cfg), _ = seen[0]
    assert {k: getattr(cfg, k) for k in knobs} == knobs
    R = model.reward_R(out["S_im_logits"].log_softmax(-1), torch.nn.functional.logsigmoid(out["S_sim_logits"]), w)
    assert torch.allclose(out["R"], R)
    ck = torch.load(tmp / "knobs.pt", weights_only=False)
    assert ck["optimizer"]["param_groups"][0]["lr"] == 3e-4 and ck["optimizer"]["param_groups"][0]["weight_decay"] == 0.05


def test_stage2_knobs_and_reward_weights_arrive(stage1, monkeypatch):
    """Every Stage II --loss.* field, --model.w (for R and R*), and the Stage II run knobs arrive."""
    tmp, _ = stage1
    knobs = non_default(losses.LossConfig)
    knobs["sup"] = "score"                                                    # the knob that uses the most fields
    del knobs["sup_heads"]      # only with a reward supervision (LossConfig.check); its effect: test_losses.py
    w = (0.2, 0.4, 0.6, 0.8)
    seen = capture(monkeypatch, losses, "L_finetune")
    flags = [a for k, v in knobs.items() for a in flag_args("loss." + k, v)] + flag_args("model.w", w)
    finetune.main(["--init", str(tmp / "pre.pt"), "--out", str(tmp / "ft.pt"), "--run_dir", str(tmp / "run_ft"),
                   "--epochs", "3", "--round_every", "2", "--eval_every", "2", "--batch_size", "4", "--lr", "2e-5",
                   "--weight_decay", "0.02", "--workers", "1", "--device", "cpu"] + flags)
    (out, R_ref, cand, S_eval, expert, w_seen, cfg), _ = seen[0]
    assert w_seen == w and {k: getattr(cfg, k) for k in knobs} == knobs
    R = model.reward_R(out["S_im_logits"].log_softmax(-1), torch.nn.functional.logsigmoid(out["S_sim_logits"]), w)
    assert torch.allclose(out["R"], R) and torch.allclose(R_ref, R.detach(), atol=1e-6)   # pi_ref uses w too
    ck = torch.load(tmp / "ft.pt", weights_only=False)
    assert ck["optimizer"]["param_groups"][0]["lr"] == 2e-5 and ck["optimizer"]["param_groups"][0]["weight_decay"] == 0.02
    hist = ck["history"][1:]
    assert [r["epoch"] for r in hist] == [1, 2, 3] and len(seen) == 3 * 2     # 8 scenes / batch 4 = 2 steps
    assert [r["round_s"] > 0 for r in hist] == [True, False, True]             # candidates at epochs 1 and 3
    assert ["val_PDMS" in r for r in hist] == [False, True, True]              # every 2nd epoch and the last
    assert ck["config"]["model"]["w"] == list(w) and math.isfinite(hist[-1]["loss"])


def weights(path):
    return torch.load(path, weights_only=False)["model"]


def test_recipes_set_their_fields_and_flags_win():
    """The defaults are the paper's recipe; --recipe ours sets its six departures (Stage I's four here, a cache and a
    checkpoint of its own), an explicit flag beats the recipe, and the Hydra-MDP-like baseline keeps the paper's
    parallel scorer whatever the recipe."""
    paper, ours = pretrain.parse([]), pretrain.parse(["--recipe", "ours"])
    assert (paper.model.score_refined, paper.model.traj_bev, paper.refine_every, paper.data.anchor_pool) == \
        (False, False, 0, 0)
    assert (ours.model.score_refined, ours.model.traj_bev, ours.refine_every, ours.data.anchor_pool) == \
        (True, True, 3, 4096)
    assert (paper.data.root, paper.out) == ("data/synthetic", "checkpoints/pretrain.pt")
    assert (ours.data.root, ours.out, ours.run_dir) == ("data/synthetic_ours", "checkpoints/ours_pretrain.pt",
                                                        "runs/ours_pretrain")
    assert pretrain.parse(["--recipe", "ours", "--model.traj_bev", "false"]).model.traj_bev is False
    assert pretrain.parse(["--recipe", "ours", "--source", "navsim"]).data.root == "data/navsim_ours"
    assert pretrain.parse(["--preset", "paper", "--recipe", "ours"]).model.d_model == 256      # sizes and recipe
    dense = pretrain.parse(["--recipe", "ours", "--variant", "dense"])
    assert (dense.model.score_refined, dense.model.traj_bev, dense.refine_every) == (False, False, 0)
    assert losses.LossConfig().sim_ft == 0 and losses.LossConfig().im_ft == 0                # the paper's Stage II


def test_recipe_ours_equals_its_explicit_flags(stage1, tmp_path):
    """--recipe ours trains exactly what its flags train: the same weights after four tiny Stage I epochs (a round
    of refined targets included) and after a Stage II epoch, whose recipe comes from the Stage I checkpoint unless
    --recipe is given."""
    _, args = stage1                                   # its tiny cache (the pool's 64 experts, as a flag here)
    small = args + ["--epochs", "4", "--eval_every", "4"]
    explicit = ["--model.score_refined", "true", "--model.traj_bev", "true", "--refine_every", "3"]
    for name, extra in (("recipe", ["--recipe", "ours"]), ("flags", explicit)):
        pretrain.main(small + extra + ["--out", str(tmp_path / f"{name}.pt"), "--run_dir", str(tmp_path / name)])
    a, b = weights(tmp_path / "recipe.pt"), weights(tmp_path / "flags.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    stage2 = ["--epochs", "1", "--batch_size", "4", "--workers", "1", "--device", "cpu"]
    finetune.main(stage2 + ["--init", str(tmp_path / "recipe.pt"), "--out", str(tmp_path / "ft_recipe.pt"),
                            "--run_dir", str(tmp_path / "ft_recipe")])
    finetune.main(stage2 + ["--init", str(tmp_path / "flags.pt"), "--loss.sim_ft", "1", "--loss.im_ft", "1",
                            "--out", str(tmp_path / "ft_flags.pt"), "--run_dir", str(tmp_path / "ft_flags")])
    a, b = weights(tmp_path / "ft_recipe.pt"), weights(tmp_path / "ft_flags.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    ck = torch.load(tmp_path / "ft_recipe.pt", weights_only=False)["config"]
    assert ck["recipe"] == "ours" and (ck["loss"]["sim_ft"], ck["loss"]["im_ft"]) == (1.0, 1.0)
    paper = finetune.parse(["--init", str(tmp_path / "recipe.pt"), "--recipe", "paper"])
    assert (paper.loss.sim_ft, paper.loss.im_ft, paper.out) == (0.0, 0.0, "checkpoints/finetune.pt")
