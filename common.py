"""The run machinery that pretrain.py, finetune.py and evaluate.py share, so that each of them holds only its stage.

    from common import load_checkpoint, predict, score_many, summarise   # e.g. scoring a checkpoint on a split

Seeding and devices; checkpoints (atomic writes, resume, config checks); SIGINT / SIGTERM handling; torchrun
(DistributedDataParallel) helpers; run logs and Markdown tables; scoring a split with scorer.py on worker processes;
running a model over a split (`predict`); opening a run's dataset cache to read it (`open_source`); and the `main()`
both stages share (`run_stage`). The training loops themselves, with their
`loss.backward()` and `optimizer.step()`, stay in the stage files.
"""
import csv
import errno
import io
import json
import math
import os
import random
import re
import signal
import sys
import tempfile
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import data
import model as model_lib
import scorer
from store import cache as store
from config import ConfigError, check_config, flatten, from_dict, to_dict
from model import ModelConfig


# ----------------------------------------------------------------------------- system

def seed_everything(seed):
    """The one seeding block: Python, NumPy, PyTorch (CPU and CUDA), deterministic cuDNN."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.cuda.manual_seed_all(seed)
    torch.backends.cudnn.deterministic = True
    torch.backends.cudnn.benchmark = False


def pick_device(name):
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def to_device(batch, device):
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def collate(dataset, idx, device):
    """The batch of scenes idx of a dataset, on the device."""
    return to_device(torch.utils.data.default_collate([dataset[i] for i in idx]), device)


def rng_state():
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def set_rng_state(rng):
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


# ----------------------------------------------------------------------------- checkpoints

def save_checkpoint(path, stage, net, optimizer, epoch, anchors, cfg, history, data_rng=None, **extra):
    """Everything needed to evaluate or resume: weights, optimiser, epoch, RNG states (incl. the data-order generator),
    anchors, resolved config and the log; `extra`: e.g. the step and the terms so far of an interrupted epoch.
    Written to a temporary file, flushed to disk, then renamed (atomic), so a kill leaves the old checkpoint or the new
    one."""
    if not all(torch.isfinite(v).all() for v in net.state_dict().values() if v.is_floating_point()):
        raise SystemExit(f"non-finite weights at epoch {epoch} (an exploding update?); {path} was not overwritten")
    rng = {**rng_state(), "data": None if data_rng is None else data_rng.get_state()}
    ckpt = {"stage": stage, "model": net.state_dict(), "optimizer": optimizer.state_dict(), "epoch": epoch,
            "rng": rng, "anchors": None if anchors is None else torch.as_tensor(anchors),
            "config": to_dict(cfg), "history": history, **extra}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"                                          # per process: two runs never share it
    try:
        with open(tmp, "wb") as fh:
            torch.save(ckpt, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def read_checkpoint(path):
    """The checkpoint dict; a missing, truncated or foreign file -> a one-line error naming it."""
    if Path(path).is_dir():
        raise SystemExit(f"checkpoint {path} is a folder, not a checkpoint file; name the .pt file")
    if not Path(path).is_file():
        raise SystemExit(f"checkpoint {path} not found (train it first; see the README)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)  # our own file: RNG states and the config
        ckpt["config"]["model"], ckpt["model"]                           # noqa: B018 (the keys every reader needs)
    except Exception as e:  # noqa: BLE001 (unpickling a damaged file can raise almost anything)
        if "numpy._core" in str(e) and int(np.__version__.split(".")[0]) < 2:   # NAVSIM's environment, numpy 1.23
            raise SystemExit(f"checkpoint {path} was written under numpy 2 (the project's environment) and this Python "
                             f"has numpy {np.__version__} (NAVSIM's?); nothing is wrong with the file: run this "
                             "command in the project's environment") from None
        raise SystemExit(f"checkpoint {path} is corrupt or truncated ({type(e).__name__}: {e}); retrain it "
                         "(or --resume from an intact copy)") from None
    return ckpt


def model_config(path, ckpt) -> ModelConfig:
    """The checkpoint's model config, checked like a flag (e.g. finite reward weights): a one-line error naming the
    file otherwise."""
    try:
        mcfg = from_dict(ModelConfig, ckpt["config"]["model"], f"{path}: model config")
    except ValueError as e:
        raise SystemExit(f"checkpoint {path} was written by another version of model.py ({e}); retrain it") from None
    try:
        check_config(mcfg, "model.")
    except ConfigError as e:
        raise SystemExit(f"checkpoint {path}: impossible model config ({e}); retrain it") from None
    return mcfg


def load_checkpoint(path, device="cpu"):
    """-> (model in eval mode, checkpoint dict). The model is rebuilt from the checkpoint's own config and anchors."""
    ckpt = read_checkpoint(path)
    mcfg = model_config(path, ckpt)
    net = model_lib.build_model(mcfg, ckpt["anchors"])
    try:
        net.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise SystemExit(f"checkpoint {path}: weights do not fit its own model config ({str(e).splitlines()[0]})")
    return net.to(device).eval(), ckpt


# fields that may differ at --resume: they do not change the numbers (a moved data folder: its anchors are compared)
RUN_ONLY = ("out", "resume", "overwrite", "epochs", "workers", "device", "run_dir", "eval_every", "root")


def config_diff(saved, cfg):
    """'model.d_model 32 -> 64' for every field of a checkpoint's config that differs from the requested one."""
    a, b = flatten(json.loads(json.dumps(saved))), flatten(to_dict(cfg))
    return [f"{k} {a.get(k)} -> {b.get(k)}" for k in sorted(set(a) | set(b))
            if k.split(".")[-1] not in RUN_ONLY and a.get(k) != b.get(k)]


def check_resume(cfg, stage):
    """--resume: the checkpoint in cfg.out; same stage and configuration as the requested run (before any work)."""
    ckpt = read_checkpoint(cfg.out)
    diff = config_diff(ckpt["config"], cfg)
    if ckpt.get("stage") != stage or diff:
        raise SystemExit(f"--resume: {cfg.out} is a {ckpt.get('stage')} checkpoint with another configuration "
                         f"({'; '.join(diff[:4]) or 'stage'}); pass the same flags, or another --out for a new run")
    return ckpt


def restore(ckpt, net, optimizer, gen, anchors=None):
    """--resume: weights, optimiser, RNG states and the data-order generator from the checkpoint."""
    if anchors is not None and not torch.equal(ckpt["anchors"].float(), torch.as_tensor(anchors).float()):
        raise SystemExit("--resume: the checkpoint's anchors differ from those of its data folder (the data was "
                         "rebuilt?); resume with the data it was trained on, or start a new run")
    net.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    set_rng_state(ckpt["rng"])
    gen.set_state(ckpt["rng"]["data"])


def check_writable(*folders, flag="--out / --run_dir"):
    """Fail before any work when a folder cannot be written. Nothing is created here (a failed start leaves no empty
    folders): the folder, or the nearest one above it that exists, must be a folder that takes a new file."""
    for d in map(Path, folders):
        full = Path(os.path.abspath(d))
        here = next(p for p in (full, *full.parents) if p.exists())          # the root always exists
        if not here.is_dir():
            raise SystemExit(f"cannot write to {d}: {here} is a file; choose another {flag}")
        try:
            tempfile.TemporaryFile(dir=here).close()
        except OSError as e:
            raise SystemExit(f"cannot write to {d} ({e.strerror or e}); choose another {flag}") from None


def check_target_file(path, flag):
    """Before any work: `path` names a file (not a folder, nor a name ending in a slash) in a folder we can write."""
    if Path(path).is_dir() or str(path).endswith(("/", os.sep)):
        raise SystemExit(f"{flag} {path} is a folder; name the file to write (nothing was changed)")
    check_writable(Path(path).parent, flag=flag)


def is_checkpoint(path) -> bool:
    """A torch.save archive (a zip holding data.pkl), as every checkpoint we write; read without unpickling."""
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.endswith("/data.pkl") for n in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def is_run_file(path) -> bool:
    """config.json, log.json or log.csv as write_config / write_logs write them (the only files of a run folder we
    overwrite)."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError):
        return False
    if path.name == "log.csv":
        return text.startswith("epoch") or not text.strip()                # no epoch yet: an empty log
    try:
        obj = json.loads(text)
    except ValueError:
        return False
    if path.name == "config.json":
        return isinstance(obj, dict) and {"seed", "out"} <= set(obj)
    return isinstance(obj, list)


# what evaluate.py writes into --out_dir: these files, and anything in these folders
RESULT_FILES = ("table1.md", "table1_epdms.md", "table2.md", "ablations.md", "diagnosis.md", "invalid_scenes.tsv")
RESULT_FOLDERS = ("csv", "csv_v2", "figures", "show")
TABLE_TITLES = ("Table I", "Our recipe", "Further design rows", "Diagnosis on ")
PNG_STAMP = {"Source": "emplan"}                 # written into every PNG this project draws (matplotlib metadata)


def is_result_file(path) -> bool:
    """Whether a file of --out_dir is one evaluate.py wrote: a table opening with one of its titles, a NAVSIM CSV
    (its header), the invalid-scene log (token and reason per line), a PNG carrying PNG_STAMP."""
    path = Path(path)
    try:
        if path.suffix == ".png":
            stamp = b"tEXt" + "\0".join(next(iter(PNG_STAMP.items()))).encode()
            return stamp in path.read_bytes()[:4096]
        text = path.read_text()
    except (OSError, UnicodeDecodeError):
        return False
    if path.suffix == ".md":
        return text.startswith(TABLE_TITLES)
    if path.suffix == ".csv":
        head = text.splitlines()[0] if text else ""                        # NAVSIM's unnamed index column first
        return head in ("," + ",".join(scorer.CSV_COLUMNS), "," + ",".join(scorer.CSV_COLUMNS_V2))
    return all(len(line.split("\t")) == 3 for line in text.splitlines())     # invalid_scenes.tsv


def check_results(out):
    """--out_dir: every file evaluate.py may write over there is one this project wrote (is_result_file); a user's
    table, CSV or figure in it stops the evaluation before any work, naming the file."""
    out = Path(out)
    files = [out / n for n in RESULT_FILES] + [p for d in RESULT_FOLDERS if (out / d).is_dir() for p in
                                                (out / d).rglob("*") if p.is_file()]
    alien = [str(p.relative_to(out)) for p in files if p.exists() and not is_result_file(p)]
    if alien:
        raise SystemExit(f"--out_dir {out} holds {', '.join(alien[:3])}{', ...' if len(alien) > 3 else ''}, not "
                         "written by evaluate.py; nothing was changed: move it away or choose another --out_dir")


def check_outputs(outputs, inputs):
    """The one rule for what a run writes, checked before any work: no output (flag -> path) is one of the run's
    inputs (flag -> path), nor a file inside an input folder, nor anything inside a dataset cache folder (only its
    builder writes there)."""
    for oflag, out in outputs.items():
        if not out:
            continue
        o = Path(os.path.realpath(out))                          # real paths: a symbolic link is what it points to
        for iflag, inp in inputs.items():
            i = Path(os.path.realpath(inp)) if inp else None
            if i is not None and (o == i or i in o.parents):
                where = "is" if o == i else "is inside"
                raise SystemExit(f"{oflag} {out} {where} {iflag} {inp}, an input of this run; nothing was changed: "
                                 f"choose another {oflag}")
        cache = next((p for p in (o, *o.parents) if p.is_dir() and data.is_cache(p)), None)
        if cache is not None:
            raise SystemExit(f"{oflag} {out} is inside the dataset cache {cache}, which only its builder writes; "
                             f"nothing was changed: choose another {oflag}")


def check_run_paths(cfg, inputs):
    """Before any work (rank 0): --out names a file that is absent or a checkpoint of the project (and then only
    with --resume or --overwrite), --run_dir a folder whose config.json / log.json / log.csv are absent or the
    project's; both writable, neither one of the run's inputs (flag -> path) nor inside a cache (check_outputs). A
    user's file is never overwritten. Then --out is claimed for the run
    (claim): a second run on it stops at once."""
    replayed = getattr(cfg, "replayed_from", "")
    check_outputs({"--out": cfg.out, "--run_dir": cfg.run_dir}, {**inputs, "--config": replayed})
    if replayed and os.path.realpath(replayed) == os.path.realpath(Path(cfg.run_dir) / "config.json"):
        raise SystemExit(f"--run_dir {cfg.run_dir} holds --config {replayed}, which this run would write over; "
                         "nothing was changed: pass another --run_dir (or --out)")
    check_target_file(cfg.out, "--out")
    if Path(cfg.out).exists() and not is_checkpoint(cfg.out):
        raise SystemExit(f"--out {cfg.out} exists and is not a checkpoint this project wrote; nothing was changed: "
                         "choose another --out")
    if Path(cfg.out).exists() and not cfg.resume and not cfg.overwrite:
        raise SystemExit(f"--out {cfg.out} holds {held_run(cfg)}; nothing was changed: choose another --out, or pass "
                         "--overwrite true to train this run over it")
    run = Path(cfg.run_dir)
    if run.exists() and not run.is_dir():
        raise SystemExit(f"--run_dir {run} is a file, not a folder; nothing was changed: choose another --run_dir")
    for name in ("config.json", "log.json", "log.csv"):
        if (run / name).exists() and not is_run_file(run / name):
            raise SystemExit(f"--run_dir {run} holds a {name} that is not one of our run logs; nothing was changed: "
                             "choose another --run_dir")
    check_writable(run, flag="--run_dir")
    store.claim(cfg.out)
    for folder, name in ((Path(cfg.out).parent, Path(cfg.out).name), (run, "*")):   # what killed writers left
        remove_dead_temporaries(folder, name)


def held_run(cfg) -> str:
    """What an existing --out holds, said for the refusal: this run (finished, or stopped: --resume) or another."""
    ck = read_checkpoint(cfg.out)
    diff = config_diff(ck["config"], cfg)
    done, total = ck.get("epoch", 0), ck["config"].get("epochs", 0)
    if diff:
        return f"a {ck.get('stage')} run of another config ({'; '.join(diff[:3])})"
    if done < total:
        return f"this run, stopped after epoch {done} of {total} (pass --resume true to continue it)"
    return f"this run, finished ({done} epochs)"


def remove_dead_temporaries(folder, name):
    """Remove <name>.<pid>.tmp[.*] files in folder (name "*": any) whose writer (that pid) is gone: an atomic write
    (save_checkpoint, write_text) killed midway."""
    if not Path(folder).is_dir():
        return
    for tmp in Path(folder).glob(f"{name}.*.tmp*"):
        m = re.fullmatch(r"(.+)\.(\d+)\.tmp(\..*)?", tmp.name)
        if tmp.is_file() and m and (name == "*" or m[1] == name) and int(m[2]) != os.getpid() and \
                not store.alive(int(m[2])):
            tmp.unlink(missing_ok=True)


def check_finite(terms, where, ckpt_path):
    """A non-finite loss term stops the run before the update, naming the step and the term; the last checkpoint
    (written only at the end of an epoch or on a signal, from finite weights) is kept as it is."""
    bad = [f"{k} = {v}" for k, v in terms.items() if (k == "loss" or k.startswith("L_")) and not math.isfinite(v)]
    if bad:
        kept = f"the last good checkpoint {ckpt_path} is kept" if Path(ckpt_path).is_file() else "no checkpoint yet"
        raise SystemExit(f"non-finite loss at {where}: {', '.join(bad)}; stopped before the update, {kept} "
                         "(lower --lr or check the data; --resume true continues from the checkpoint)")


# ----------------------------------------------------------------------------- SIGINT / SIGTERM

# During training the first signal lets the current step finish, writes a checkpoint and exits 128 + signal; a
# second one stops at once.
STOP = {"signal": 0, "pid": None}


def catch_stop_signals():
    def handler(signum, frame):  # noqa: ARG001
        if os.getpid() != STOP["pid"]:                                        # a forked scoring worker: parent decides
            return
        if STOP["signal"]:
            raise SystemExit(128 + signum)
        STOP["signal"] = signum
        print(f"\n{signal.Signals(signum).name}: stopping after this step (checkpoint, then exit; again to stop now)",
              file=sys.stderr, flush=True)
    STOP["pid"] = os.getpid()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, handler)


def stopped(where, path=None):
    """-> SystemExit(128 + signal), the shell's status of a process the signal ended, after a one-line message
    (path None: the run had written no checkpoint yet, and writes none)."""
    name = signal.Signals(STOP["signal"]).name
    print(f"stopped by {name} {where}; checkpoint {path}; continue with the same flags and --resume true" if path else
          f"stopped by {name} {where}, before the run's first checkpoint: nothing was written; run it again to start "
          "over", file=sys.stderr, flush=True)
    return SystemExit(128 + STOP["signal"])


# ----------------------------------------------------------------------------- several processes (torchrun)

def init_distributed(device_name):
    """-> (rank, world size, device). torchrun sets WORLD_SIZE / RANK / LOCAL_RANK: one process per GPU (NCCL) or
    per CPU share (gloo). Every process holds the whole model and the same data-order generator; each takes its share
    of every global batch, DistributedDataParallel averages the gradients, and only rank 0 writes files."""
    world_size = int(os.environ.get("WORLD_SIZE", 1))
    device = pick_device(device_name)
    if world_size == 1:
        return 0, 1, device
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        torch.cuda.set_device(device)
    torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return torch.distributed.get_rank(), world_size, device


def wrap_ddp(net, device, world_size):
    """DistributedDataParallel around net (net itself in one process). On GPUs BatchNorm is synchronised over the
    processes (SyncBatchNorm); on CPU (gloo) each process normalises over its own share of the batch. Some parameters
    get no gradient from a stage's loss (Stage II never trains the offset or BEV heads), hence find_unused_parameters."""
    if world_size == 1:
        return net
    if device.type == "cuda":
        net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)
    return torch.nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None,
                                                     find_unused_parameters=True)


def epoch_batches(n, batch_size, data_rng):
    """This epoch's global batches (lists of scene indices), drawn from `data_rng` exactly as DataLoader(shuffle=True,
    generator=data_rng) draws them, so one process, K processes and a resumed run all see the same batches."""
    order = torch.utils.data.DataLoader(range(n), batch_size=batch_size, shuffle=True, generator=data_rng,
                                        drop_last=n > batch_size)
    return [b.tolist() for b in order]


def my_share(idx, rank, world_size):
    """This process's share of a global batch: torch's DistributedSampler over the batch (rank r takes positions
    r, r + K, ...; a batch that K does not divide is padded by repetition, as the sampler does)."""
    if world_size == 1:
        return idx
    return [idx[j] for j in torch.utils.data.DistributedSampler(idx, world_size, rank, shuffle=False)]


def all_sum(values, device, world_size):
    """Sum of a list of floats over the processes (the values themselves in one process)."""
    if world_size == 1:
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=device)
    torch.distributed.all_reduce(t)
    return t.tolist()


# ----------------------------------------------------------------------------- a stage's run

class NothingToDo(Exception):
    """--resume of a run that has all its epochs: said in one line, status 0."""


class Run:
    """The run machinery of a stage, behind the few calls its loop makes:

        run = Run(cfg, "pretrain", rank, world_size, device, inputs, summary)  # paths checked, --out claimed
        resumed = run.start(net, optimizer, data_rng, anchors, validate)       # restored from --out if --resume
        for epoch in run.epochs():        # then: validation, the epoch's log line, checkpoint + run folder, a stop
            for idx in run.batches(b):    # this process's share of each global batch; a stop inside the epoch
                ...                       # checkpoints here, after the step's update
                run.log(terms)            # the step's terms over the processes; a non-finite loss stops here

    run.keep(name=state) adds to every checkpoint what a resumed run needs beyond weights, optimiser, RNG states and
    the data order (pi_ref, the policy that made the current candidates); run.note(key=value) adds to the epoch's
    log row. A resumed run ends bit-identical to an uninterrupted one on CPU. Only rank 0 prints and writes."""

    def __init__(self, cfg, stage, rank, world_size, device, inputs, summary):
        self.cfg, self.stage, self.rank, self.world_size, self.device = cfg, stage, rank, world_size, device
        self.summary, self.print = summary, print if rank == 0 else (lambda *a, **k: None)
        if cfg.batch_size % world_size:
            raise SystemExit(f"--batch_size {cfg.batch_size} (the global batch) must be divisible by the "
                             f"{world_size} processes")
        if rank == 0:
            check_run_paths(cfg, inputs)
        self.resumed = check_resume(cfg, stage) if cfg.resume else None
        self.kept, self.history, self.start_epoch, self.start_step, self.values = {}, [], 1, 0, {}
        self.saved = False                                     # a checkpoint of this run exists (resumed, or saved)

    def start(self, net, optimizer, data_rng, anchors=None, validate=None):
        """The trained network, its optimiser, the data-order generator, the anchors saved with the weights and
        `validate()` -> {PDMS, ...} of the validation split. On --resume, all of it as the checkpoint left it;
        returns that checkpoint (None for a new run)."""
        self.net, self.optimizer, self.data_rng, self.anchors, self.validate = net, optimizer, data_rng, anchors, \
            validate
        ck = self.resumed
        if ck is None:
            return None
        restore(ck, net, optimizer, data_rng, anchors)
        self.history, self.start_epoch, self.start_step = ck["history"], ck["epoch"] + 1, ck.get("step", 0)
        self.values, self.saved = ck.get("epoch_terms") or {}, True
        if self.rank == 0:                                    # a kill between checkpoint and logs: the logs follow it
            write_run(self.cfg.run_dir, self.cfg, self.history)
        if ck["epoch"] >= self.cfg.epochs:
            raise NothingToDo(f"{self.cfg.out} has finished its {self.cfg.epochs} epochs; nothing to resume (raise "
                              "--epochs to go on)")
        self.print(f"resumed {self.cfg.out}: epoch {ck['epoch']} done"
                   + f", {self.start_step} steps of the next" * bool(self.start_step))
        return ck

    def keep(self, **state):
        self.kept.update(state)

    def note(self, **values):
        self.notes.update(values)

    def validate_start(self, label):
        """The row of epoch 0: the validation PDMS of the weights the run starts from."""
        val = self.validate() if self.rank == 0 else {"PDMS": float("nan")}
        self.history.append({"epoch": 0, **{f"val_{k}": v for k, v in val.items() if k != "n_invalid"}})
        self.print(f"epoch   0/{self.cfg.epochs} | val PDMS {val['PDMS']:.1f} ({label})")

    def epochs(self):
        """The epochs left; after each one: validation when due, the log line, the checkpoint and the run folder."""
        catch_stop_signals()
        for epoch in range(self.start_epoch, self.cfg.epochs + 1):
            self.epoch, self.t0, self.notes = epoch, time.time(), {}
            self.epoch_rng = self.data_rng.get_state()                      # replays this epoch's order on resume
            yield epoch
            self.end_epoch()

    def batches(self, batches):
        """This process's share of each of the epoch's global batches (from the resumed step on). A stop request
        after a step's update writes a checkpoint of the epoch so far and exits (a new run's first epoch: exits
        only, so that a stopped new run never writes over an older file)."""
        first, self.start_step = self.start_step, 0
        for step in tqdm(range(first, len(batches)), desc=f"epoch {self.epoch}/{self.cfg.epochs}", leave=False,
                         disable=self.rank > 0):
            self.step = step + 1
            yield my_share(batches[step], self.rank, self.world_size)
            if step + 1 < len(batches) and self.stop_requested():
                if self.rank == 0 and self.saved:
                    self.save(self.epoch - 1, torch.Generator().set_state(self.epoch_rng), step=step + 1,
                              epoch_terms=self.values)
                raise stopped(f"at epoch {self.epoch} step {step + 1}", self.cfg.out if self.saved else None)

    def log(self, terms):
        """The step's terms summed over the processes (set sizes n_* as totals, the rest as means), checked finite
        before the update, kept for the epoch's row (NaN values, e.g. a mean over an empty set, left out)."""
        vals = all_sum(list(terms.values()), self.device, self.world_size)
        terms = {k: v if k.startswith("n_") else v / self.world_size for k, v in zip(terms, vals)}
        check_finite(terms, f"epoch {self.epoch} step {self.step}", self.cfg.out)
        for k, v in terms.items():
            if not math.isnan(v):
                self.values.setdefault(k, []).append(v)

    def end_epoch(self):
        cfg, epoch = self.cfg, self.epoch
        row = {"epoch": epoch, **{k: int(sum(v)) if k.startswith("n_") else float(np.mean(v))
                                  for k, v in self.values.items()}, **self.notes, "train_s": time.time() - self.t0}
        if self.rank == 0 and (epoch % cfg.eval_every == 0 or epoch == cfg.epochs):
            row.update({f"val_{k}": v for k, v in self.validate().items() if k != "n_invalid"})
        row["time_s"] = time.time() - self.t0
        self.history.append(row)
        self.values = {}
        val = f" | val PDMS {row['val_PDMS']:.1f}" if "val_PDMS" in row else ""
        self.print(f"epoch {epoch:3d}/{cfg.epochs} | {self.summary(row)}{val} | {row['time_s']:.0f} s")
        if self.rank == 0:
            self.save(epoch, self.data_rng)
        self.saved = True                                      # on every rank: the run has a checkpoint now
        if self.stop_requested() and epoch < cfg.epochs:
            raise stopped(f"after epoch {epoch}", cfg.out)

    def save(self, epoch, data_rng, **extra):
        """The checkpoint (with what keep() holds), then the run folder that describes it."""
        save_checkpoint(self.cfg.out, self.stage, self.net, self.optimizer, epoch, self.anchors, self.cfg,
                        self.history, data_rng, **self.kept, **extra)
        write_run(self.cfg.run_dir, self.cfg, self.history)

    def stop_requested(self):
        """Whether a process was asked to stop (every process answers alike, so all stop at the same step)."""
        return all_sum([float(STOP["signal"] > 0)], self.device, self.world_size)[0] > 0


def run_stage(train, cfg):
    """The main() of both stages: torchrun set-up, `train(cfg, rank, world_size, device)`, and whatever happens the
    signal handlers restored and the process group closed."""
    t_start = time.time()
    rank, world_size, device = init_distributed(cfg.device)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        train(cfg, rank, world_size, device)
    except NothingToDo as e:
        if rank == 0:
            print(e)
        return
    except OSError as e:
        if e.errno != errno.ENOSPC:
            raise
        kept = f"the last checkpoint {cfg.out} is kept" if Path(cfg.out).is_file() else "no checkpoint was written"
        raise SystemExit(f"no space left on the device writing {e.filename or cfg.out}; {kept}: free some space and "
                         "run again (with --resume true if a checkpoint exists)") from None
    finally:
        store.release_locks()
        for s, h in handlers.items():
            signal.signal(s, h)
        STOP["signal"] = 0
        if world_size > 1:
            torch.distributed.destroy_process_group()
    if rank == 0:
        print(f"saved {cfg.out}; total {time.time() - t_start:.0f} s")


# ----------------------------------------------------------------------------- run logs

def default_run_dir(out):
    """The run folder of an --out: checkpoints/pretrain.pt -> runs/pretrain, checkpoints/seed1/finetune.pt ->
    runs/seed1/finetune; a checkpoint anywhere else gets one beside it, named after it (elsewhere/x.pt ->
    elsewhere/x_run), so that two --out never share a run folder."""
    p = Path(out).with_suffix("")
    if len(p.parts) > 1 and p.parts[0] == "checkpoints":
        return str(Path("runs", *p.parts[1:]))
    return str(p.with_name(p.name + "_run"))


def write_text(path, text):
    """Atomic text file (temporary file, then rename): a kill never leaves half a log."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    Path(tmp).write_text(text)
    os.replace(tmp, path)


def markdown(header, rows):
    """A Markdown table: header (k,), rows of k cells each."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def write_logs(run_dir, history):
    """The curves as JSON (one dict per epoch) and CSV (one row per epoch)."""
    keys, buf = list(dict.fromkeys(k for row in history for k in row)), io.StringIO()
    w = csv.DictWriter(buf, keys)
    w.writeheader()
    w.writerows(history)
    write_text(Path(run_dir) / "log.json", json.dumps(history, indent=1))
    write_text(Path(run_dir) / "log.csv", buf.getvalue())


def write_config(run_dir, cfg):
    """runs/<name>/config.json: the resolved config (replay it with --config)."""
    write_text(Path(run_dir) / "config.json", json.dumps(to_dict(cfg), indent=1))


def write_run(run_dir, cfg, history):
    """config.json and the logs, written with each checkpoint and never before the first, so that the three files
    of a run folder always describe the checkpoint beside them (a run that fails early leaves the folder as it was)."""
    write_config(run_dir, cfg)
    write_logs(run_dir, history)


# ----------------------------------------------------------------------------- scoring a split with scorer.py

_CACHES = None  # metric caches of the split being scored, inherited by forked workers


def _score_one(args):
    i, trajs, robust = args
    try:
        return scorer.score(_CACHES[i], trajs)
    except Exception as e:  # noqa: BLE001 (robust: one scene's failure is that scene's row, as NAVSIM logs it)
        if not robust:
            raise
        nan = np.full(len(trajs), np.nan)
        res = scorer.PDMResults(nan, nan, nan, nan, nan, nan, nan, np.zeros(len(trajs), bool))
        res.reason = f"scorer failed: {type(e).__name__}: {e}"
        return res


def score_many(caches, trajs, workers=1, desc=None, robust=False):
    """scorer.score for every scene: trajs[i] (K, 8, 3) against caches[i] (all K candidates of a scene in one call)
    -> list of PDMResults. `workers` > 1 forks processes (the scorer is NumPy, one core each). robust=True
    (evaluation): a scene whose scoring raises gets valid=False and the reason in its result's `.reason`."""
    global _CACHES
    _CACHES = caches
    jobs = [(i, np.asarray(t, np.float64), robust) for i, t in enumerate(trajs)]
    bar = dict(total=len(jobs), desc=desc, leave=False, disable=desc is None)
    if workers <= 1 or len(jobs) < 8:
        return [_score_one(j) for j in tqdm(jobs, **bar)]
    # data.init_worker: one BLAS thread per worker (the scorer's tiny least-squares fits are ~3x slower otherwise)
    with ProcessPoolExecutor(workers, mp_context=torch.multiprocessing.get_context("fork"),
                             initializer=data.init_worker) as ex:
        return list(tqdm(ex.map(_score_one, jobs, chunksize=4), **bar))


def summarise(results):
    """Per-scene PDMResults (one row each) -> {NC, DAC, EP, TTC, C, PDMS} in percent and n_invalid: NAVSIM's average
    row (scorer.average: the mean over valid scenes of each per-scene column, PDMS never recombined)."""
    avg = scorer.average(results)
    out = {m: 100 * avg[f] for m, f in zip(scorer.METRICS, scorer.METRIC_FIELDS)}
    return {**out, "PDMS": 100 * avg["score"], "n_invalid": avg["n_invalid"]}


@torch.no_grad()
def predict(net, dataset, device, keys=("plan",), desc=None):
    """Run a model over a split in order. keys: "plan" (B, 8, 3) chosen trajectory, and for EMPlan "V_hat" (B, N, 8, 3)
    and "R" (B, N). Returns {key: numpy array over the split}. desc: a progress bar with this label."""
    net.eval()
    n_anchors = getattr(net.cfg, "n_anchors", 256) if net.cfg.variant == "emplan" else 1
    loader = torch.utils.data.DataLoader(dataset, batch_size=max(1, 32 * 256 // max(n_anchors, 256)), shuffle=False)
    outs = {k: [] for k in keys}
    for batch in tqdm(loader, desc=desc, leave=False, disable=desc is None):
        batch = to_device(batch, device)
        if keys == ("plan",):
            outs["plan"].append(net.plan(batch).cpu())
            continue
        out = net(batch)
        best = out["R"].argmax(-1)                                             # (B,)
        plan = out["V_hat"][torch.arange(len(best), device=best.device), best]  # (B, 8, 3)
        for k in keys:
            outs[k].append((plan if k == "plan" else out[k]).float().cpu())
    return {k: torch.cat(v).numpy() for k, v in outs.items()}


def score_candidates(net, dataset, caches, device, workers, desc="scoring candidates"):
    """The model's refined candidates V_hat (n, N, 8, 3) over a split and the evaluator's sub-scores S (n, N, 5) of
    every one of them (NC, DAC, EP, TTC, C; a candidate the scorer rejects counts 0): Stage II's candidates of a
    round, and Stage I's refined targets (--refine_every)."""
    V_hat = predict(net, dataset, device, keys=("V_hat",))["V_hat"]          # (n, N, 8, 3)
    res = score_many(caches, V_hat, workers, desc=desc)
    S = np.stack([r.subscores() for r in res])                                # (n, N, 5)
    return torch.from_numpy(V_hat).float(), torch.from_numpy(np.nan_to_num(S, nan=0.0)).float()


def val_pdms(net, dataset, scenes, device, workers=1):
    """PDMS of the model's chosen plans on a split (the validation curve of both stages)."""
    plans = predict(net, dataset, device)["plan"]                               # (n, 8, 3)
    return summarise(score_many([s.metric_cache for s in scenes], plans[:, None], workers))


# ----------------------------------------------------------------------------- the dataset of a run

def open_source(data_cfg):
    """Stages that only read (Stage II, evaluation): the cache at data_cfg.root, which must have been built with this
    data config (data.check_cache); nothing is ever written. Returns its root."""
    return data.check_cache(data_cfg.root, data_cfg)
