"""The bad-input matrix: every bad input a new user may give, each as a case that asserts the one-line message (no
traceback, no newline), the exit status, and the sha1 of every file and folder that existed before (a failed start
creates nothing either).
Also: the readers (finetune.py, evaluate.py, data.py --stats) never write into a cache, a run that fails after
start-up leaves its run folder as it was, and a rebuild removes only the folders it marked as its own.

All on one tiny cache (8 / 2 / 2 scenes, 32 anchors) and a tiny 1-epoch model, in this process (`main([...])` raises
SystemExit); two real processes check the exit status as a shell sees it."""
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
import data  # noqa: E402
import evaluate  # noqa: E402
import finetune  # noqa: E402
import pretrain  # noqa: E402
from store import cache as store  # noqa: E402
from tiny import TINY_DATA, TINY_MODEL  # noqa: E402

RUN = ["--epochs", "1", "--batch_size", "4", "--workers", "1", "--device", "cpu"]
MAINS = {"pretrain": pretrain.main, "finetune": finetune.main, "evaluate": evaluate.main, "data": data.main}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The tiny cache, a Stage I EMPlan checkpoint and a Stage I single-trajectory (TransFuser-like) one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("made")
    base = [*TINY_DATA, *TINY_MODEL, *RUN, "--data.root", str(tmp / "data")]
    pretrain.main(base + ["--out", str(tmp / "ck" / "pretrain.pt"), "--run_dir", str(tmp / "runs" / "pretrain")])
    pretrain.main(base + ["--variant", "single", "--out", str(tmp / "single.pt"), "--run_dir", str(tmp / "runs" / "s")])
    yield tmp
    torch.set_num_threads(threads)


def snapshot(*folders):
    """sha1 of every file and 'dir' for every folder under the folders."""
    return {p: hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for f in folders for p in sorted(Path(f).rglob("*"))}


def stage1(w, root=None, *extra):
    """pretrain.py flags of the tiny run on `root` (the fixture's cache by default)."""
    return [*TINY_DATA, *TINY_MODEL, *RUN, "--data.root", root or w / "data", *extra]


def evaluation(w, ckdir, *extra):
    """evaluate.py flags on the fixture's cache (a later --data_root wins)."""
    return ["--ckpt_dir", ckdir, "--data_root", w / "data", "--workers", "1", "--device", "cpu", "--figures",
            "false", "--latency_repeats", "1", *extra]


def copy_cache(w, dst):
    shutil.copytree(w / "data", dst)
    return dst


def checkpoint(w, dst, src="ck/pretrain.pt", edit=None):
    """A copy of a fixture checkpoint, its config changed by edit(config) (e.g. another image size)."""
    ck = torch.load(w / src, weights_only=False)
    if edit:
        edit(ck["config"])
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, dst)
    return dst


def folder(path, **files):
    """A folder holding the given files (name -> text)."""
    path.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (path / name).write_text(text)
    return path


def outcome(main, argv, capsys):
    """(exit status, the message) of a failing in-process run; the message must be one line, not a traceback."""
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    code = e.value.code
    if isinstance(code, str):                                                # SystemExit("...") exits 1 with it
        status, msg = 1, code
    else:                                                                    # argparse: status 2, the line on stderr
        status, msg = code, capsys.readouterr().err.strip()
    assert msg and "\n" not in msg and "Traceback" not in msg, msg
    return status, msg


# ----------------------------------------------------------------------------- impossible flags: status 2

def safe_flags(script, w, d):
    """Flags that keep every path of a run in the test's folders, should a bad flag ever be accepted."""
    if script == "pretrain":
        return stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")
    if script == "finetune":
        return ["--init", w / "ck" / "pretrain.pt", "--out", d / "ft.pt", "--run_dir", d / "run", *RUN]
    if script == "evaluate":
        return evaluation(w, w / "ck", "--out_dir", d / "res")
    return ["--data.root", w / "data", *TINY_DATA]


FLAG_CASES = [  # script, flags, what the one line says
    ("pretrain", ["--data.heading_scale", "0"], "--data.heading_scale must be > 0, got 0.0"),
    ("pretrain", ["--data.seed", "-1"], "--data.seed must be >= 0, got -1"),
    ("pretrain", ["--seed", "-1"], "--seed must be >= 0, got -1"),
    ("pretrain", ["--model.n_bev_classes", "3"], "invalid choice: 3"),
    ("pretrain", ["--epochs", "0"], "--epochs must be >= 1, got 0"),
    ("pretrain", ["--epochs", "-1"], "--epochs must be >= 1, got -1"),
    ("pretrain", ["--eval_every", "0"], "--eval_every must be >= 1"),
    ("pretrain", ["--model.n_anchors", "0"], "--model.n_anchors must be >= 1"),
    ("pretrain", ["--data.shard_size", "0"], "--data.shard_size must be >= 1"),
    ("pretrain", ["--data.n_train", "0"], "--data.n_train must be >= 1"),
    ("pretrain", ["--data.image_hw", "64"], "--data.image_hw takes 2 values"),
    ("pretrain", ["--model.w", "0.1"], "--model.w takes 4 values"),
    ("pretrain", ["--loss.lambda_sim", "1"], "--loss.lambda_sim takes 5 values"),
    ("pretrain", ["--model.w", "nan", "0.5", "0.5", "1"], "--model.w must be a finite number"),
    ("pretrain", ["--model.w", "inf", "0.5", "0.5", "1"], "--model.w must be a finite number"),
    ("pretrain", ["--loss.tau_low", "-0.5"], "tau_low -0.5 must be below tau_high -0.6"),
    ("pretrain", ["--loss.sup", "bogus"], "invalid choice: 'bogus'"),
    ("finetune", ["--epochs", "0"], "--epochs must be >= 1"),
    ("finetune", ["--round_every", "0"], "--round_every must be >= 1"),
    ("finetune", ["--eval_every", "0"], "--eval_every must be >= 1"),
    ("finetune", ["--loss.sup", "bogus"], "invalid choice: 'bogus'"),
    ("finetune", ["--loss.set_rule", "bogus"], "invalid choice: 'bogus'"),
    ("finetune", ["--model.w", "nan", "0.5", "0.5", "1"], "--model.w must be a finite number"),
    ("data", ["--data.n_train", "0"], "--data.n_train must be >= 1"),
]


@pytest.mark.parametrize("script, flags, says", FLAG_CASES, ids=[f"{s}{' '.join(f)}" for s, f, _ in FLAG_CASES])
def test_impossible_flags(made, tmp_path, capsys, script, flags, says):
    argv = safe_flags(script, made, tmp_path) + flags                       # the bad flag last: it wins
    before = snapshot(made, tmp_path)
    status, msg = outcome(MAINS[script], argv, capsys)
    assert status == 2 and "error:" in msg and says in msg, msg
    assert snapshot(made, tmp_path) == before


# ----------------------------------------------------------------------------- bad paths and files: status 1 or 2
# each case: (script, setup(made, case folder) -> argv, status, what the one line says)

def foreign_meta(w, d):                       # another tool's meta.json beside the user's files: kept
    root = folder(d / "data", **{"meta.json": '{"tool": "other"}', "notes.txt": "mine"})
    return stage1(w, root, "--out", d / "ck.pt", "--run_dir", d / "run")


def meta_not_object(w, d):
    root = folder(d / "data", **{"meta.json": "[1, 2]", "notes.txt": "mine"})
    return stage1(w, root, "--out", d / "ck.pt", "--run_dir", d / "run")


def user_file_in_cache(w, d):                 # our cache with a user's file in it, rebuilt with another seed
    root = copy_cache(w, d / "data")
    (root / "notes.txt").write_text("mine")
    return stage1(w, root, "--data.seed", "1", "--out", d / "ck.pt", "--run_dir", d / "run")


def root_is_file(w, d):                       # never moved aside to <file>.old
    (d / "data").write_text("mine")
    return stage1(w, d / "data", "--out", d / "ck.pt", "--run_dir", d / "run")


def root_under_file(w, d):
    (d / "file").write_text("mine")
    return stage1(w, d / "file" / "data", "--out", d / "ck.pt", "--run_dir", d / "run")


def root_symlink(w, d):                       # a rebuild would rename the link and fail on it
    (d / "data").symlink_to(copy_cache(w, d / "real_data"))
    return stage1(w, d / "data", "--data.seed", "1", "--out", d / "ck.pt", "--run_dir", d / "run")


def building_not_ours(w, d):                  # never deleted by the rebuild
    copy_cache(w, d / "data")
    folder(d / "data.building", **{"user.txt": "mine"})
    return stage1(w, d / "data", "--data.seed", "1", "--out", d / "ck.pt", "--run_dir", d / "run")


def old_not_ours(w, d):                       # never deleted by the rebuild
    copy_cache(w, d / "data")
    folder(d / "data.old", **{"user.txt": "mine"})
    return stage1(w, d / "data", "--data.seed", "1", "--out", d / "ck.pt", "--run_dir", d / "run")


def old_user_cache(w, d):                     # a cache the user kept by renaming it <root>.old (was deleted)
    copy_cache(w, d / "data")
    copy_cache(w, d / "data.old")
    return stage1(w, d / "data", "--data.seed", "1", "--out", d / "ck.pt", "--run_dir", d / "run")


def navsim_over_synthetic(w, d):              # its meta.json kept through the devkit error
    root = copy_cache(w, d / "data")
    return stage1(w, root, "--source", "navsim", "--out", d / "ck.pt", "--run_dir", d / "run")


def real_bad_source(w, d):                    # the previous real cache stays, meta.json too
    syn = copy_cache(w, d / "syn")
    meta = json.loads((syn / "meta.json").read_text())
    meta["config"]["root"] = str(syn)
    (syn / "meta.json").write_text(json.dumps(meta))
    copy_cache(w, d / "real")
    (d / "no_logs").mkdir()
    return evaluation(w, d / "ck", "--source", "real", "--data_root", syn, "--source_root", d / "no_logs",
                      "--out_dir", d / "res")


def real_source_missing(w, d):
    return evaluation(w, d / "ck", "--source", "real", "--source_root", d / "missing", "--out_dir", d / "res")


def anchors_gone(w, d):                       # never refitted under the old anchors' targets
    root = copy_cache(w, d / "data")
    (root / "anchors_32.npy").unlink()
    return stage1(w, root, "--out", d / "ck.pt", "--run_dir", d / "run")


def dense_anchors_gone(w, d):                 # the same for the dense baseline's cached targets
    root = copy_cache(w, d / "data")
    np.savez(root / "dense_targets_64_b32_s0.npz", S_star=np.ones((8, 32, 5), np.float32))
    return stage1(w, root, "--variant", "dense", "--model.n_anchors", "64", "--dense_block", "32",
                  "--out", d / "ck.pt", "--run_dir", d / "run")


def anchor_experts_gone(w, d):                # a cache from before anchor_experts.npy, asked for a new N
    root = copy_cache(w, d / "data")
    (root / "anchor_experts.npy").unlink()
    return stage1(w, root, "--model.n_anchors", "16", "--out", d / "ck.pt", "--run_dir", d / "run")


def diagnose_single(w, d):
    return evaluation(w, w / "ck", "--diagnose", "--diagnose_ckpts", w / "single.pt", "--out_dir", d / "res")


def dense_block_too_big(w, d):                # was a traceback after the data build
    return stage1(w, None, "--variant", "dense", "--model.n_anchors", "32", "--dense_block", "64", "--out",
                  d / "ck.pt", "--run_dir", d / "run")


def other_camera_size(w, d):                  # refused, not evaluated
    def small(c):
        c["data"]["image_hw"] = c["model"]["image_hw"] = [32, 128]
    checkpoint(w, d / "ck" / "pretrain.pt", edit=small)
    return evaluation(w, d / "ck", "--out_dir", d / "res")


def single_as_finetune(w, d):                 # never reported as "EMPlan"
    checkpoint(w, d / "ck" / "pretrain.pt")
    checkpoint(w, d / "ck" / "finetune.pt", src="single.pt")
    return evaluation(w, d / "ck", "--out_dir", d / "res")


def pretrain_as_finetune(w, d):
    checkpoint(w, d / "ck" / "finetune.pt")
    return evaluation(w, d / "ck", "--out_dir", d / "res")


def emplan_as_ego_mlp(w, d):
    checkpoint(w, d / "ck" / "ego_mlp.pt")
    return evaluation(w, d / "ck", "--out_dir", d / "res")


def paper_as_ours(w, d):                      # a checkpoint of the paper's recipe under our recipe's row
    checkpoint(w, d / "ck" / "ours_pretrain.pt")
    return evaluation(w, d / "ck", "--out_dir", d / "res")


def ablation_as_reference(w, d):              # Table IV's SFLoss-off model saved as the paper's Stage I
    checkpoint(w, d / "ck" / "pretrain.pt", edit=lambda c: c["loss"].update(sim_focal=False))
    return evaluation(w, d / "ck", "--out_dir", d / "res", "--ablations")


def reference_as_ablation(w, d):              # the paper's Stage I saved as Table V's N = 128 row
    checkpoint(w, d / "ck" / "abl_n128.pt")
    return evaluation(w, d / "ck", "--out_dir", d / "res", "--ablations")


def config_of_other_recipe(w, d):             # a paper-recipe run's config.json replayed with --recipe ours
    return ["--config", w / "runs" / "pretrain" / "config.json", "--recipe", "ours", "--out", d / "ck.pt"]


def nan_weights(c):
    c["model"]["w"] = [float("nan"), 0.5, 0.5, 1.0]


def checkpoint_nan_weights(w, d):             # never scored as a valid planner
    checkpoint(w, d / "ck" / "pretrain.pt", edit=nan_weights)
    return evaluation(w, d / "ck", "--out_dir", d / "res")


def init_nan_weights(w, d):
    return ["--init", checkpoint(w, d / "nan.pt", edit=nan_weights), "--out", d / "ft.pt", "--run_dir", d / "run"]


def navsim_on_synthetic(w, d):                # --source navsim on a synthetic cache (was evaluated as navsim)
    checkpoint(w, d / "ck" / "pretrain.pt")
    return evaluation(w, d / "ck", "--source", "navsim", "--out_dir", d / "res")


def old_format(w, d):
    root = copy_cache(w, d / "data")
    meta = json.loads((root / "meta.json").read_text())
    (root / "meta.json").write_text(json.dumps({**meta, "format": 2}))
    return evaluation(w, d / "ck", "--data_root", root, "--out_dir", d / "res")


def data_root_is_file(w, d):
    (d / "data").write_text("mine")
    return evaluation(w, d / "ck", "--data_root", d / "data", "--out_dir", d / "res")


def truncated_checkpoint(w, d):
    (d / "ck").mkdir()
    (d / "ck" / "pretrain.pt").write_bytes((w / "ck" / "pretrain.pt").read_bytes()[:5000])
    return evaluation(w, d / "ck", "--out_dir", d / "res")


def ckpt_dir_is_file(w, d):
    (d / "ck").write_text("mine")
    return evaluation(w, d / "ck", "--out_dir", d / "res")


def export_without_emplan(w, d):              # the NAVSIM agent's export needs an EMPlan checkpoint
    (d / "ck").mkdir()
    return evaluation(w, d / "ck", "--export", d / "agent.pt", "--out_dir", d / "res")


def out_is_folder(w, d):                      # refused before an epoch is trained
    (d / "out").mkdir()
    return stage1(w, None, "--out", d / "out", "--run_dir", d / "run")


def finetune_out_is_folder(w, d):
    (d / "out").mkdir()
    return ["--init", w / "ck" / "pretrain.pt", "--out", d / "out", "--run_dir", d / "run"]


def out_is_user_file(w, d):                   # a file that is not a checkpoint is never overwritten
    (d / "notes.txt").write_text("mine")
    return stage1(w, None, "--out", d / "notes.txt", "--run_dir", d / "run")


def run_dir_is_file(w, d):
    (d / "run").write_text("mine")
    return stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")


def run_dir_user_config(w, d):                # e.g. --run_dir . in a project with its own config.json
    run = folder(d / "run", **{"config.json": '{"name": "mine"}'})
    return stage1(w, None, "--out", d / "ck.pt", "--run_dir", run)


def out_under_file(w, d):
    (d / "file").write_text("mine")
    return stage1(w, None, "--out", d / "file" / "ck.pt", "--run_dir", d / "run")


def init_is_folder(w, d):
    (d / "init").mkdir()
    return ["--init", d / "init", "--out", d / "ft.pt", "--run_dir", d / "run"]


def config_not_object(w, d):
    (d / "c.json").write_text("[1, 2]")
    return ["--config", d / "c.json", *stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")]


def config_wrong_type(w, d):                  # was a TypeError after the whole data build
    (d / "c.json").write_text('{"lr": "fast"}')
    return ["--config", d / "c.json", *stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")]


def stats_corrupt_shard(w, d):
    root = copy_cache(w, d / "data")
    shard = root / "test" / "shard_000.npz"
    shard.write_bytes(shard.read_bytes()[:1000])
    return ["--data.root", root, *TINY_DATA, "--stats"]


def stats_meta_not_object(w, d):
    root = copy_cache(w, d / "data")
    (root / "meta.json").write_text("[1, 2]")
    return ["--data.root", root, *TINY_DATA, "--stats"]


def stats_other_config(w, d):
    return ["--data.root", w / "data", *TINY_DATA, "--data.seed", "1", "--stats"]


# --- an output never writes over what the run did not make: its inputs, a cache, a user's file, another run's

def out_is_init(w, d):                        # Stage II over its own Stage I checkpoint
    ck = checkpoint(w, d / "ck" / "pretrain.pt")
    return ["--init", ck, "--out", ck, "--run_dir", d / "run", *RUN]


def export_over_user_file(w, d):
    (d / "notes.txt").write_text("mine")
    return evaluation(w, w / "ck", "--export", d / "notes.txt")


def export_over_checkpoint(w, d):             # the Stage I checkpoint beside the exported one
    ck = checkpoint(w, d / "ck" / "pretrain.pt")
    return evaluation(w, ck.parent, "--export", ck)


def export_is_folder(w, d):                   # no traceback, no .tmp left behind
    (d / "agent").mkdir()
    return evaluation(w, w / "ck", "--export", d / "agent")


def replay_over_finished_run(w, d):           # --config of a finished run: its --out is not replayed, nor overwritten
    ck = checkpoint(w, d / "checkpoints" / "pretrain.pt")
    run = folder(d / "runs" / "pretrain")
    shutil.copy(w / "runs" / "pretrain" / "config.json", run / "config.json")
    os.chdir(d)                                                               # the defaults: checkpoints/pretrain.pt
    return ["--config", run / "config.json", "--seed", "1", "--data.root", w / "data"]


def holder(code):
    """Another process that runs `code` (with store.cache imported as `cache`), then holds what it took for 60 s."""
    sleeper = subprocess.Popen([sys.executable, "-c", f"import sys, time; sys.path.insert(0, {str(REPO)!r}); "
                                f"from store import cache; {code}; print('held', flush=True); time.sleep(60)"],
                               stdout=subprocess.PIPE, text=True)
    LIVE.append(sleeper)
    assert sleeper.stdout.readline().strip() == "held"


def out_locked_by_another_run(w, d):          # two runs on one --out: the second stops at once
    holder(f"cache.claim({str(d / 'ck.pt')!r})")
    return stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")


def build_locked_by_another_build(w, d):      # two builds of one root
    folder(d / "data.building", **{store.BUILDING: json.dumps({"pid": os.getppid()})})
    holder(f"import fcntl, os; fcntl.flock(os.open({str(d / 'data.building' / store.BUILDING)!r}, os.O_RDONLY), "
           "fcntl.LOCK_EX)")
    return stage1(w, d / "data", "--out", d / "ck.pt", "--run_dir", d / "run")


def run_dir_in_cache(w, d):
    root = copy_cache(w, d / "data")
    return stage1(w, None, "--out", d / "ck.pt", "--run_dir", root / "run")


def out_dir_in_cache(w, d):
    root = copy_cache(w, d / "data")
    return evaluation(w, w / "ck", "--out_dir", root / "results")


# --- consistency checks: one line, before any work

def shard_deleted(w, d):                      # Stage II on a cache with one of its two training shards gone
    root = d / "data"
    data.main([str(a) for a in ["--data.root", root, *TINY_DATA, "--data.shard_size", "4", "--data.workers", "1",
                                "--n_anchors", "32"]])
    (root / "train" / "shard_000.npz").unlink()
    ck = checkpoint(w, d / "ck.pt", edit=lambda c: c["data"].update(root=str(root), shard_size=4))
    return ["--init", ck, "--out", d / "ft.pt", "--run_dir", d / "run", *RUN]


def synthetic_over_navsim_cache(w, d):        # a converted NAVSIM cache is never replaced by a synthetic one
    root = copy_cache(w, d / "data")
    meta = json.loads((root / "meta.json").read_text())
    (root / "meta.json").write_text(json.dumps({**meta, "source": {"kind": "navsim"}}))
    return stage1(w, root, "--out", d / "ck.pt", "--run_dir", d / "run")


def finetune_config_other_model(w, d):        # a --config that changes the model Stage II would train
    c = json.loads((w / "runs" / "pretrain" / "config.json").read_text())
    (d / "c.json").write_text(json.dumps({"model": {**c["model"], "d_model": 64}}))
    return ["--init", w / "ck" / "pretrain.pt", "--config", d / "c.json", "--out", d / "ft.pt", "--run_dir",
            d / "run", *RUN]


def diagnose_v2_cache(w, d):                  # the diagnosis compares with v1.1 scores: a v2 cache is refused
    data.main([str(a) for a in ["--data.root", d / "v2", *TINY_DATA, "--data.metric", "v2", "--data.workers", "1",
                                "--n_anchors", "32"]])
    return evaluation(w, w / "ck", "--diagnose", "--data_root", d / "v2", "--out_dir", d / "res")


def rerun_without_out(w, d):                  # `python pretrain.py --seed 1` after the main job, at its defaults
    checkpoint(w, d / "checkpoints" / "pretrain.pt")
    shutil.copytree(w / "runs" / "pretrain", d / "runs" / "pretrain")
    os.chdir(d)
    return stage1(w, None, "--seed", "1")


def rerun_same_run(w, d):                     # the same command again after it finished
    checkpoint(w, d / "ck.pt")
    return stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")


def out_is_init_via_linked_file(w, d):        # Stage II's --out a symbolic link to its --init
    checkpoint(w, d / "ck" / "pretrain.pt")
    (d / "link.pt").symlink_to(d / "ck" / "pretrain.pt")
    return ["--init", d / "ck" / "pretrain.pt", "--out", d / "link.pt", "--run_dir", d / "run", *RUN]


def out_is_init_via_linked_folder(w, d):      # ... or inside a symbolic link to its folder
    checkpoint(w, d / "ck" / "pretrain.pt")
    (d / "cklink").symlink_to(d / "ck")
    return ["--init", d / "ck" / "pretrain.pt", "--out", d / "cklink" / "pretrain.pt", "--run_dir", d / "run", *RUN]


def out_dir_holds_user_tables(w, d):          # a user's table1.md and csv/human.csv in --out_dir
    folder(d / "res", **{"table1.md": "my own notes on Table I\n"})
    folder(d / "res" / "csv", **{"human.csv": "a,b\n1,2\n"})
    return evaluation(w, w / "ck", "--out_dir", d / "res")


def user_file_at_lock(w, d):                  # a user's file at <out>.lock is never taken for a stale lock
    (d / "ck.pt.lock").write_text("12345\n")
    return stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")


def out_with_trailing_slash(w, d):            # was an epoch trained, then a failed save
    return stage1(w, None, "--out", f"{d / 'newdir'}/", "--run_dir", d / "run")


def replay_over_its_own_config(w, d):         # a replay whose checkpoint was moved away: its config.json stays
    shutil.copytree(w / "runs" / "pretrain", d / "runs" / "pretrain")
    os.chdir(d)
    return ["--config", "runs/pretrain/config.json"]


def out_dir_in_source_root(w, d):             # --source real never writes into the user's logs folder
    folder(d / "logs" / "av2")
    return evaluation(w, w / "ck", "--source", "real", "--source_root", d / "logs", "--out_dir", d / "logs" / "res")


def out_in_navsim_root(w, d):                 # --source navsim never writes into the user's OpenScene folder
    folder(d / "openscene" / "navsim_logs")
    return stage1(w, None, "--source", "navsim", "--navsim_root", d / "openscene", "--out",
                  d / "openscene" / "ck.pt", "--run_dir", d / "run")


def export_nan_weights(w, d):                 # a NaN network is never exported as a NAVSIM agent
    checkpoint(w, d / "ck" / "pretrain.pt")
    ck = torch.load(d / "ck" / "pretrain.pt", weights_only=False)
    next(v for v in ck["model"].values() if v.is_floating_point()).fill_(float("nan"))
    torch.save(ck, d / "ck" / "pretrain.pt")
    return ["--ckpt_dir", d / "ck", "--export", d / "agent.pt"]


def cache_read_by_a_running_run(w, d):        # a rebuild (another seed) of a cache a run is reading
    root = copy_cache(w, d / "data")
    holder(f"cache.reading({str(root)!r})")
    return ["--data.root", root, *TINY_DATA, "--data.seed", "5", "--data.workers", "1", "--n_anchors", "32"]


def config_unknown_group(w, d):
    (d / "c.json").write_text('{"optim": {"lr": 1}}')
    return ["--config", d / "c.json", *stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")]


def config_group_as_number(w, d):
    (d / "c.json").write_text('{"model": 3}')
    return ["--config", d / "c.json", *stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")]


def config_method_as_key(w, d):
    (d / "c.json").write_text('{"loss": {"check": 1}}')
    return ["--config", d / "c.json", *stage1(w, None, "--out", d / "ck.pt", "--run_dir", d / "run")]


PATH_CASES = [  # script, setup, status, what the one line says
    # writers replace or remove only what is provably theirs
    ("pretrain", foreign_meta, 1, "holds no dataset cache of this project"),
    ("pretrain", meta_not_object, 1, "holds no dataset cache of this project"),
    ("pretrain", user_file_in_cache, 1, "holds files this project did not write (notes.txt)"),
    ("pretrain", root_is_file, 1, "is a file, not a folder"),
    ("pretrain", root_under_file, 1, "is a file"),
    ("pretrain", root_symlink, 1, "is a symbolic link"),
    ("pretrain", building_not_ours, 1, "data.building exists and was not made by this project"),
    ("pretrain", old_not_ours, 1, "data.old exists and was not made by this project"),
    ("pretrain", old_user_cache, 1, "data.old exists and was not made by this project"),
    ("pretrain", navsim_over_synthetic, 1, "--source navsim:"),
    ("evaluate", real_bad_source, 1, "--source real: no real logs under"),
    ("evaluate", real_source_missing, 1, "no such folder"),
    # silently wrong before: stale targets, other inputs, the wrong checkpoint for a row, NaN reward weights
    ("pretrain", anchors_gone, 1, "anchors_32.npy is missing"),
    ("pretrain", dense_anchors_gone, 1, "dense_targets_64_b32_s0.npz exists but anchors_64.npy is missing"),
    ("pretrain", anchor_experts_gone, 1, "anchor_experts.npy is missing"),
    ("pretrain", dense_block_too_big, 1, "--dense_block 64 must be at most --model.n_anchors 32"),
    ("evaluate", other_camera_size, 1, "trained on other inputs than"),
    ("evaluate", single_as_finetune, 1, "is a pretrain checkpoint of variant single, but its row takes a finetune"),
    ("evaluate", pretrain_as_finetune, 1, "is a pretrain checkpoint of variant emplan, but its row takes a finetune"),
    ("evaluate", emplan_as_ego_mlp, 1, "its row takes a pretrain checkpoint of variant ego_mlp"),
    ("evaluate", diagnose_single, 1, "is a pretrain checkpoint of variant single, but its row takes a checkpoint of"),
    ("evaluate", paper_as_ours, 1, "holds recipe paper, but its row 'EMPlan w/o FT (--recipe ours)' (Table I) is of"),
    ("evaluate", ablation_as_reference, 1, "holds loss.sim_focal = False, the setting of the row 'offset off, SFLoss"),
    ("evaluate", reference_as_ablation, 1, "holds model.n_anchors = 32, but its row 'N = 128' (Table V) sets 128"),
    ("pretrain", config_of_other_recipe, 2, "replays a run of recipe paper, whose fields would override --recipe ours"),
    ("evaluate", checkpoint_nan_weights, 1, "--model.w must be a finite number"),
    ("finetune", init_nan_weights, 2, "--model.w must be a finite number"),
    ("evaluate", navsim_on_synthetic, 1, "holds a synthetic cache, not a navsim one"),
    ("evaluate", old_format, 1, "a cache of format 2"),
    ("evaluate", data_root_is_file, 1, "is a file, not a data folder"),
    ("evaluate", truncated_checkpoint, 1, "is corrupt or truncated"),
    ("evaluate", ckpt_dir_is_file, 1, "is a file, not a folder of checkpoints"),
    # finished work thrown away before: each is refused before any work
    ("evaluate", export_without_emplan, 1, "--export: no finetune.pt or pretrain.pt in"),
    ("pretrain", out_is_folder, 1, "is a folder; name the file"),
    ("finetune", finetune_out_is_folder, 1, "is a folder; name the file"),
    ("pretrain", out_is_user_file, 1, "exists and is not a checkpoint this project wrote"),
    ("pretrain", run_dir_is_file, 1, "is a file, not a folder"),
    ("pretrain", run_dir_user_config, 1, "holds a config.json that is not one of our run logs"),
    ("pretrain", out_under_file, 1, "cannot write to"),
    ("finetune", init_is_folder, 1, "is a folder, not a checkpoint file"),
    ("pretrain", config_not_object, 2, "not a config.json (it holds a list"),
    ("pretrain", config_wrong_type, 2, "--lr takes a value of type float, got 'fast'"),
    # readers name the file they failed on
    ("data", stats_corrupt_shard, 1, "test/shard_000.npz: corrupt or truncated"),
    ("data", stats_meta_not_object, 1, "is not the meta.json of one of our dataset caches"),
    ("data", stats_other_config, 1, "was built with another data config"),
    # an output never writes over what the run did not make
    ("finetune", out_is_init, 1, "is --init"),
    ("evaluate", export_over_user_file, 1, "exists and is not a planner export this project wrote"),
    ("evaluate", export_over_checkpoint, 1, "is inside --ckpt_dir"),
    ("evaluate", export_is_folder, 1, "is a folder; name the file"),
    ("pretrain", replay_over_finished_run, 2, "replays a run, and --out checkpoints/pretrain.pt exists"),
    ("pretrain", out_locked_by_another_run, 1, "is being written by another run (pid"),
    ("pretrain", build_locked_by_another_build, 1, "is being written by another build (pid"),
    ("pretrain", run_dir_in_cache, 1, "is inside the dataset cache"),
    ("evaluate", out_dir_in_cache, 1, "is inside the dataset cache"),
    # consistency: the cache against its meta.json, the source, the checkpoint, the metric
    ("finetune", shard_deleted, 1, "4 scenes in 1 shards, but meta.json counts 8 (a shard missing?)"),
    ("pretrain", synthetic_over_navsim_cache, 1, "holds a navsim cache converted from logs, not a synthetic one"),
    ("finetune", finetune_config_other_model, 1, "--config sets model.d_model 32 -> 64"),
    ("evaluate", diagnose_v2_cache, 1, "was built with --data.metric v2"),
    ("pretrain", config_unknown_group, 2, "unknown group optim"),
    ("pretrain", config_group_as_number, 2, "model is a group of fields"),
    ("pretrain", config_method_as_key, 2, "unknown field loss.check"),
    # a finished run or a user's file is never replaced by accident
    ("pretrain", rerun_without_out, 1, "holds a pretrain run of another config (seed 0 -> 1); nothing was changed"),
    ("pretrain", rerun_same_run, 1, "holds this run, finished (1 epochs); nothing was changed"),
    ("finetune", out_is_init_via_linked_file, 1, "is --init"),
    ("finetune", out_is_init_via_linked_folder, 1, "is --init"),
    ("evaluate", out_dir_holds_user_tables, 1, "holds table1.md, csv/human.csv, not written by evaluate.py"),
    ("pretrain", user_file_at_lock, 1, "ck.pt.lock exists and is not a lock this project took"),
    ("pretrain", out_with_trailing_slash, 1, "is a folder; name the file"),
    ("pretrain", replay_over_its_own_config, 1, "holds --config runs/pretrain/config.json, which this run would write"),
    ("evaluate", out_dir_in_source_root, 1, "is inside --source_root"),
    ("pretrain", out_in_navsim_root, 1, "is inside --navsim_root"),
    ("evaluate", export_nan_weights, 1, "non-finite weights"),
    ("data", cache_read_by_a_running_run, 1, "is read by a running run"),
]


LIVE = []          # processes a case starts (a run that holds a lock), ended after it


@pytest.mark.parametrize("script, setup, status, says", PATH_CASES, ids=[c[1].__name__ for c in PATH_CASES])
def test_bad_paths(made, tmp_path, capsys, monkeypatch, script, setup, status, says):
    monkeypatch.chdir(os.getcwd())                                           # a case may chdir; restored after it
    try:
        argv = setup(made, tmp_path)
        before = snapshot(made, tmp_path)
        got, msg = outcome(MAINS[script], argv, capsys)
        assert (got, says in msg) == (status, True), msg
        assert snapshot(made, tmp_path) == before
    finally:
        while LIVE:
            LIVE.pop().kill()


def data_py_root_is_file(w, d):
    (d / "data").write_text("mine")
    return ["--data.root", d / "data", *TINY_DATA]


@pytest.mark.parametrize("script, setup, says", [("data.py", data_py_root_is_file, "is a file, not a folder"),
                                                  ("evaluate.py", single_as_finetune, "its row takes a finetune")])
def test_a_real_process_exits_1_with_one_line(made, tmp_path, script, setup, says):
    argv = setup(made, tmp_path)
    before = snapshot(made, tmp_path)
    proc = subprocess.run([sys.executable, script, *map(str, argv)], cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=120)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(err) == 1 and says in err[0], proc.stderr[-2000:]
    assert snapshot(made, tmp_path) == before


# ----------------------------------------------------------------------------- readers never write

def reader_cache(w, d):
    """A copy of the cache without anchors and anchor targets: nothing a reader needs, all a writer would add."""
    root = copy_cache(w, d / "data")
    for p in [root / "anchors_32.npy", *root.glob("*/S_star_32.npz")]:
        p.unlink()
    return root


def as_navsim(root):
    meta = json.loads((root / "meta.json").read_text())
    (root / "meta.json").write_text(json.dumps({**meta, "source": {"kind": "navsim"}}))


@pytest.mark.parametrize("reader", ["finetune", "evaluate", "evaluate --source navsim", "data --stats"])
def test_readers_never_write(made, tmp_path, capsys, reader):
    root = reader_cache(made, tmp_path)
    ck = checkpoint(made, tmp_path / "ck" / "pretrain.pt", edit=lambda c: c["data"].update(root=str(root)))
    if reader == "finetune":
        argv = ["--init", ck, "--out", tmp_path / "ft.pt", "--run_dir", tmp_path / "run", *RUN]
    elif reader.startswith("evaluate"):
        argv = evaluation(made, ck.parent, "--data_root", root, "--out_dir", tmp_path / "res")
        if reader.endswith("navsim"):
            as_navsim(root)
            argv += ["--source", "navsim"]
    else:
        argv = ["--data.root", root, *TINY_DATA, "--stats"]
    before = snapshot(root)
    MAINS[reader.split()[0]]([str(a) for a in argv])
    assert snapshot(root) == before
    assert reader != "finetune" or (tmp_path / "ft.pt").is_file()


# ----------------------------------------------------------------------------- a run's files stay together

def test_failed_run_leaves_its_run_folder_as_it_was(made, tmp_path, monkeypatch, capsys):
    """A new run told to train over an earlier run's --out and --run_dir (--overwrite) that fails at its first step
    (a NaN loss) changes neither: config.json, log and checkpoint still describe the earlier run."""
    ck, run = tmp_path / "ck.pt", tmp_path / "run"
    shutil.copy(made / "ck" / "pretrain.pt", ck)
    shutil.copytree(made / "runs" / "pretrain", run)
    loss = pretrain.losses.L_total

    def nan_loss(out, batch, cfg):
        return loss(out, dict(batch, expert=batch["expert"] * float("nan")), cfg)
    monkeypatch.setattr(pretrain.losses, "L_total", nan_loss)
    before = snapshot(tmp_path)
    status, msg = outcome(pretrain.main, stage1(made, None, "--lr", "3e-4", "--out", ck, "--run_dir", run,
                                                "--overwrite", "true"), capsys)
    assert status == 1 and "non-finite loss at epoch 1 step 1" in msg, msg
    assert snapshot(tmp_path) == before


# ----------------------------------------------------------------------------- the swap of a rebuild

def test_rebuild_removes_only_the_folders_it_marked(made, tmp_path):
    """Rebuilding over our cache: the leftovers of an earlier killed swap (a marked .building and .old) are removed,
    the new cache is swapped in, and no .building / .old is left."""
    root = copy_cache(made, tmp_path / "data")
    building, old = store.side_folders(root)
    folder(building, **{store.BUILDING: "{}", "meta.json": "{}"})
    copy_cache(made, old)
    (old / store.RETIRED).write_text("{}")
    scenes = data.load_scenes(made / "data", "test")
    conf = {**data.cache_config(data.DataConfig(root=str(root))), "seed": 7}
    with store.CacheWriter(root, conf, shard_size=1) as w:
        w.add("test", scenes)
        w.close(counts={"test": len(scenes)})
    assert data.read_meta(root)["config"]["seed"] == 7 and len(data.load_scenes(root, "test")) == len(scenes)
    assert not building.exists() and not old.exists() and not (root / store.BUILDING).exists()


def test_an_unfinished_run_is_not_scored_as_its_row(made, tmp_path, capsys):
    """A checkpoint saved at the end of an epoch of a run that has more to go (interrupted, or still running) is
    listed as missing with how far it got, never scored as the finished row; the finished one beside it is."""
    ck = checkpoint(made, tmp_path / "ck" / "finetune.pt", edit=lambda c: c.update(epochs=3))
    raw = torch.load(ck, weights_only=False)
    torch.save({**raw, "stage": "finetune"}, ck)                           # Stage II, 1 of its 3 epochs done
    shutil.copy(made / "ck" / "pretrain.pt", tmp_path / "ck" / "pretrain.pt")
    evaluate.main([str(a) for a in evaluation(made, tmp_path / "ck", "--out_dir", tmp_path / "res")])
    table = (tmp_path / "res" / "table1.md").read_text()
    assert f"missing EMPlan (paper recipe): {ck} has 1 of its 3 epochs (an interrupted or running run" in table
    assert (tmp_path / "res" / "csv" / "emplan_wo_ft_paper_recipe.csv").is_file()
    assert not (tmp_path / "res" / "csv" / "emplan_paper_recipe.csv").exists()
