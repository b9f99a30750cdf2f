"""Reliability of the training scripts on a tiny synthetic split in a temporary folder: a run killed by a real SIGTERM
and resumed ends bit-identical to an uninterrupted one (CPU), checkpoints are atomic under SIGKILL, a NaN loss stops
the run and keeps the last good checkpoint, every bad input gives a one-line error with a non-zero status and leaves
existing files byte-identical, evaluation marks failing scenes invalid, and a 2-process torchrun (gloo) run matches a
single-process run with the same global batch."""
import dataclasses
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
import common  # noqa: E402
import data  # noqa: E402
import evaluate  # noqa: E402
import finetune  # noqa: E402
import pretrain  # noqa: E402

# tiny sizes (3 steps of 8 scenes per epoch); one thread in this process and in the subprocesses, so that runs in either
# place give the same bits (float summation order depends on the thread count)
TINY_DATA = ["--data.n_train", "24", "--data.n_val", "3", "--data.n_test", "6", "--data.anchor_sizes", "64"]
TINY_MODEL = ["--model.n_anchors", "64", "--model.d_model", "32", "--model.n_heads", "2", "--model.n_layers", "1",
              "--model.d_ffn", "64", "--model.cnn_channels", "8", "16", "16", "32"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Builds the tiny cache once; returns (tmp folder, its data root, the common flags of a 2-epoch Stage I run)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("rel")
    root = tmp / "data"
    data.build_cache(data.DataConfig(root=str(root), n_train=24, n_val=3, n_test=6, anchor_sizes=(64,), workers=2),
                     n_anchors=64)
    flags = ["--data.root", str(root), *TINY_DATA, *TINY_MODEL, "--epochs", "2", "--batch_size", "8",
              "--workers", "1", "--device", "cpu"]
    yield tmp, root, flags
    torch.set_num_threads(threads)


def train(args, script=pretrain):
    script.main([str(a) for a in args])


def spawn(*args):
    return subprocess.Popen([sys.executable, *map(str, args)], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def snapshot(*folders):
    """sha1 of every file under the folders: 'byte-identical' before and after a failing run."""
    return {p: hashlib.sha1(p.read_bytes()).hexdigest() for f in folders for p in sorted(Path(f).rglob("*"))
            if p.is_file()}


def run_dir(tmp, name):
    return ["--out", tmp / name / "ck.pt", "--run_dir", tmp / name / "run"]


@pytest.fixture(scope="module")
def reference(tiny):
    """An uninterrupted 2-epoch Stage I run: its checkpoint."""
    tmp, root, flags = tiny
    train(flags + run_dir(tmp, "ref"))
    return torch.load(tmp / "ref" / "ck.pt", weights_only=False)


def test_sigterm_then_resume_equals_uninterrupted(tiny, reference):
    tmp, root, flags = tiny
    ck = tmp / "killed" / "ck.pt"
    proc = spawn("pretrain.py", *flags, *run_dir(tmp, "killed"))
    t0 = time.time()
    while not ck.exists():                                                    # the epoch-1 checkpoint
        assert proc.poll() is None and time.time() - t0 < 120, proc.communicate()
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "stopped by SIGTERM" in err and "--resume true" in err
    stop = torch.load(ck, weights_only=False)
    where = f"epoch {stop['epoch']} step {stop.get('step', 0)}"              # inside epoch 2 or right after epoch 1
    assert stop["epoch"] == 1, where
    train(flags + run_dir(tmp, "killed") + ["--resume", "true"])
    final = torch.load(ck, weights_only=False)
    assert final["epoch"] == 2 and final.keys() >= {"model", "optimizer", "rng"}
    for k, v in reference["model"].items():
        assert torch.equal(v, final["model"][k]), f"{k} differs after a SIGTERM at {where}"
    drop = ("train_s", "time_s")
    assert [{k: v for k, v in r.items() if k not in drop} for r in final["history"]] == \
           [{k: v for k, v in r.items() if k not in drop} for r in reference["history"]], where
    assert final["history"][-1]["val_PDMS"] == reference["history"][-1]["val_PDMS"]


def test_checkpoint_is_old_or_new_under_sigkill(tmp_path):
    """A real SIGKILL while checkpoints of ~16 MB are being written in a loop: the file always loads, whole."""
    path = tmp_path / "ck.pt"
    script = (f"import torch, common, pretrain\nnet = torch.nn.Linear(2000, 2000)\n"
              f"opt = torch.optim.SGD(net.parameters())\ncfg = pretrain.Config()\nfor e in range(1, 10**6):\n"
              f"    net.weight.data.fill_(e)\n"
              f"    common.save_checkpoint({str(path)!r}, 'pretrain', net, opt, e, None, cfg, [])\n")
    for delay in (0.2,):
        proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, env=ENV)
        while not path.exists():
            assert proc.poll() is None, "the writer died before its first checkpoint"
            time.sleep(0.01)
        time.sleep(delay)
        proc.kill()                                                           # SIGKILL: no handler, no cleanup
        proc.wait()
        ck = torch.load(path, weights_only=False)
        assert ck["epoch"] >= 1 and torch.all(ck["model"]["weight"] == ck["epoch"])   # one version, whole


def test_interrupted_save_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    net = torch.nn.Linear(3, 3)
    opt = torch.optim.SGD(net.parameters())
    path = tmp_path / "ck.pt"
    common.save_checkpoint(path, "pretrain", net, opt, 1, None, pretrain.Config(), [])
    before = path.read_bytes()

    def dies_midway(obj, fh):
        fh.write(b"half a checkpoint")
        raise KeyboardInterrupt
    monkeypatch.setattr(common.torch, "save", dies_midway)
    with pytest.raises(KeyboardInterrupt):
        common.save_checkpoint(path, "pretrain", net, opt, 2, None, pretrain.Config(), [])
    assert path.read_bytes() == before and not Path(f"{path}.tmp").exists()


def nan_target_at(module, name, call, arg):
    """Patch module.<name> (a loss) so that its `call`-th call gets a NaN in positional argument `arg` (the expert
    trajectory, or the batch holding it)."""
    loss, calls = getattr(module, name), [0]

    def patched(*a, **k):
        calls[0] += 1
        if calls[0] == call:
            a = list(a)
            a[arg] = dict(a[arg], expert=a[arg]["expert"] * float("nan")) if isinstance(a[arg], dict) \
                else a[arg] * float("nan")
        return loss(*a, **k)
    return patched


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tiny, monkeypatch):
    tmp, root, flags = tiny
    args = flags + run_dir(tmp, "nan")
    monkeypatch.setattr(pretrain.losses, "L_total", nan_target_at(pretrain.losses, "L_total", 5, 1))  # epoch 2 step 2
    with pytest.raises(SystemExit) as e:
        train(args)
    msg = str(e.value.code)
    assert "\n" not in msg and "epoch 2 step 2" in msg and "L_traj = nan" in msg and "kept" in msg
    ck = tmp / "nan" / "ck.pt"
    good = ck.read_bytes()
    net, ckpt = common.load_checkpoint(ck)
    assert ckpt["epoch"] == 1 and all(torch.isfinite(v).all() for v in ckpt["model"].values())
    monkeypatch.undo()
    monkeypatch.setattr(pretrain.losses, "L_total", nan_target_at(pretrain.losses, "L_total", 2, 1))  # the same step
    with pytest.raises(SystemExit, match="non-finite loss at epoch 2 step 2"):  # resumed into the same NaN again
        train(args + ["--resume", "true"])
    assert ck.read_bytes() == good                                            # never overwritten


def one_line_error(fn, *args):
    with pytest.raises(SystemExit) as e:
        fn([str(a) for a in args])
    msg = e.value.code
    assert isinstance(msg, str) and msg and "\n" not in msg and "Traceback" not in msg, msg
    return msg


def test_bad_inputs_give_one_line_errors_and_change_nothing(tiny, reference, capsys, monkeypatch):
    tmp, root, flags = tiny
    ck = tmp / "ref" / "ck.pt"
    (tmp / "empty").mkdir(exist_ok=True)
    (tmp / "a_file").write_text("x")
    moved = torch.load(ck, weights_only=False)
    moved["config"]["data"]["root"] = str(tmp / "missing")
    torch.save(moved, tmp / "moved.pt")                                       # its data folder is gone
    (tmp / "cut.pt").write_bytes(ck.read_bytes()[:5000])                     # a truncated checkpoint
    other = tmp / "other_anchors"                                             # the same data with other anchors
    shutil.copytree(root, other)
    np.save(other / "anchors_64.npy", np.load(other / "anchors_64.npy") * 1.01)
    files = snapshot(tmp)
    # a missing or empty data folder (evaluate reads what pretrain built; finetune reads the data of its checkpoint)
    for folder in (tmp / "missing", tmp / "empty"):
        assert "missing or empty data folder" in one_line_error(
            evaluate.main, "--data_root", folder, "--ckpt_dir", tmp / "ref", "--out_dir", tmp / "res")
    assert "missing or empty data folder" in one_line_error(finetune.main, "--init", tmp / "moved.pt",
                                                            *run_dir(tmp, "ft"))
    # fine-tuning without a Stage I checkpoint; a truncated checkpoint
    assert "Stage I checkpoint" in one_line_error(finetune.main, "--init", tmp / "none.pt", *run_dir(tmp, "ft"))
    assert "corrupt or truncated" in one_line_error(finetune.main, "--init", tmp / "cut.pt", *run_dir(tmp, "ft"))
    # --resume from a checkpoint of another configuration: model sizes, number of anchors, input mode, anchors
    for flag, value, name in (("--model.d_model", 64, "model.d_model 32 -> 64"),
                              ("--model.n_anchors", 128, "model.n_anchors 64 -> 128"),
                              ("--model.input_mode", "bev", "model.input_mode camera -> bev")):
        msg = one_line_error(pretrain.main, *flags, *run_dir(tmp, "ref"), "--resume", "true", flag, value)
        assert name in msg and "another configuration" in msg, msg
    assert "anchors" in one_line_error(pretrain.main, *flags, *run_dir(tmp, "ref"), "--resume", "true",
                                       "--data.root", other)
    # an output folder that cannot be written (a file where the folder should be; the tests run as root, so a
    # read-only folder would not stop them)
    assert "cannot write to" in one_line_error(pretrain.main, *flags, "--out", tmp / "a_file" / "ck.pt")
    # unknown, ill-typed and impossible options: one "error:" line, status 2
    for bad, says in ((["--bogus", "1"], "unrecognized arguments: --bogus 1"),
                      (["--epochs", "two"], "argument --epochs: invalid int value: 'two'"),
                      (["--epochs", "-3"], "--epochs must be >= 1, got -3"),
                      (["--loss.tau_low", "0"], "--loss.tau_low 0.0 must be below tau_high -0.6")):
        with pytest.raises(SystemExit) as e:
            pretrain.main(bad)
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and "error:" in err[0] and says in err[0], err
    # data.py --stats on a cache built with another config refuses; it never rebuilds (deletes) it
    assert "built with another data config" in one_line_error(data.main, "--data.root", root, "--stats")
    assert snapshot(tmp) == files


def test_corrupt_shard_is_one_line_in_a_real_process(tiny):
    """A truncated shard in a real process (status 1, one stderr line naming it), flipped bytes in this one."""
    tmp, root, flags = tiny
    for name, damage in (("truncated", lambda b: b[: len(b) // 2]),
                         ("flipped", lambda b: b[:len(b) // 2] + bytes(x ^ 0xFF for x in b[len(b) // 2:][:64])
                          + b[len(b) // 2 + 64:])):
        bad = tmp / f"data_{name}"
        shutil.copytree(root, bad)
        shard = bad / "train" / "shard_000.npz"
        shard.write_bytes(damage(shard.read_bytes()))
        files = snapshot(bad)
        args = [*flags, "--data.root", bad, *run_dir(tmp, f"corrupt_{name}")]
        if name == "truncated":
            proc = spawn("pretrain.py", *args)
            out, err = proc.communicate(timeout=120)
            assert proc.returncode == 1 and len(err.strip().splitlines()) == 1, err
        else:
            err = one_line_error(pretrain.main, *args)
        assert str(shard) in err and "delete the folder" in err and "Traceback" not in err, err
        assert snapshot(bad) == files and not (tmp / f"corrupt_{name}" / "ck.pt").exists()


def test_evaluation_marks_failing_scenes_invalid(tiny, capsys):
    tmp, root, flags = tiny
    scenes = data.load_scenes(root, "test")
    caches = [s.metric_cache for s in scenes]
    broken = dataclasses.replace(caches[1], obj_boxes=np.zeros((len(caches[1].obj_tokens), 2, 7)))  # wrong shape
    plans = np.stack([s.expert for s in scenes])                              # (6, 8, 3)
    plans[0, 3, 1] = np.nan                                                   # a non-finite planner output
    with pytest.raises(Exception):
        common.score_many([caches[0], broken] + caches[2:], plans[:, None])  # training: a scorer error is raised
    res = common.score_many([caches[0], broken] + caches[2:], plans[:, None], robust=True)
    assert [bool(r.valid[0]) for r in res] == [False, False, True, True, True, True]
    assert "scorer failed" in res[1].reason
    summary = common.summarise(res)
    assert summary["n_invalid"] == 2
    assert summary["PDMS"] == pytest.approx(100 * np.mean([common.scorer.score(c, p[None]).score[0]
                                                           for c, p in zip(caches[2:], plans[2:])]))
    with open(tmp / "invalid.tsv", "w") as log:
        evaluate.report_invalid("emplan", [s.token for s in scenes], plans, res, {}, log)
    assert "2 of 6 scenes invalid" in capsys.readouterr().out
    rows = (tmp / "invalid.tsv").read_text().splitlines()
    assert len(rows) == 2 and "non-finite planner output" in rows[0] and "scorer failed" in rows[1]


def test_torchrun_two_processes_match_one(tiny):
    """2 processes (gloo, 4 scenes each) vs 1 process (8 scenes), same global batches: the same function of the
    weights, so only float summation order differs (the batch mean of the loss: 8 x 24 values in one sum vs two sums
    of 4 x 24 averaged; the gradients: one sum vs two). Tolerance: per-epoch mean loss within 1e-5 relative, the
    worst-case float32 rounding of a mean over ~200 values (200 x 2^-24 = 1.2e-5). The Ego-status MLP has no
    BatchNorm and a per-sample L1 loss, so the split is exact in real numbers; EMPlan's BatchNorm and masked means
    are per process on CPU (see the README)."""
    tmp, root, flags = tiny
    args = ["--data.root", root, *TINY_DATA, "--epochs", "2", "--batch_size", "8", "--workers", "1", "--device",
            "cpu", "--variant", "ego_mlp"]
    dist = spawn("-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "pretrain.py", *args,
                 *run_dir(tmp, "ddp"))
    out, err = dist.communicate(timeout=300)
    assert dist.returncode == 0, err[-3000:]
    assert out.count("saved ") == 1 and out.count("epoch   2/2") == 1                 # only rank 0 prints
    assert sorted(p.name for p in (tmp / "ddp").rglob("*")) == ["ck.pt", "config.json", "log.csv", "log.json", "run"]
    train(args + run_dir(tmp, "single"))
    one = torch.load(tmp / "single" / "ck.pt", weights_only=False)
    two = torch.load(tmp / "ddp" / "ck.pt", weights_only=False)
    assert len(one["history"]) == len(two["history"]) == 2
    for a, b in zip(one["history"], two["history"]):
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-5, abs=0)
    common.load_checkpoint(tmp / "ddp" / "ck.pt")


def test_finetune_sigterm_inside_a_round_then_resume_equals_uninterrupted(tiny, reference, monkeypatch):
    """Stage II, 2 epochs in one round of candidates: a real SIGTERM to this process at epoch 2 step 1 (sent from
    inside the loss), then --resume: the candidates are regenerated from the round's policy kept in the checkpoint,
    and the final weights equal those of an uninterrupted run."""
    tmp, root, flags = tiny
    small = ["--data.root", tmp / "data_ft", "--data.n_train", "8", "--data.n_val", "2", "--data.n_test", "2",
             "--data.anchor_sizes", "64", "--model.n_anchors", "64"]                # 4x fewer candidates
    train(flags + small + ["--epochs", "1"] + run_dir(tmp, "ft_init"))
    args = ["--init", tmp / "ft_init" / "ck.pt", "--epochs", "2", "--round_every", "2", "--batch_size", "4",
            "--workers", "1", "--device", "cpu"]
    train(args + run_dir(tmp, "ft_ref"), finetune)
    calls, loss = [0], finetune.losses.L_finetune

    def loss_then_sigterm(*a, **k):
        calls[0] += 1
        if calls[0] == 3:                                                     # 2 steps per epoch: epoch 2, step 1
            os.kill(os.getpid(), signal.SIGTERM)
        return loss(*a, **k)
    monkeypatch.setattr(finetune.losses, "L_finetune", loss_then_sigterm)
    with pytest.raises(SystemExit) as e:
        train(args + run_dir(tmp, "ft_killed"), finetune)
    assert e.value.code == 128 + signal.SIGTERM
    stop = torch.load(tmp / "ft_killed" / "ck.pt", weights_only=False)
    assert (stop["epoch"], stop["step"]) == (1, 1) and "round_model" in stop and "ref_model" in stop
    monkeypatch.setattr(finetune.losses, "L_finetune", loss)
    train(args + run_dir(tmp, "ft_killed") + ["--resume", "true"], finetune)
    ref, final = (torch.load(tmp / d / "ck.pt", weights_only=False) for d in ("ft_ref", "ft_killed"))
    assert all(torch.equal(v, final["model"][k]) for k, v in ref["model"].items())
    assert final["history"][-1]["loss"] == ref["history"][-1]["loss"]
    assert final["history"][-1]["val_PDMS"] == ref["history"][-1]["val_PDMS"]
    # a NaN loss in Stage II: stopped before the update, the epoch-1 checkpoint kept
    monkeypatch.setattr(finetune.losses, "L_finetune", nan_target_at(finetune.losses, "L_finetune", 3, 4))
    msg = one_line_error(finetune.main, *args, *run_dir(tmp, "ft_nan"))
    assert "non-finite loss at epoch 2 step 1" in msg and "L_sup = nan" in msg, msg
    assert torch.load(tmp / "ft_nan" / "ck.pt", weights_only=False)["epoch"] == 1
