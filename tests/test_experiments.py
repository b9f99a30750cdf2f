"""The experiment loop (analysis/experiments.py, `evaluate.py --train_missing`) on tiny runs: a finished run is
skipped, an unfinished one resumed to the same weights as an uninterrupted run, a missing one trained, and a Stage II
run whose Stage I run failed is skipped."""
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from analysis import tables  # noqa: E402
from analysis import experiments  # noqa: E402
from tiny import TINY  # noqa: E402


def tiny_run(ck, root, name, epochs, *flags):
    """A Run as planned_runs makes them, at tiny sizes (the command of train_command plus the sizes)."""
    argv = tables.train_command(name, "", ck, 0)
    stage2 = "finetune" in name
    sizes = ["--epochs", str(epochs), "--batch_size", "4", "--workers", "1", "--device", "cpu"] if stage2 else \
        ["--epochs", str(epochs), "--data.root", str(root), *TINY]
    argv = argv[:2] + sizes + list(flags) + argv[2:]
    needs = Path(argv[argv.index("--init") + 1]) if stage2 else None
    return experiments.Run(name, argv, ck / name, needs)


def weights(path):
    return torch.load(path, weights_only=False)["model"]


def test_train_missing_skips_resumes_and_trains(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    ck, root = tmp_path / "ck", tmp_path / "data"
    done = tiny_run(ck, root, "pretrain.pt", 2)
    assert experiments.train_missing([done], ck) == []                       # trained: missing
    assert experiments.state(done.out) == "done"
    stamp = done.out.stat().st_mtime_ns
    ref = weights(done.out)

    # the same run stopped after one of its two epochs (a checkpoint of epoch 1 with the config of two) is resumed
    part = tiny_run(ck, root, "part.pt", 2)
    one = tiny_run(ck, root, "part.pt", 1)
    assert experiments.train_missing([one], ck) == []
    ckpt = torch.load(ck / "part.pt", weights_only=False)
    ckpt["config"]["epochs"] = 2                                              # as a run of 2 epochs killed after 1
    torch.save(ckpt, ck / "part.pt")
    assert experiments.state(ck / "part.pt") == "unfinished"
    missing = tiny_run(ck, root, "finetune.pt", 1)
    failed = tiny_run(ck, root, "finetune_bad.pt", 1)
    failed.argv[failed.argv.index("--init") + 1] = str(ck / "absent.pt")
    failed.needs = ck / "absent.pt"
    assert experiments.train_missing([done, part, missing, failed], ck) == ["finetune_bad.pt"]
    assert done.out.stat().st_mtime_ns == stamp                               # the finished run was not touched
    resumed = weights(ck / "part.pt")
    assert all(torch.equal(resumed[k], ref[k]) for k in ref)                  # = the uninterrupted run
    assert experiments.state(missing.out) == "done"
    headers = [x for x in (ck / "logs" / "part.log").read_text().splitlines() if x.startswith("### ")]
    assert len(headers) == 2 and headers[1].endswith("--resume true")         # one log, appended on resume
    times = (ck / "logs" / "times.json").read_text()
    assert "pretrain.pt" in times and "finetune.pt" in times and "part.pt" in times  # whole runs only: part's first


def test_eta_is_the_mean_time_of_the_finished_runs_of_each_script():
    run = lambda script: experiments.Run("x", ["python", script], Path("x"))  # noqa: E731
    times = {"a": {"script": "pretrain.py", "seconds": 100}, "b": {"script": "pretrain.py", "seconds": 200},
             "c": {"script": "finetune.py", "seconds": 60}}
    assert experiments.eta([run("pretrain.py"), run("finetune.py"), run("pretrain.py")], times) == 150 + 60 + 150
    assert experiments.eta([run("other.py")], times) == (100 + 200 + 60) / 3
    assert experiments.eta([run("pretrain.py")], {}) is None
