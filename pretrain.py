"""Stage I of EMPlan (paper Sec. III-B): score-based policy learning with L_total (Eq. 5).

    python pretrain.py                                   # the paper's recipe, CPU sizes (--preset cpu): builds
                                                         # data/synthetic if missing, trains, writes
                                                         # checkpoints/pretrain.pt and runs/pretrain/
    python pretrain.py --recipe ours                     # our recipe: data/synthetic_ours, checkpoints/ours_pretrain.pt
    python pretrain.py --preset paper                    # the paper's sizes and 35 epochs (GPU)
    python pretrain.py --seed 1 --out checkpoints/seed1/pretrain.pt        # seeds for evaluate.py --seeds 0 1 2
    python pretrain.py --variant ego_mlp --out checkpoints/ego_mlp.pt       # Table I baselines, same data and budget
    python pretrain.py --variant single --out checkpoints/transfuser.pt
    python pretrain.py --variant dense --out checkpoints/hydra_dense.pt
    python pretrain.py --model.use_offset false --loss.sim_focal false --out checkpoints/abl_nooffset_nosf.pt  # Table IV
    python pretrain.py --resume                          # continue an interrupted run from its --out checkpoint
    python pretrain.py --config runs/pretrain/config.json   # replay a run's saved config
    torchrun --nproc_per_node=2 pretrain.py              # K processes (DDP; NCCL on GPUs, gloo on CPU); same global batch
    python pretrain.py --help                            # every field, with the paper's value and the preset's

Nested configs are flags with a dot: --data.* (data.DataConfig), --model.* (model.ModelConfig), --loss.*
(losses.LossConfig). The run machinery (checkpoints, resume, signals, torchrun, scoring) is in common.py.
"""
import copy
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import data
import losses
import model as model_lib
from common import (Run, collate, default_run_dir, epoch_batches, run_stage, score_candidates, score_many,
                    seed_everything, val_pdms, wrap_ddp)
from config import arg, nested, parse_config
from data import DataConfig
from losses import LossConfig
from model import ModelConfig
from store import cache as store


@dataclass
class Config:
    # --- run
    seed: int = arg(0, "seed of the one seeding block (model init, data order)", lo=0)
    out: str = arg("checkpoints/pretrain.pt", "checkpoint path")
    run_dir: str = arg("", "folder for config.json and the log (default runs/<out file stem>)")
    device: str = arg("auto", "auto (CUDA when present, else CPU) | cpu | cuda", choices=("auto", "cpu", "cuda"))
    recipe: str = arg("paper", "paper: EMPlan as the paper states it (the defaults below) | ours: our departures, "
                               "shown as 'recipe ours' in each field's help (README, 'Where we differ from the "
                               "paper'); flags given still win", choices=("paper", "ours"))
    variant: str = arg("emplan", "emplan (paper) | single (TransFuser-like) | ego_mlp | dense (Hydra-MDP-like: "
                                 "8192 anchors, no offset, no anchor self-attention, the paper's parallel scorer)",
                       choices=("emplan", "single", "ego_mlp", "dense"))
    # --- optimisation (paper Sec. IV-A)
    epochs: int = arg(35, "Stage I epochs (paper 35)", lo=1)
    batch_size: int = arg(16, "the global batch over all processes (paper: 16 per GPU on 2 GPUs, i.e. 32: "
                               "--preset paper; CPU sizes: 16)", lo=1)
    lr: float = arg(1e-4, "AdamW learning rate (paper 1e-4)", positive=True)
    weight_decay: float = arg(0.01, "AdamW weight decay (paper silent; PyTorch default 0.01)", lo=0.0)
    eval_every: int = arg(1, "validation PDMS every k epochs and after the last (paper silent)", lo=1)
    workers: int = arg(2, "processes that score trajectories with scorer.py (1 = in process)", lo=1)
    resume: bool = arg(False, "continue the run in --out: weights, optimiser, epoch and step, data order, RNG states")
    overwrite: bool = arg(False, "train a new run over an --out that holds a run of this project (without it, or "
                                 "--resume, such an --out stops the run before any work)")
    refine_every: int = arg(0, "ours (--recipe ours: 3): every k epochs (from epoch k + 1) score the model's refined "
                               "candidates V_hat of every training scene with scorer.py; the scorer head then scores "
                               "those V_hat against their evaluator scores; 0 = the paper's S*_sim, precomputed for "
                               "the anchors (Sec. III-B)", lo=0)
    # --- dense baseline (Hydra-MDP-like): anchor targets for 8192 anchors are too costly to score for every scene
    dense_block: int = arg(256, "dense baseline: anchors scored and decoded per training scene (one random block)",
                           lo=1)
    # --- data source (real/logs.py): the synthetic world by default, real NAVSIM through the OpenScene adapter
    source: str = arg("synthetic", "synthetic (data.py) | navsim (OpenScene logs + nuPlan maps or a metric cache)",
                      choices=("synthetic", "navsim"))
    navsim_root: str = arg("", "--source navsim: OpenScene root with navsim_logs/ and sensor_blobs/ (default "
                               "$OPENSCENE_DATA_ROOT)")
    navsim_maps: str = arg("", "--source navsim: nuPlan maps root (default $NUPLAN_MAPS_ROOT)")
    navsim_metric_cache: str = arg("", "--source navsim: NAVSIM metric cache folder (map and PDM-Closed from NAVSIM "
                                       "itself)")
    navsim_devkit: str = arg("", "--source navsim: navsim repository with navtrain/navtest token lists (default "
                                 "$NAVSIM_DEVKIT_ROOT)")
    # --- nested configs of the other stage files (model.variant / image_hw / bev_hw / bev_res / past_frame follow
    # --variant, --data.*)
    data: DataConfig = nested(DataConfig)
    model: ModelConfig = nested(ModelConfig, exclude=("variant", "image_hw", "bev_hw", "bev_res", "past_frame"))
    loss: LossConfig = nested(LossConfig)


# --preset: the CPU-sized default ("cpu") and the paper's sizes ("paper", GPU); explicit flags override a preset.
PRESETS = {
    "cpu": {"epochs": 12},
    "paper": {"epochs": 35, "batch_size": 32, "workers": 16,
              "data.image_hw": (256, 1024), "data.bev_hw": (128, 256), "data.bev_res": 0.25,
              **{"model." + k: v for k, v in model_lib.PRESETS["paper"].items()}},
}
OUTPUTS = ("out", "run_dir", "resume", "overwrite")   # where and how a run writes: never from a --config replay
# --recipe: "paper" is the dataclass defaults; "ours" the four Stage I departures of README "Where we differ from the
# paper" (Stage II's two are finetune.RECIPES). Its anchors differ, so its cache has a folder of its own.
RECIPES = {
    "paper": {},
    "ours": {"model.score_refined": True, "model.traj_bev": True, "refine_every": 3, "data.anchor_pool": 4096,
             "data.root": "data/synthetic_ours", "out": "checkpoints/ours_pretrain.pt"},
}
# --variant: the baselines' own defaults, over the recipe (flags given still win). Only EMPlan refines: the dense
# scorer has no offsets and the single-trajectory baselines no scorer head. The Hydra-MDP-like scorer reads the
# planning token alone, as Hydra-MDP's does, whatever the recipe.
DENSE = {"model": {"n_anchors": 8192, "use_offset": False, "anchor_self_attn": False, "score_refined": False,
                   "traj_bev": False}, "refine_every": 0}
VARIANT_BASE = {"dense": DENSE, "single": {"refine_every": 0}, "ego_mlp": {"refine_every": 0}}


def parse(argv=None):
    """The run's config: flags, preset, recipe, the variant's defaults, then the fields derived from others."""
    cfg = parse_config(Config, argv, __doc__, PRESETS, recipes=RECIPES, outputs=OUTPUTS)
    if cfg.variant in VARIANT_BASE:
        cfg = parse_config(Config, argv, __doc__, PRESETS, base=VARIANT_BASE[cfg.variant], recipes=RECIPES,
                           outputs=OUTPUTS)
    m = cfg.model
    m.image_hw, m.bev_hw = tuple(cfg.data.image_hw), tuple(cfg.data.bev_hw)   # the model sees the data's sizes
    m.bev_res, m.past_frame = cfg.data.bev_res, cfg.data.past_frame
    m.variant = "emplan" if cfg.variant == "dense" else cfg.variant
    if cfg.refine_every and cfg.variant != "emplan":
        raise SystemExit(f"--refine_every: only for --variant emplan (got {cfg.variant})")
    if cfg.variant == "dense" and cfg.dense_block > cfg.model.n_anchors:
        raise SystemExit(f"--dense_block {cfg.dense_block} must be at most --model.n_anchors {cfg.model.n_anchors}")
    if cfg.source != "synthetic" and cfg.data.root == RECIPES[cfg.recipe].get("data.root", DataConfig().root):
        cfg.data.root = cfg.data.root.replace("synthetic", cfg.source)      # never write into the synthetic cache
    cfg.run_dir = cfg.run_dir or default_run_dir(cfg.out)
    return cfg


# ----------------------------------------------------------------------------- Stage I

def train(cfg, rank, world_size, device):
    run = Run(cfg, "pretrain", rank, world_size, device, data_inputs(cfg), summary)
    seed_everything(cfg.seed)

    # data: the cache is built once (rank 0), then read: scenes, the anchors V and their targets S*_sim
    root, train_set, val_set, val_scenes, anchors = stage1_data(cfg, rank, world_size)
    data_rng = torch.Generator().manual_seed(cfg.seed)                      # the order of the training scenes
    run.print(f"data {root}: {len(train_set)} train / {len(val_set)} val scenes; device {device}"
              f"{f' x {world_size} processes' if world_size > 1 else ''}; variant {cfg.variant}; run folder "
              f"{cfg.run_dir}")

    # the policy pi_theta and its optimiser (paper Sec. IV-A: AdamW)
    net = model_lib.build_model(cfg.model, anchors).to(device)
    optimizer = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    run.start(net, optimizer, data_rng, anchors, lambda: val_pdms(net, val_set, val_scenes, device, cfg.workers))
    model = wrap_ddp(net, device, world_size)
    run.print(f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f} M parameters; {cfg.epochs} epochs, "
              f"batch {cfg.batch_size}, AdamW lr {cfg.lr}")

    for epoch in run.epochs():
        train_set.round(epoch, net, run)            # ours (--recipe ours: --refine_every 3): targets of this V_hat
        net.train()
        for idx in run.batches(train_set.batches(cfg.batch_size, data_rng)):
            batch = collate(train_set, idx, device)
            # forward: V_hat, S_im, S_sim, R of every anchor (Eq. 1-3, 6) and the BEV map
            out = model(batch, **train_set.decode_only(batch))              # dense baseline: a block of anchors
            # loss: L_total = lambda_map L_map + lambda_traj L_traj + lambda_im L_im + lambda_sim L_sim (Eq. 4-5)
            loss, terms = losses.L_total(out, batch, cfg.loss)
            run.log(terms)
            # backward, update
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()


def summary(row):
    """The middle of an epoch's log line: the loss and its terms."""
    terms = " ".join(f"{k} {row[k]:.3f}" for k in ("L_map", "L_traj", "L_im", "L_sim") if k in row)
    return f"loss {row['loss']:.4f} ({terms})"


def main(argv=None):
    run_stage(train, parse(argv))


# ----------------------------------------------------------------------------- the data of the run

def stage1_data(cfg, rank, world_size):
    """-> (root, training scenes, validation set, validation scenes (rank 0), anchors V or None). The dataset cache
    is built if missing by rank 0 while the other processes wait, then read by all. The training scenes carry
    S*_sim of the model's own anchors (EMPlan); the dense baseline scores blocks of its 8192 anchors instead."""
    uses_anchors = cfg.model.variant == "emplan"                              # EMPlan and the dense baseline
    n_targets = cfg.model.n_anchors if cfg.variant == "emplan" else None      # S*_sim of the model's own anchors
    torch.distributed.barrier() if rank > 0 else None
    try:
        root = build_source(cfg, cfg.model.n_anchors if uses_anchors else None, targets=n_targets is not None)
        store.reading(root)                                                   # no build replaces it during the run
        scenes = data.SceneDataset(root, "train", n_anchors=n_targets)
        val_set = data.SceneDataset(root, "val")
        val_scenes = data.load_scenes(root, "val") if rank == 0 else None
        anchors = torch.as_tensor(data.load_anchors(root, cfg.model.n_anchors)).float() if uses_anchors else None
        if cfg.variant == "dense":
            train_caches = [s.metric_cache for s in data.load_scenes(root, "train")]
            train_set = DenseTargets(scenes, train_caches, anchors.numpy(), cfg.dense_block, cfg.seed,
                                     Path(root) / f"dense_targets_{cfg.model.n_anchors}_b{cfg.dense_block}_s{cfg.seed}"
                                                  ".npz", cfg.workers)
        elif cfg.refine_every:
            train_set = RefinedTargets(scenes, root, cfg.refine_every, cfg.workers)
        else:
            train_set = TrainingScenes(scenes)
    except data.CacheError as e:
        raise SystemExit(str(e)) from None
    torch.distributed.barrier() if rank == 0 and world_size > 1 else None
    return root, train_set, val_set, val_scenes, anchors


def data_inputs(cfg):
    """The folders a run reads its data from (flag -> path): its outputs are never inside them."""
    navsim = {"--navsim_root": cfg.navsim_root or os.environ.get("OPENSCENE_DATA_ROOT", ""),
              "--navsim_maps": cfg.navsim_maps or os.environ.get("NUPLAN_MAPS_ROOT", ""),
              "--navsim_metric_cache": cfg.navsim_metric_cache}
    return {"--data.root": cfg.data.root, **(navsim if cfg.source == "navsim" else {})}


def build_source(cfg, n_anchors=None, targets=True):
    """The dataset cache of the run's source, built if missing (data.build_cache for the synthetic world,
    real.logs.build_cache for NAVSIM logs, imported only then), with anchors_<n_anchors> and, if `targets`, their
    S*_sim; returns its root."""
    if cfg.source == "synthetic":
        return data.build_cache(cfg.data, n_anchors, targets)
    from real import logs
    if not data.is_cache(cfg.data.root):                  # a file, a folder not the project's: refused before the logs
        store.check_replaceable(cfg.data.root)
    try:
        return logs.build_cache("navsim", cfg.navsim_root, cfg.data, logs.navsim_splits(cfg.navsim_devkit or None),
                                n_anchors=n_anchors or 256, maps_root=cfg.navsim_maps or None,
                                metric_cache=cfg.navsim_metric_cache or None)
    except (FileNotFoundError, ImportError, RuntimeError, logs.LogFormatError) as e:  # what to install or point to
        raise SystemExit(f"--source navsim: {e}") from None


class TrainingScenes(torch.utils.data.Dataset):
    """Stage I's training split as the loop reads it: the epoch's batches, the anchors a batch decodes (all of
    them), and a round of new targets (none: the paper's S*_sim of the anchors, precomputed for every scene, Sec.
    III-B)."""

    def __init__(self, scenes):
        self.scenes = scenes

    def __len__(self):
        return len(self.scenes)

    def __getitem__(self, i):
        return self.scenes[i]

    def batches(self, batch_size, data_rng):
        return epoch_batches(len(self), batch_size, data_rng)

    def decode_only(self, batch):  # noqa: ARG002
        """The model's keyword arguments that restrict a batch to some anchors (none: all of them)."""
        return {}

    def round(self, epoch, net, run):  # noqa: ARG002
        pass


class RefinedTargets(TrainingScenes):
    """ours (--refine_every k): every k epochs (from epoch k + 1) this policy's refined candidates V_hat of every
    training scene are scored offline with scorer.py, and the scorer head then reads those V_hat ("scored") against
    their evaluator scores ("S_star"). Before the first round it reads this pass's V_hat (score_refined / traj_bev)
    against the anchors' S*_sim: the offsets start at zero, so V_hat = V at first and drifts from it slowly. The
    weights that made the round are kept in each checkpoint, so that a resumed run scores the same candidates."""

    def __init__(self, scenes, root, every, workers):
        super().__init__(scenes)
        self.root, self.every, self.workers, self.targets = root, every, workers, None
        self.caches = [s.metric_cache for s in data.load_scenes(root, "train")]

    def __getitem__(self, i):
        item = self.scenes[i]
        if self.targets is not None:
            item = {**item, "scored": self.targets[0][i], "S_star": self.targets[1][i]}
        return item

    def round(self, epoch, net, run):
        ck = run.resumed
        first = ck is not None and epoch == ck["epoch"] + 1                   # the first epoch of a resumed run
        due = epoch > 1 and (epoch - 1) % self.every == 0 and not (first and ck.get("step"))
        if due:
            run.keep(refine_model={k: v.clone() for k, v in net.state_dict().items()})
            self.targets = score_candidates(net, self.scenes, self.caches, run.device, self.workers,
                                            "refined targets")
        elif first and ck.get("refine_model") is not None:                   # the resumed round, from its weights
            run.keep(refine_model=ck["refine_model"])
            made_by = copy.deepcopy(net)
            made_by.load_state_dict(ck["refine_model"])
            self.targets = score_candidates(made_by, self.scenes, self.caches, run.device, self.workers,
                                            "refined targets (again)")


# ----------------------------------------------------------------------------- dense baseline targets

def read_dense_targets(path, shape):
    """The dense targets scored by an earlier run; a damaged or stale file is a one-line error naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            S = z["S_star"]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise data.CacheError(f"{path}: corrupt or truncated dense targets ({type(e).__name__}); delete it and "
                              "pretrain.py scores them again") from None
    if S.shape != shape:
        raise data.CacheError(f"{path}: dense targets of shape {S.shape}, this run needs {shape}; delete it and "
                              "pretrain.py scores them again")
    return S


class DenseTargets(TrainingScenes):
    """Hydra-MDP-like baseline (8192 anchors): scoring all anchors of every training scene costs 32x EMPlan's targets
    and decoding all of them in every step 16x its compute. So the 8192 anchors are split into random blocks of
    `block` anchors; scene i gets block (i mod n_blocks), scored once with scorer.py (same cost as EMPlan's 256
    targets per scene) and cached; a batch holds scenes of one block and decodes only that block (sampled softmax
    for L_im). Evaluation decodes and ranks all 8192 anchors."""

    def __init__(self, scenes, caches, anchors, block, seed, cache_path, workers):
        super().__init__(scenes)
        n = len(anchors)
        self.n_blocks = n // block
        perm = np.random.default_rng(seed).permutation(n)[: self.n_blocks * block]
        self.blocks = perm.reshape(self.n_blocks, block)                      # (n_blocks, block) anchor ids
        self.block_of = np.arange(len(scenes)) % self.n_blocks                 # (n_scenes,)
        if Path(cache_path).is_file():
            self.S = read_dense_targets(cache_path, (len(scenes), block, 5))
        else:
            t0 = time.time()
            res = score_many(caches, [anchors[self.blocks[b]] for b in self.block_of], workers, "dense targets")
            self.S = np.nan_to_num(np.stack([r.subscores() for r in res])).astype(np.float32)   # (n, block, 5)
            tmp = f"{cache_path}.{os.getpid()}.tmp.npz"                       # atomic: a kill leaves no torn file
            np.savez(tmp, S_star=self.S)
            Path(tmp).replace(cache_path)
            print(f"dense targets: {len(scenes)} scenes x {block} anchors scored in {time.time() - t0:.0f} s "
                  f"-> {cache_path}")

    def __getitem__(self, i):
        item = dict(self.scenes[i])
        item["S_star"] = torch.from_numpy(self.S[i])                           # (block, 5) for anchors blocks[block_of[i]]
        item["block"] = torch.tensor(self.block_of[i])
        return item

    def batches(self, batch_size, data_rng):
        """Batches of scenes that share a block, in random order."""
        out = []
        for b in range(self.n_blocks):
            idx = np.flatnonzero(self.block_of == b)
            idx = idx[torch.randperm(len(idx), generator=data_rng).numpy()]
            out += [idx[j:j + batch_size].tolist() for j in range(0, len(idx), batch_size)]
        return [out[j] for j in torch.randperm(len(out), generator=data_rng).tolist()]

    def decode_only(self, batch):
        """The anchors of this batch's block (their ids)."""
        return {"anchor_idx": torch.as_tensor(self.blocks[int(batch["block"][0])], device=batch["block"].device)}


if __name__ == "__main__":
    main()
