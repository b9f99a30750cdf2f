"""The experiment loop: trains, one run after another, every checkpoint the tables of evaluate.py lack.

    python evaluate.py --seeds 0 1 2 --ablations --train_missing   # train what is missing, then print the tables

evaluate.py lists the runs (its rows' commands, in the order of the tables) and calls `train_missing`; each run is a
subprocess of pretrain.py or finetune.py, so no script imports another. A run whose checkpoint has all its epochs is
skipped, one with fewer is resumed (`--resume`: bit-identical to an uninterrupted run), a missing one is trained; a
Stage II run waits for its Stage I checkpoint. Stopping is safe at any moment: the first Ctrl-C / SIGTERM is passed
to the running run, which checkpoints and exits, and the same command goes on from there (the run is also stopped
if this process is killed outright: it gets SIGTERM when its parent dies). Every run's output is appended to
<ckpt_dir>/logs/<run>.log; the seconds of each finished run go to <ckpt_dir>/logs/times.json, from which the ETA of
the remaining runs is estimated (the mean time of the finished runs of the same script).

Why one run at a time, at torch's default threads (one per core): on the 2-core machine of docs/experiments.md two
runs at one thread each finished 7 % more work per hour than one run at two threads, too little to pay for runs
whose digits differ from what `python pretrain.py` prints at the default thread count, and for two runs building
the same dataset cache at once.
"""
import ctypes
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

from common import read_checkpoint, write_text


@dataclass
class Run:
    name: str                        # e.g. seed1/abl_nosf.pt (the checkpoint relative to the checkpoint folder)
    argv: List[str]                  # python pretrain.py --seed 1 ... --out <ckpt>
    out: Path                        # the checkpoint it writes
    needs: Optional[Path] = None     # the Stage I checkpoint a Stage II run starts from


def state(path):
    """'done' (all its epochs), 'unfinished' (fewer: interrupted or running) or 'missing'."""
    if not Path(path).is_file():
        return "missing"
    ck = read_checkpoint(path)
    return "done" if ck.get("epoch", 0) >= ck["config"].get("epochs", 0) else "unfinished"


def hms(seconds):
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    return f"{seconds // 60}m{seconds % 60:02d}s"


def eta(todo, times):
    """Seconds the runs in `todo` should take: per run the mean time of the finished runs of its script, else of all
    finished runs; None before any run was timed."""
    if not times:
        return None
    by_script = {}
    for t in times.values():
        by_script.setdefault(t["script"], []).append(t["seconds"])
    every = [s for v in by_script.values() for s in v]
    mean = {k: sum(v) / len(v) for k, v in by_script.items()}
    return sum(mean.get(r.argv[1], sum(every) / len(every)) for r in todo)


def die_with_parent():
    """In the child, before exec: SIGTERM when the parent dies (Linux prctl PR_SET_PDEATHSIG), so that killing the
    loop outright never leaves a run training alone (it checkpoints on SIGTERM)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
    except OSError:                                                           # not Linux: the run outlives the loop
        pass


def run_one(run, log_path, resume):
    """One run as a subprocess, its output appended to log_path; a signal to this process is passed on to it (it
    checkpoints and exits). Returns its exit status."""
    argv = [sys.executable] + run.argv[1:] + (["--resume", "true"] if resume else [])
    log_path.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, TQDM_MININTERVAL="30")                            # a progress line every 30 s in the log
    with open(log_path, "a") as log:
        log.write(f"\n### {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(run.argv)}{' --resume true' * resume}\n")
        log.flush()
        # its own session: a Ctrl-C at the terminal reaches this process only, which passes one SIGTERM on
        child = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                 preexec_fn=die_with_parent)
        passed = {}

        def forward(signum, frame):  # noqa: ARG001
            passed[signum] = True
            child.send_signal(signal.SIGTERM if len(passed) == 1 else signal.SIGKILL)

        old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            rc = child.wait()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    if passed:
        raise SystemExit(f"\nstopped: {run.name} checkpointed (status {rc}); run the same command again to go on")
    return rc


def tail(path, n=4):
    lines = [x for x in Path(path).read_text(errors="replace").splitlines() if x.strip()]
    return "\n".join("      " + x[-200:] for x in lines[-n:])


def train_missing(runs, ckdir):
    """Train every run of `runs` (in order) whose checkpoint is not done. Returns the names of the runs that failed
    or could not start (their Stage I run failed); the caller lists their rows as missing."""
    logs = Path(ckdir) / "logs"
    times_path = logs / "times.json"
    times = json.loads(times_path.read_text()) if times_path.is_file() else {}
    states = {r.name: state(r.out) for r in runs}
    todo = [r for r in runs if states[r.name] != "done"]
    print(f"--train_missing: {len(runs)} runs, {len(runs) - len(todo)} done, "
          f"{sum(states[r.name] == 'unfinished' for r in todo)} to resume, "
          f"{sum(states[r.name] == 'missing' for r in todo)} to train; logs in {logs}", flush=True)
    failed = []
    for k, run in enumerate(todo, 1):
        left = eta(todo[k - 1:], times)
        if run.needs is not None and state(run.needs) != "done":
            print(f"[{k}/{len(todo)}] {run.name}: skipped, its Stage I checkpoint {run.needs} is not finished",
                  flush=True)
            failed.append(run.name)
            continue
        resume = state(run.out) == "unfinished"
        print(f"[{k}/{len(todo)}] {run.name}{' (resumed)' * resume}: {' '.join(run.argv)}"
              f"{f' | ETA {hms(left)} for this and the {len(todo) - k} after it' if left is not None else ''}",
              flush=True)
        log_path = logs / Path(run.name).with_suffix(".log")
        t0 = time.time()
        rc = run_one(run, log_path, resume)
        if rc != 0 or state(run.out) != "done":
            print(f"    failed (status {rc}) after {hms(time.time() - t0)}; the end of {log_path}:\n{tail(log_path)}",
                  flush=True)
            failed.append(run.name)
            continue
        if not resume:                                                        # only whole runs time the ETA
            times[run.name] = {"script": run.argv[1], "seconds": round(time.time() - t0, 1)}
            write_text(times_path, json.dumps(times, indent=1))
        print(f"    done in {hms(time.time() - t0)}", flush=True)
    return failed
