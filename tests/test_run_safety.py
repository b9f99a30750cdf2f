"""What a run does to files that were there before it, under races and faults: the lock of an --out admits one
holder (two claimers at the same instant, with or without a stale lock of a dead run: 1,000 trials), a stop before a
new run's first checkpoint writes nothing over an older file, --resume brings a run folder up to date with its
checkpoint, the temporary files of killed writers are removed, a full disk is one line, and two --out folders
never share a default run folder."""
import errno
import json
import multiprocessing
import os
import signal
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
import common  # noqa: E402
import pretrain  # noqa: E402
from store import cache as store  # noqa: E402
from tiny import TINY  # noqa: E402


def claimer(path_queue, start, done, results):
    """One claimer process: per trial, wait for the start, try to claim the trial's path, report, wait, release."""
    while True:
        path = path_queue.get()
        if path is None:
            return
        start.wait()
        try:
            store.claim(path)
            won = True
        except SystemExit:
            won = False
        results.put(won)
        done.wait()
        store.release_locks()


def test_two_claimers_at_the_same_instant_one_holder(tmp_path):
    """1,000 trials of two processes claiming one --out at the same instant (a barrier releases both), half of them
    over a stale lock file of a dead run (our marker, an ended pid): exactly one holds it each time."""
    ctx = multiprocessing.get_context("fork")
    start, done, results = ctx.Barrier(2), ctx.Barrier(2), ctx.Queue()
    queues = [ctx.Queue(), ctx.Queue()]
    procs = [ctx.Process(target=claimer, args=(q, start, done, results)) for q in queues]
    for p in procs:
        p.start()
    dead = ctx.Process(target=lambda: None)
    dead.start()
    dead.join()                                                              # a pid that has ended
    holders = []
    try:
        for trial in range(1000):
            path = tmp_path / f"ck{trial}.pt"
            if trial % 2:
                Path(f"{path}.lock").write_text(json.dumps({"kind": store.LOCK_MARK, "pid": dead.pid}))
            for q in queues:
                q.put(str(path))
            holders.append(results.get(timeout=30) + results.get(timeout=30))
    finally:
        for q in queues:
            q.put(None)
        for p in procs:
            p.join(timeout=30)
    assert holders == [1] * 1000, [i for i, h in enumerate(holders) if h != 1][:10]
    assert not list(tmp_path.glob("*.lock")) and not list(tmp_path.glob("*.tmp"))   # released: nothing left


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 1-epoch Stage I run: (tmp, its flags without --out / --run_dir, checkpoint, run folder)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("safety")
    flags = ["--data.root", str(tmp / "data"), "--epochs", "1", *TINY]
    pretrain.main(flags + ["--out", str(tmp / "ck.pt"), "--run_dir", str(tmp / "run")])
    yield tmp, flags, tmp / "ck.pt", tmp / "run"
    torch.set_num_threads(threads)


def test_a_stop_before_the_first_checkpoint_writes_nothing(finished, monkeypatch, capsys):
    """--overwrite over a finished run, stopped by SIGTERM inside its first epoch: the older checkpoint and run
    folder are byte-identical (no epoch-0 checkpoint over them), the status is 128 + 15, the line says so."""
    tmp, flags, ck, run = finished
    before = {p: p.read_bytes() for p in [ck, *run.iterdir()]}
    loss, calls = pretrain.losses.L_total, [0]

    def loss_then_sigterm(*a, **k):
        calls[0] += 1
        if calls[0] == 1:
            os.kill(os.getpid(), signal.SIGTERM)
        return loss(*a, **k)
    monkeypatch.setattr(pretrain.losses, "L_total", loss_then_sigterm)
    with pytest.raises(SystemExit) as e:
        pretrain.main(flags + ["--out", str(ck), "--run_dir", str(run), "--overwrite", "true", "--seed", "3"])
    assert e.value.code == 128 + signal.SIGTERM
    assert "before the run's first checkpoint: nothing was written" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in [ck, *run.iterdir()]} == before


def test_resume_brings_the_run_folder_up_to_date(finished, tmp_path, capsys):
    """A kill -9 between the last checkpoint and its logs leaves the run folder behind; --resume of that (finished)
    run writes it from the checkpoint, then says there is nothing to resume."""
    tmp, flags, ck, run = finished
    (tmp_path / "ck.pt").write_bytes(ck.read_bytes())
    stale = tmp_path / "run"
    stale.mkdir()
    (stale / "log.csv").write_text("")                                       # no epoch yet: one behind
    pretrain.main(flags + ["--out", str(tmp_path / "ck.pt"), "--run_dir", str(stale), "--resume", "true"])
    assert "nothing to resume" in capsys.readouterr().out
    rows = (stale / "log.csv").read_text().splitlines()
    assert rows[0].startswith("epoch") and len(rows) == 2 and json.loads((stale / "config.json").read_text())


def test_temporaries_of_killed_writers_are_removed(finished, tmp_path):
    """<out>.<pid>.tmp files of ended processes beside --out and in --run_dir are removed at a run's start; one of a
    live process, and files of other names, are kept."""
    tmp, flags, ck, run = finished
    dead = multiprocessing.get_context("fork").Process(target=lambda: None)
    dead.start()
    dead.join()
    out, run_dir = tmp_path / "new.pt", tmp_path / "run"
    run_dir.mkdir()
    gone = [tmp_path / f"new.pt.{dead.pid}.tmp", run_dir / f"log.csv.{dead.pid}.tmp"]
    kept = [tmp_path / f"new.pt.{os.getppid()}.tmp", tmp_path / "new.pt.notes.tmp", tmp_path / "other.txt"]
    for p in gone + kept:
        p.write_text("x")
    pretrain.main(flags + ["--out", str(out), "--run_dir", str(run_dir)])
    assert not any(p.exists() for p in gone) and all(p.exists() for p in kept)


def test_a_full_disk_is_one_line(finished, tmp_path, monkeypatch):
    """No space left while a checkpoint is written: one line naming the file and what is kept, status 1."""
    tmp, flags, ck, run = finished

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "ck.pt.tmp"))
    monkeypatch.setattr(common.torch, "save", full)
    with pytest.raises(SystemExit) as e:
        pretrain.main(flags + ["--out", str(tmp_path / "ck.pt"), "--run_dir", str(tmp_path / "run")])
    msg = str(e.value.code)
    assert msg.startswith("no space left on the device writing") and "\n" not in msg and \
        "no checkpoint was written" in msg, msg


def test_two_out_folders_never_share_a_default_run_folder():
    outs = ("checkpoints/pretrain.pt", "checkpoints/seed1/pretrain.pt", "elsewhere/pretrain.pt", "/abs/x/pretrain.pt",
            "pretrain.pt", "runs/pretrain.pt", "checkpoints/finetune.pt")
    runs = [common.default_run_dir(p) for p in outs]
    assert runs[:5] == ["runs/pretrain", "runs/seed1/pretrain", "elsewhere/pretrain_run", "/abs/x/pretrain_run",
                        "pretrain_run"]
    assert len(set(runs)) == len(outs)
