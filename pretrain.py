"""Stage I of EMPlan (paper Sec. III-B): score-based policy learning with L_total (Eq. 5).

    python pretrain.py                                   # CPU default (--preset tiny): builds data/synthetic if
                                                         # missing, trains, writes checkpoints/pretrain.pt, runs/pretrain/
    python pretrain.py --preset paper                    # the paper's sizes and 35 epochs (GPU)
    python pretrain.py --seed 1 --out checkpoints/seed1/pretrain.pt        # seeds for evaluate.py --seeds 0 1 2
    python pretrain.py --variant ego_mlp --out checkpoints/ego_mlp.pt       # Table I baselines, same data and budget
    python pretrain.py --variant single --out checkpoints/transfuser.pt
    python pretrain.py --variant dense --out checkpoints/hydra_dense.pt
    python pretrain.py --model.use_offset false --loss.sim_focal false --out checkpoints/abl_nooffset_nosf.pt  # Table IV
    python pretrain.py --resume true                     # continue an interrupted run from its --out checkpoint
    torchrun --nproc_per_node=2 pretrain.py              # K processes (DDP; NCCL on GPUs, gloo on CPU); same global batch
    python pretrain.py --help                            # every field, with the paper's value and the preset's

Nested configs are flags with a dot: --data.* (data.DataConfig), --model.* (model.ModelConfig), --loss.*
(losses.LossConfig). The small helpers at the top (config, seeding, device, checkpoints, scoring a split) are
shared with finetune.py and evaluate.py, which import them from here.
"""
import argparse
import copy
import csv
import inspect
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
import typing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import data
import real
import losses
import model as model_lib
import scorer
from data import DataConfig
from losses import LossConfig
from model import ModelConfig, arg

METRIC_FIELDS = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
                 "time_to_collision_within_bound", "comfort")  # scorer.PDMResults order = NC, DAC, EP, TTC, C


# ----------------------------------------------------------------------------- config

@dataclass
class Config:
    # --- run
    seed: int = arg(0, "seed of the one seeding block (model init, data order)")
    out: str = arg("checkpoints/pretrain.pt", "checkpoint path")
    run_dir: str = arg("", "folder for config.json and the log (default runs/<out file stem>)")
    device: str = arg("auto", "auto (CUDA when present, else CPU) | cpu | cuda")
    variant: str = arg("emplan", "emplan (paper) | single (TransFuser-like) | ego_mlp | dense (Hydra-MDP-like, 8192 "
                                 "anchors, no offset, no anchor self-attention)")
    # --- optimisation (paper Sec. IV-A)
    epochs: int = arg(35, "Stage I epochs (paper 35)")
    batch_size: int = arg(16, "batch size (paper 16 per GPU, 2 GPUs)")
    lr: float = arg(1e-4, "AdamW learning rate (paper 1e-4)")
    weight_decay: float = arg(0.01, "AdamW weight decay (paper silent; PyTorch default 0.01)")
    eval_every: int = arg(1, "validation PDMS every k epochs and after the last (paper silent)")
    workers: int = arg(2, "processes that score trajectories with scorer.py (1 = in process)")
    resume: bool = arg(False, "continue the run in --out: weights, optimiser, epoch and step, data order, RNG states")
    debug_nan_step: int = arg(0, "testing only: make the loss of this global step (1-based) NaN (0 = off)")
    # --- dense baseline (Hydra-MDP-like): anchor targets for 8192 anchors are too costly to score for every scene
    dense_n: int = arg(8192, "anchors of the dense baseline (Hydra-MDP 8192)")
    dense_block: int = arg(256, "dense baseline: anchors scored and decoded per training scene (one random block)")
    # --- data source (real.py): the synthetic world by default, real NAVSIM through the OpenScene adapter
    source: str = arg("synthetic", "synthetic (data.py) | navsim (OpenScene logs + nuPlan maps or a metric cache)")
    navsim_root: str = arg("", "--source navsim: OpenScene root with navsim_logs/ and sensor_blobs/ (default $OPENSCENE_DATA_ROOT)")
    navsim_maps: str = arg("", "--source navsim: nuPlan maps root (default $NUPLAN_MAPS_ROOT)")
    navsim_metric_cache: str = arg("", "--source navsim: NAVSIM metric cache folder (map and PDM-Closed from NAVSIM itself)")
    navsim_devkit: str = arg("", "--source navsim: navsim repository with navtrain/navtest token lists (default $NAVSIM_DEVKIT_ROOT)")
    # --- nested configs of the other stage files
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)


# --preset: CPU-sized default ("tiny") and the paper's sizes ("paper", GPU); explicit flags override a preset.
PRESETS = {
    "tiny": {"epochs": 12},
    "paper": {"epochs": 35, "batch_size": 16, "workers": 16,
              "data.image_hw": (256, 1024), "data.bev_hw": (128, 256), "data.bev_res": 0.25,
              **{"model." + k: v for k, v in model_lib.PRESETS["paper"].items()}},
}


def _field_help(cls):
    """One-line help per field: the field's metadata, else its trailing source comment (dataclasses of other files)."""
    helps = {f.name: f.metadata.get("help", "") for f in fields(cls)}
    try:
        for m in re.finditer(r"^\s+(\w+)\s*:[^#\n]*#\s*(.+)$", inspect.getsource(cls), re.M):
            helps[m.group(1)] = helps.get(m.group(1)) or m.group(2).strip()
    except (OSError, TypeError):
        pass
    return helps


def _str2bool(s):
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")


def _set(obj, key, value):
    *path, name = key.split(".")
    for p in path:
        obj = getattr(obj, p)
    old = getattr(obj, name)
    setattr(obj, name, tuple(value) if isinstance(old, tuple) else value)


def parse_config(cls, presets, argv=None, doc=__doc__):
    """argparse built from the dataclass `cls` (nested dataclasses give --group.field flags). The dataclass defaults
    are the paper's values; --preset (default "tiny") replaces some of them; explicit flags win over both."""
    default, presets = cls(), presets or {"none": {}}
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter,
                                usage="%(prog)s [--preset tiny|paper] [--field value ...] (fields below)")
    if len(presets) > 1:
        p.add_argument("--preset", default="tiny", choices=sorted(presets), help="size preset (default tiny = CPU)")

    def add(obj, prefix):
        helps, hints = _field_help(type(obj)), typing.get_type_hints(type(obj))
        for f in fields(obj):
            v, name = getattr(obj, f.name), prefix + f.name
            if is_dataclass(v):
                if f.metadata.get("cli", True):  # cli=False: filled at runtime (e.g. from a checkpoint)
                    add(v, name + ".")
                continue
            shown = ", ".join(f"{k} {presets[k][name]}" for k in presets if name in presets[k])
            kw = dict(default=argparse.SUPPRESS, dest=name,
                      help=f"{helps.get(f.name, '')} [default {v}{'; preset ' + shown if shown else ''}]"
                      .replace("%", "%%"))
            if isinstance(v, bool):
                kw.update(type=_str2bool, metavar="true|false")
            elif isinstance(v, tuple):
                item = [a for a in typing.get_args(hints.get(f.name)) if a is not Ellipsis]
                kw.update(nargs="*", type=item[0] if item else (type(v[0]) if v else float))
            else:
                kw.update(type=type(v))
            p.add_argument("--" + name, **kw)
    add(default, "")
    args = vars(p.parse_args(argv))
    cfg = copy.deepcopy(default)
    for k, v in {**presets[args.pop("preset", next(iter(presets)))], **args}.items():
        _set(cfg, k, v)
    return cfg


def resolve(cfg):
    """Fields computed at runtime, so the stage files agree: the model sees the data's image/BEV sizes, the dense
    variant fixes its anchor settings, and the losses use the model's reward weights (one Eq. 6 everywhere)."""
    m = cfg.model
    m.image_hw, m.bev_hw = tuple(cfg.data.image_hw), tuple(cfg.data.bev_hw)
    if cfg.variant == "dense":
        m.variant, m.n_anchors, m.use_offset, m.anchor_self_attn = "emplan", cfg.dense_n, False, False
    elif cfg.variant in ("emplan", "single", "ego_mlp"):
        m.variant = cfg.variant
    else:
        raise SystemExit(f"--variant must be emplan, single, ego_mlp or dense, got {cfg.variant!r}")
    cfg.loss.w, cfg.loss.eps = tuple(m.w), m.eps
    if cfg.source != "synthetic" and cfg.data.root == DataConfig().root:
        cfg.data.root = f"data/{cfg.source}"                                  # never write into the synthetic cache
    cfg.run_dir = cfg.run_dir or default_run_dir(cfg.out)
    return cfg


def default_run_dir(out):
    """checkpoints/pretrain.pt -> runs/pretrain; checkpoints/seed1/finetune.pt -> runs/seed1/finetune."""
    p = Path(out).with_suffix("")
    parts = p.parts[1:] if len(p.parts) > 1 and p.parts[0] == "checkpoints" else (p.name,)
    return str(Path("runs", *parts))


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


def rng_state():
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def set_rng_state(rng):
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def save_checkpoint(path, stage, net, optimizer, epoch, anchors, cfg, history, data_rng=None, **extra):
    """Everything needed to evaluate or resume: weights, optimiser, epoch, RNG states (incl. the data-order generator),
    anchors, resolved config and the log; `extra`: e.g. step and partial sums of an interrupted epoch. Written to a
    temporary file, flushed to disk, then renamed (atomic), so a kill leaves the old checkpoint or the new one."""
    if not all(torch.isfinite(v).all() for v in net.state_dict().values() if v.is_floating_point()):
        raise SystemExit(f"non-finite weights at epoch {epoch} (an exploding update?); {path} was not overwritten")
    rng = {**rng_state(), "data": None if data_rng is None else data_rng.get_state()}
    ckpt = {"stage": stage, "model": net.state_dict(), "optimizer": optimizer.state_dict(), "epoch": epoch,
            "rng": rng, "anchors": None if anchors is None else torch.as_tensor(anchors),
            "config": asdict(cfg), "history": history, **extra}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = f"{path}.tmp"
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
    if not Path(path).is_file():
        raise SystemExit(f"checkpoint {path} not found (train it first; see the README)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)  # our own file: RNG states and the config
        ckpt["config"]["model"], ckpt["model"]                           # noqa: B018 (the keys every reader needs)
    except Exception as e:  # noqa: BLE001 (unpickling a damaged file can raise almost anything)
        raise SystemExit(f"checkpoint {path} is corrupt or truncated ({type(e).__name__}: {e}); retrain it "
                         "(or --resume from an intact copy)") from None
    return ckpt


def load_checkpoint(path, device="cpu"):
    """-> (model in eval mode, checkpoint dict). The model is rebuilt from the checkpoint's own config and anchors."""
    ckpt = read_checkpoint(path)
    mcfg = ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["config"]["model"].items()})
    net = model_lib.build_model(mcfg, ckpt["anchors"])
    try:
        net.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise SystemExit(f"checkpoint {path}: weights do not fit its own model config ({str(e).splitlines()[0]})")
    return net.to(device).eval(), ckpt


# fields that may differ at --resume: they do not change the numbers (a moved data folder: its anchors are compared)
RUN_ONLY = ("resume", "epochs", "workers", "device", "run_dir", "eval_every", "debug_nan_step", "root")


def config_diff(saved, cfg):
    """'model.d_model 32 -> 64' for every field of a checkpoint's config that differs from the requested one."""
    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out
    a, b = flat(json.loads(json.dumps(saved))), flat(json.loads(json.dumps(asdict(cfg))))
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


def check_writable(*folders):
    """Fail before any work when a checkpoint or run folder cannot be written."""
    for d in folders:
        try:
            Path(d).mkdir(parents=True, exist_ok=True)
            tempfile.TemporaryFile(dir=d).close()
        except OSError as e:
            raise SystemExit(f"cannot write to {d} ({e.strerror or e}); choose another --out / --run_dir") from None


def check_finite(terms, where, ckpt_path):
    """A non-finite loss term stops the run before the update, naming the step and the term; the last checkpoint
    (written only at the end of an epoch or on a signal, from finite weights) is kept as it is."""
    bad = [f"{k} = {v}" for k, v in terms.items() if (k == "loss" or k.startswith("L_")) and not math.isfinite(v)]
    if bad:
        kept = f"the last good checkpoint {ckpt_path} is kept" if Path(ckpt_path).is_file() else "no checkpoint yet"
        raise SystemExit(f"non-finite loss at {where}: {', '.join(bad)}; stopped before the update, {kept} "
                         "(lower --lr or check the data; --resume true continues from the checkpoint)")


# SIGINT / SIGTERM during training: finish the current step, write a checkpoint, exit 128 + signal (a second: now)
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


def stopped(where, path):
    """-> SystemExit(128 + signal), the shell's status of a process the signal ended, after a one-line message."""
    print(f"stopped by {signal.Signals(STOP['signal']).name} {where}; checkpoint {path}; continue with the same "
          "flags and --resume true", file=sys.stderr, flush=True)
    return SystemExit(128 + STOP["signal"])


# ----------------------------------------------------------------------------- several processes (torchrun)

def init_distributed(device_name):
    """-> (rank, world size, device). torchrun sets WORLD_SIZE / RANK / LOCAL_RANK: one process per GPU (NCCL) or
    per CPU share (gloo). Every process holds the whole model and the same data-order generator; each takes its share
    of every global batch, DistributedDataParallel averages the gradients, and only rank 0 writes files."""
    world = int(os.environ.get("WORLD_SIZE", 1))
    device = pick_device(device_name)
    if world == 1:
        return 0, 1, device
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        torch.cuda.set_device(device)
    torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return torch.distributed.get_rank(), world, device


def wrap_ddp(net, device, world):
    """DistributedDataParallel around net (net itself in one process). On GPUs BatchNorm is synchronised over the
    processes (SyncBatchNorm); on CPU (gloo) each process normalises over its own share of the batch. Some parameters
    get no gradient from a stage's loss (Stage II never trains the offset or BEV heads), hence find_unused_parameters."""
    if world == 1:
        return net
    if device.type == "cuda":
        net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)
    return torch.nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None,
                                                     find_unused_parameters=True)


def epoch_batches(n, batch_size, gen):
    """This epoch's global batches (lists of scene indices), drawn from `gen` exactly as DataLoader(shuffle=True,
    generator=gen) draws them, so one process, K processes and a resumed run all see the same batches."""
    order = torch.utils.data.DataLoader(range(n), batch_size=batch_size, shuffle=True, generator=gen,
                                        drop_last=n > batch_size)
    return [b.tolist() for b in order]


def my_share(idx, rank, world):
    """This process's share of a global batch: torch's DistributedSampler over the batch (rank r takes positions
    r, r + K, ...; a batch that K does not divide is padded by repetition, as the sampler does)."""
    if world == 1:
        return idx
    return [idx[j] for j in torch.utils.data.DistributedSampler(idx, world, rank, shuffle=False)]


def all_sum(values, device, world):
    """Sum of a list of floats over the processes (the values themselves in one process)."""
    if world == 1:
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=device)
    torch.distributed.all_reduce(t)
    return t.tolist()


def write_text(path, text):
    """Atomic text file (temporary file, then rename): a kill never leaves half a log."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(f"{path}.tmp").write_text(text)
    os.replace(f"{path}.tmp", path)


def write_logs(run_dir, history):
    """The curves as JSON (one dict per epoch) and CSV (one row per epoch)."""
    keys, buf = list(dict.fromkeys(k for row in history for k in row)), io.StringIO()
    w = csv.DictWriter(buf, keys)
    w.writeheader()
    w.writerows(history)
    write_text(Path(run_dir) / "log.json", json.dumps(history, indent=1))
    write_text(Path(run_dir) / "log.csv", buf.getvalue())


def write_config(run_dir, cfg):
    write_text(Path(run_dir) / "config.json", json.dumps(asdict(cfg), indent=1))


# ----------------------------------------------------------------------------- scoring with scorer.py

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
    """Per-scene PDMResults (one row each) -> {NC, DAC, EP, TTC, C, PDMS} in percent: NAVSIM's average row, i.e. the
    mean over valid scenes of each per-scene column (PDMS is the mean per-scene score, never recombined)."""
    cols = {k: np.array([float(getattr(r, k)[0]) for r in results]) for k in METRIC_FIELDS + ("score",)}
    valid = np.array([bool(r.valid[0]) for r in results])
    names = dict(zip(METRIC_FIELDS + ("score",), ("NC", "DAC", "EP", "TTC", "C", "PDMS")))
    out = {names[k]: 100 * float(np.nanmean(v[valid])) if valid.any() else float("nan") for k, v in cols.items()}
    out["n_invalid"] = int((~valid).sum())
    return out


@torch.no_grad()
def predict(net, dataset, device, keys=("plan",)):
    """Run a model over a split in order. keys: "plan" (B, 8, 3) chosen trajectory, and for EMPlan "V_hat" (B, N, 8, 3)
    and "R" (B, N). Returns {key: numpy array over the split}."""
    net.eval()
    n_anchors = getattr(net.cfg, "n_anchors", 256) if net.cfg.variant == "emplan" else 1
    loader = torch.utils.data.DataLoader(dataset, batch_size=max(1, 32 * 256 // max(n_anchors, 256)), shuffle=False)
    outs = {k: [] for k in keys}
    for batch in loader:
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


def val_pdms(net, dataset, scenes, device, workers=1):
    plans = predict(net, dataset, device)["plan"]                               # (n, 8, 3)
    return summarise(score_many([s.metric_cache for s in scenes], plans[:, None], workers))


# ----------------------------------------------------------------------------- dense baseline targets

class DenseTargets(torch.utils.data.Dataset):
    """Hydra-MDP-like baseline (8192 anchors): scoring all anchors of every training scene costs 32x EMPlan's targets
    and decoding all of them in every step 16x its compute. So the 8192 anchors are split into random blocks of
    `block` anchors; scene i gets block (i mod n_blocks), scored once with scorer.py (same cost as EMPlan's 256
    targets per scene) and cached; a batch holds scenes of one block and decodes only that block (sampled softmax
    for L_im). Evaluation decodes and ranks all 8192 anchors."""

    def __init__(self, base, caches, anchors, block, seed, cache_path, workers):
        n = len(anchors)
        self.base, self.n_blocks = base, n // block
        perm = np.random.default_rng(seed).permutation(n)[: self.n_blocks * block]
        self.blocks = perm.reshape(self.n_blocks, block)                      # (n_blocks, block) anchor ids
        self.block_of = np.arange(len(base)) % self.n_blocks                   # (n_scenes,)
        if Path(cache_path).is_file():
            self.S = np.load(cache_path)["S_star"]
        else:
            t0 = time.time()
            res = score_many(caches, [anchors[self.blocks[b]] for b in self.block_of], workers, "dense targets")
            self.S = np.stack([np.stack([getattr(r, k) for k in METRIC_FIELDS], -1) for r in res])  # (n, block, 5)
            self.S = np.nan_to_num(self.S).astype(np.float32)
            np.savez(f"{cache_path}.tmp.npz", S_star=self.S)                  # atomic: a kill leaves no torn file
            os.replace(f"{cache_path}.tmp.npz", cache_path)
            print(f"dense targets: {len(base)} scenes x {block} anchors scored in {time.time() - t0:.0f} s "
                  f"-> {cache_path}")

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        item = dict(self.base[i])
        item["S_star"] = torch.from_numpy(self.S[i])                           # (block, 5) for anchors blocks[block_of[i]]
        item["block"] = torch.tensor(self.block_of[i])
        return item

    def batches(self, batch_size, gen):
        """Batches of scenes that share a block, in random order."""
        out = []
        for b in range(self.n_blocks):
            idx = np.flatnonzero(self.block_of == b)
            idx = idx[torch.randperm(len(idx), generator=gen).numpy()]
            out += [idx[j:j + batch_size].tolist() for j in range(0, len(idx), batch_size)]
        return [out[j] for j in torch.randperm(len(out), generator=gen).tolist()]


class anchor_block:
    """Temporarily decode only anchors `ids` (model.EMPlan keeps its anchors in the buffer V; without anchor self-
    attention every anchor is decoded independently, so a subset gives exactly those anchors' outputs)."""

    def __init__(self, net, ids):
        self.net, self.ids = net, ids

    def __enter__(self):
        self.full = self.net.V
        self.net.V = self.full[self.ids]

    def __exit__(self, *exc):
        self.net.V = self.full


# ----------------------------------------------------------------------------- main

def build_source(c, data_cfg, rebuild=True):
    """The dataset cache of the run's source: data.build_cache (synthetic world) or real.build_cache (NAVSIM logs).
    `c` is the run config, or its dict in a Stage I checkpoint (finetune.py: rebuild=False, only reads the cache;
    missing or built with another config -> data.CacheError)."""
    g = (lambda k, d="": c.get(k, d)) if isinstance(c, dict) else (lambda k, d="": getattr(c, k, d))
    if not rebuild:
        data.read_meta(data_cfg.root)
    if g("source", "synthetic") == "synthetic":
        return data.build_cache(data_cfg, rebuild)
    if g("source") != "navsim":
        raise SystemExit(f"--source must be synthetic or navsim, got {g('source')!r}")
    try:
        return real.build_cache("navsim", g("navsim_root"), data_cfg, real.navsim_splits(g("navsim_devkit") or None),
                                maps_root=g("navsim_maps") or None, metric_cache=g("navsim_metric_cache") or None)
    except (FileNotFoundError, ImportError, real.LogFormatError) as e:  # one line saying what to install or point to
        raise SystemExit(f"--source navsim: {e}")


def main(argv=None):
    cfg = resolve(parse_config(Config, PRESETS, argv))
    t_start = time.time()
    rank, world, device = init_distributed(cfg.device)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        train(cfg, rank, world, device)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        STOP["signal"] = 0
        if world > 1:
            torch.distributed.destroy_process_group()
    if rank == 0:
        print(f"saved {cfg.out}; total {time.time() - t_start:.0f} s")


def train(cfg, rank, world, device):
    log = print if rank == 0 else (lambda *a, **k: None)                      # only rank 0 prints and writes files
    if cfg.batch_size % world:
        raise SystemExit(f"--batch_size {cfg.batch_size} (the global batch) must be divisible by the {world} processes")
    if rank == 0:
        check_writable(Path(cfg.out).parent, cfg.run_dir)
    ckpt = check_resume(cfg, "pretrain") if cfg.resume else None
    seed_everything(cfg.seed)

    # data: generated once (data.build_cache), then read from disk; rank 0 first, the others read what it wrote
    torch.distributed.barrier() if rank > 0 else None
    try:
        root = build_source(cfg, cfg.data)
        n_anchors = cfg.model.n_anchors if cfg.variant == "emplan" else cfg.data.n_anchors
        train_set = data.SceneDataset(root, "train", n_anchors=n_anchors)
        val_set = data.SceneDataset(root, "val", n_anchors=n_anchors)
        val_scenes = data.load_scenes(root, "val") if rank == 0 else None
        anchors = torch.as_tensor(data.load_anchors(root, cfg.model.n_anchors)).float() \
            if cfg.model.variant == "emplan" else None
        if cfg.variant == "dense":
            train_set = DenseTargets(train_set, [s.metric_cache for s in data.load_scenes(root, "train")],
                                     anchors.numpy(), cfg.dense_block, cfg.seed,
                                     Path(root) / f"dense_targets_{cfg.dense_n}_b{cfg.dense_block}_s{cfg.seed}.npz",
                                     cfg.workers)
    except data.CacheError as e:
        raise SystemExit(str(e)) from None
    torch.distributed.barrier() if rank == 0 and world > 1 else None
    gen = torch.Generator().manual_seed(cfg.seed)                              # data order
    log(f"data {root}: {len(train_set)} train / {len(val_set)} val scenes; device {device}"
        f"{f' x {world} processes' if world > 1 else ''}; variant {cfg.variant}; run folder {cfg.run_dir}")

    net = model_lib.build_model(cfg.model, anchors).to(device)
    optimizer = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history, start_epoch, start_step, partial = [], 1, 0, ({}, 0)
    if ckpt:
        restore(ckpt, net, optimizer, gen, anchors)
        history, start_epoch, start_step = ckpt["history"], ckpt["epoch"] + 1, ckpt.get("step", 0)
        partial = ckpt.get("partial") or partial
        log(f"resumed {cfg.out}: epoch {ckpt['epoch']} done" + (f", {start_step} steps of the next" * bool(start_step)))
        if start_epoch > cfg.epochs:
            return log(f"{cfg.out} has finished its {cfg.epochs} epochs; nothing to resume (raise --epochs to go on)")
    model = wrap_ddp(net, device, world)
    log(f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f} M parameters; {cfg.epochs} epochs, "
        f"batch {cfg.batch_size}, AdamW lr {cfg.lr}")
    if rank == 0:
        write_config(cfg.run_dir, cfg)
    catch_stop_signals()

    for epoch in range(start_epoch, cfg.epochs + 1):
        t0 = time.time()
        net.train()
        gen_epoch = gen.get_state()                                            # replays this epoch's order on resume
        if cfg.variant == "dense":
            batches = train_set.batches(cfg.batch_size, gen)
        else:
            batches = epoch_batches(len(train_set), cfg.batch_size, gen)
        (sums, n), partial = partial, ({}, 0)
        for step in tqdm(range(start_step, len(batches)), desc=f"epoch {epoch}/{cfg.epochs}", leave=False,
                         disable=rank > 0):
            idx = my_share(batches[step], rank, world)
            batch = to_device(torch.utils.data.default_collate([train_set[i] for i in idx]), device)
            if cfg.debug_nan_step == (epoch - 1) * len(batches) + step + 1:
                batch["expert"] = batch["expert"] * float("nan")             # testing: a NaN target
            if cfg.variant == "dense":
                with anchor_block(net, torch.as_tensor(train_set.blocks[int(batch["block"][0])], device=device)):
                    out = model(batch)
            else:
                out = model(batch)
            loss, terms = losses.L_total(out, batch, cfg.loss)                 # Eq. (5)
            *vals, stop = all_sum([*terms.values(), float(STOP["signal"] > 0)], device, world)
            terms = dict(zip(terms, (v / world for v in vals)))              # mean over processes = global batch
            check_finite(terms, f"epoch {epoch} step {step + 1}", cfg.out)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            n += 1
            if stop and step + 1 < len(batches):                              # a signal: checkpoint inside the epoch
                if rank == 0:                                                  # data state: this epoch's start
                    save_checkpoint(cfg.out, "pretrain", net, optimizer, epoch - 1, anchors, cfg, history,
                                    torch.Generator().set_state(gen_epoch), step=step + 1, partial=(sums, n))
                raise stopped(f"at epoch {epoch} step {step + 1}", cfg.out)
        row = {"epoch": epoch, **{k: v / max(n, 1) for k, v in sums.items()}, "train_s": time.time() - t0}
        if rank == 0 and (epoch % cfg.eval_every == 0 or epoch == cfg.epochs):
            val = val_pdms(net, val_set, val_scenes, device, cfg.workers)
            row.update({f"val_{k}": v for k, v in val.items() if k != "n_invalid"})
        row["time_s"] = time.time() - t0
        history.append(row)
        terms_txt = " ".join(f"{k} {row[k]:.3f}" for k in ("L_map", "L_traj", "L_im", "L_sim") if k in row)
        val_txt = f" | val PDMS {row['val_PDMS']:.1f}" if "val_PDMS" in row else ""
        log(f"epoch {epoch:3d}/{cfg.epochs} | loss {row['loss']:.4f} ({terms_txt}){val_txt} | {row['time_s']:.0f} s")
        if rank == 0:
            save_checkpoint(cfg.out, "pretrain", net, optimizer, epoch, anchors, cfg, history, gen)
            write_logs(cfg.run_dir, history)
        start_step = 0
        if all_sum([float(STOP["signal"] > 0)], device, world)[0] and epoch < cfg.epochs:
            raise stopped(f"after epoch {epoch}", cfg.out)


if __name__ == "__main__":
    main()
