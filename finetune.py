"""Stage II of EMPlan (paper Sec. III-C): reward-guided fine-tuning, reward supervision + L_KTO (Eq. 6-10).

    python finetune.py                                   # checkpoints/pretrain.pt -> checkpoints/finetune.pt, runs/finetune/
    python finetune.py --recipe ours                     # checkpoints/ours_pretrain.pt -> checkpoints/ours_finetune.pt
    python finetune.py --preset paper                    # new candidates every epoch, 16 scoring workers (GPU)
    python finetune.py --loss.sup score --out checkpoints/finetune_scoresup.pt   # Table VI "KTO + Score Sup."
    python finetune.py --loss.sup reward_mse --out checkpoints/finetune_mse.pt   # reward supervision by MSE instead
    python finetune.py --seed 1 --init checkpoints/seed1/pretrain.pt --out checkpoints/seed1/finetune.pt
    python finetune.py --model.w 0.2 0.5 0.5 1.0         # other reward weights of Eq. (6) for R and R*
    python finetune.py --resume                          # continue an interrupted run from its --out checkpoint
    torchrun --nproc_per_node=2 finetune.py              # K processes (DDP; NCCL on GPUs, gloo on CPU); same global batch

The Stage I checkpoint becomes pi_theta (trained) and a frozen copy pi_ref. Each round ("iterative manner"):
  1. run the current policy over the training scenes -> its N refined candidates V_hat per scene,
  2. score every candidate with scorer.py, the offline evaluator (all N of a scene in one call) -> S_eval (N, 5),
  3. then train: losses.L_finetune computes the evaluator reward R* (Eq. 6), the sets D+ / D- / D_ref, r_theta
     (Eq. 7-8), z0 (Eq. 9), L_KTO (Eq. 10) and the reward supervision, batch by batch.
The data and model configs come from the Stage I checkpoint (of the model only the reward weights --model.w may be
changed), and so does the recipe unless --recipe is given; --loss.* flags set Stage II's losses.
"""
import copy
import time
from dataclasses import dataclass
from pathlib import Path

import torch

import data
import losses
from common import (Run, collate, default_run_dir, epoch_batches, load_checkpoint, open_source, read_checkpoint,
                    run_stage, score_candidates, seed_everything, val_pdms, wrap_ddp)
from config import arg, flatten, nested, parse_config, to_dict
from data import DataConfig
from losses import LossConfig
from model import ModelConfig
from store import cache as store


@dataclass
class Config:
    # --- run
    seed: int = arg(0, "seed of the one seeding block (data order)", lo=0)
    recipe: str = arg("paper", "paper: Stage II as the paper states it, reward supervision + L_KTO | ours: also L_sim "
                               "and L_im (README, 'Where we differ from the paper'); default: the Stage I "
                               "checkpoint's recipe; flags given still win", choices=("paper", "ours"))
    init: str = arg("checkpoints/pretrain.pt", "Stage I checkpoint: pi_theta starts from it, pi_ref is a frozen copy")
    out: str = arg("checkpoints/finetune.pt", "checkpoint path")
    run_dir: str = arg("", "folder for config.json and the log (default runs/<out file stem>)")
    device: str = arg("auto", "auto (CUDA when present, else CPU) | cpu | cuda", choices=("auto", "cpu", "cuda"))
    # --- optimisation (paper Sec. IV-A)
    epochs: int = arg(10, "Stage II epochs (paper 10)", lo=1)
    batch_size: int = arg(16, "the global batch over all processes (paper: 16 per GPU on 2 GPUs, i.e. 32: "
                               "--preset paper; CPU sizes: 16)", lo=1)
    lr: float = arg(5e-5, "AdamW learning rate (paper 5e-5)", positive=True)
    weight_decay: float = arg(0.01, "AdamW weight decay (paper silent; PyTorch default 0.01)", lo=0.0)
    round_every: int = arg(1, "regenerate and rescore the candidates with the current policy every k epochs (paper: "
                              "'the pretrained model pi_ref' generates them 'in an iterative manner', k not given; "
                              ">= --epochs: every epoch on pi_ref's candidates, the literal reading)", lo=1)
    eval_every: int = arg(1, "validation PDMS every k epochs and after the last", lo=1)
    workers: int = arg(2, "processes that score candidates with scorer.py (1 = in process)", lo=1)
    resume: bool = arg(False, "continue the run in --out (weights, optimiser, pi_ref, the round's policy, epoch and "
                              "step, data order, RNG states)")
    overwrite: bool = arg(False, "train a new run over an --out that holds a run of this project (without it, or "
                                 "--resume, such an --out stops the run before any work)")
    # --- losses of Stage II; the data and model configs come from the Stage I checkpoint (of the model, only the
    # reward weights w of Eq. 6 are a flag here: R and R* aggregate with them)
    loss: LossConfig = nested(LossConfig)
    data: DataConfig = nested(DataConfig, only=())
    model: ModelConfig = nested(ModelConfig, only=("w",))


PRESETS = {"cpu": {"epochs": 10, "round_every": 2},
           "paper": {"epochs": 10, "batch_size": 32, "round_every": 1, "workers": 16}}
OUTPUTS = ("out", "run_dir", "resume", "overwrite")   # where and how a run writes: never from a --config replay
# --recipe: "paper" is the dataclass defaults; "ours" keeps Stage I's per-metric and imitation losses beside them
RECIPES = {
    "paper": {},
    "ours": {"loss.sim_ft": 1.0, "loss.im_ft": 1.0, "init": "checkpoints/ours_pretrain.pt",
             "out": "checkpoints/ours_finetune.pt"},
}


def parse(argv=None):
    """The run's config: flags, preset and recipe (the Stage I checkpoint's unless --recipe is given), over the data
    and model config of the Stage I checkpoint in --init."""
    cfg = parse_config(Config, argv, __doc__, PRESETS, recipes=RECIPES, outputs=OUTPUTS)
    if not Path(cfg.init).exists():
        pre = "python pretrain.py" + (f" --recipe {cfg.recipe}" if cfg.recipe != "paper" else "")
        raise SystemExit(f"Stage I checkpoint {cfg.init} not found: run `{pre}` first (or pass --init)")
    ckpt = read_checkpoint(cfg.init)
    stage1 = {k: ckpt["config"][k] for k in ("data", "model")}
    stage1.update(recipe=ckpt["config"].get("recipe", "paper"), init=cfg.init)   # the checkpoint just read
    cfg = parse_config(Config, argv, __doc__, PRESETS, base=stage1, recipes=RECIPES, outputs=OUTPUTS)
    # only a --config file can reach the data and model fields: they must stay the checkpoint's (but w, Eq. 6)
    have, want = flatten({k: to_dict(cfg)[k] for k in ("data", "model")}), flatten(stage1)
    diff = [f"{k} {want[k]} -> {v}" for k, v in have.items() if k != "model.w" and k in want and v != want[k]]
    if diff:
        raise SystemExit(f"{cfg.init}: --config sets {'; '.join(diff[:3])}, but Stage II trains the Stage I model "
                         "on its data as the checkpoint holds them (only --model.w may change); nothing was run")
    cfg.run_dir = cfg.run_dir or default_run_dir(cfg.out)
    return cfg


def train(cfg, rank, world_size, device):
    run = Run(cfg, "finetune", rank, world_size, device, {"--init": cfg.init, "--data.root": cfg.data.root}, summary)
    seed_everything(cfg.seed)

    # pi_theta from the Stage I checkpoint (with the reward weights w of this run) and a frozen copy pi_ref
    pi_theta = stage1_policy(cfg.init, cfg.model, device)
    pi_ref = copy.deepcopy(pi_theta).eval().requires_grad_(False)
    run.keep(ref_model=pi_ref.state_dict())

    # data: the cache Stage I was trained on, read as it is (a missing or changed cache is an error)
    train_set, val_set, val_scenes = stage2_data(cfg, rank)
    data_rng = torch.Generator().manual_seed(cfg.seed)                      # the order of the training scenes
    optimizer = torch.optim.AdamW(pi_theta.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    run.print(f"Stage II from {cfg.init}: {len(train_set)} train scenes x {cfg.model.n_anchors} candidates; device "
              f"{device}{f' x {world_size} processes' if world_size > 1 else ''}; {cfg.epochs} epochs, lr {cfg.lr}, "
              f"new candidates every {cfg.round_every} epoch(s), sup {cfg.loss.sup}")
    resumed = run.start(pi_theta, optimizer, data_rng, pi_theta.V.detach().cpu(),
                        lambda: val_pdms(pi_theta, val_set, val_scenes, device, cfg.workers))
    if resumed:
        pi_ref.load_state_dict(resumed["ref_model"])                        # pi_ref as the checkpoint holds it
    else:
        run.validate_start("Stage I policy")
    model = wrap_ddp(pi_theta, device, world_size)

    for epoch in run.epochs():
        # a round ("iterative manner"): the policy's refined candidates V_hat of every training scene, scored by
        # the offline evaluator (scorer.py) -> S_eval
        train_set.round(epoch, pi_theta, run)
        # (our choice, the paper is silent) BatchNorm keeps its Stage I statistics: eval mode, so that pi_theta =
        # pi_ref exactly at the start (r = 0); the model has no dropout, so nothing else changes and gradients flow.
        pi_theta.eval()
        for idx in run.batches(train_set.batches(cfg.batch_size, data_rng)):
            batch = collate(train_set, idx, device)                          # with the round's V_hat and S_eval
            # forward: R of pi_theta and of the frozen pi_ref over the candidates (Eq. 6)
            out = model(batch)
            with torch.no_grad():
                R_ref = pi_ref(batch)["R"]                                     # (B, N)
            # loss: R* and D+ / D- / D_ref from the evaluator, r_theta, z0, L_KTO and reward supervision (Eq. 6-10)
            loss, terms = losses.L_finetune(out, R_ref, batch["scored"], batch["S_eval"], batch["expert"],
                                            cfg.model.w, cfg.loss)
            run.log(terms)
            # backward, update
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()


def summary(row):
    """The middle of an epoch's log line: the loss, its terms, z0 and the sets D+ / D- / D_ref of the epoch."""
    def value(k):                                                             # a logged value, NaN if absent
        return row.get(k, float("nan"))
    return (f"loss {value('loss'):.4f} (L_KTO {value('L_KTO'):.4f} L_sup {value('L_sup'):.4f}) | z0 "
            f"{value('z0'):+.4f} | D+ {row.get('n_pos', 0)} R* {value('R_star_pos'):+.2f} | D- {row.get('n_neg', 0)} "
            f"R* {value('R_star_neg'):+.2f} | D_ref {row.get('n_ref', 0)}")


def main(argv=None):
    run_stage(train, parse(argv))


# ----------------------------------------------------------------------------- the policy and the data of the run

def stage1_policy(path, model_cfg, device):
    """The EMPlan model of a Stage I checkpoint, with this run's model config (its reward weights w, Eq. 6)."""
    pi_theta, ckpt = load_checkpoint(path, device)
    if ckpt["config"]["model"]["variant"] != "emplan" or ckpt["config"].get("variant") == "dense":
        raise SystemExit(f"{path} is a {ckpt['config'].get('variant')!r} model; Stage II needs an EMPlan one")
    if ckpt.get("stage") != "pretrain":
        raise SystemExit(f"{path} is a {ckpt.get('stage')} checkpoint; --init takes a Stage I (pretrain.py) one")
    pi_theta.cfg = model_cfg                                                   # model.w may differ from Stage I's
    return pi_theta


def stage2_data(cfg, rank):
    """-> (the training scenes with their rounds of candidates, the validation set, its scenes (rank 0))."""
    try:
        root = open_source(cfg.data)
        store.reading(root)                                                   # no build replaces it during the run
        train_set = CandidateRounds(data.SceneDataset(root, "train"),
                                    [s.metric_cache for s in data.load_scenes(root, "train")], cfg.round_every,
                                    cfg.workers)
        val_set = data.SceneDataset(root, "val")
        val_scenes = data.load_scenes(root, "val") if rank == 0 else None
    except data.CacheError as e:
        raise SystemExit(f"{e} (the data of Stage I checkpoint {cfg.init})") from None
    return train_set, val_set, val_scenes


class CandidateRounds(torch.utils.data.Dataset):
    """The training scenes with the current round's candidates: every `every` epochs (from epoch 1) the policy being
    fine-tuned generates its N refined candidates V_hat of every scene ("scored": the scorer head reads them) and
    scorer.py, the offline evaluator, scores all N of a scene in one call ("S_eval", (N, 5)). The paper generates
    them with "the pretrained model pi_ref" (Sec. III-C) "in an iterative manner" (Sec. IV-A); here the first round
    comes from pi_theta = pi_ref and later ones from the policy as it is then (--round_every >= --epochs: every
    epoch from pi_ref's candidates, the literal reading). The weights that made the round are kept in each
    checkpoint, so that a resumed run gets the same candidates, bit for bit on CPU."""

    def __init__(self, scenes, caches, every, workers):
        self.scenes, self.caches, self.every, self.workers, self.candidates = scenes, caches, every, workers, None

    def __len__(self):
        return len(self.scenes)

    def __getitem__(self, i):
        return {**self.scenes[i], "scored": self.candidates[0][i], "S_eval": self.candidates[1][i]}

    def batches(self, batch_size, data_rng):
        return epoch_batches(len(self), batch_size, data_rng)

    def round(self, epoch, policy, run):
        ck, t0 = run.resumed, time.time()
        first = ck is not None and epoch == ck["epoch"] + 1                   # the first epoch of a resumed run
        run.note(round_s=0.0)                                                 # the seconds of a new round
        if (epoch - 1) % self.every == 0 and not (first and ck.get("step")):
            run.keep(round_model=copy.deepcopy(policy.state_dict()))
            self.candidates = score_candidates(policy, self.scenes, self.caches, run.device, self.workers)
            run.note(round_s=time.time() - t0)
        elif first:                                           # resumed inside a round: its policy from the checkpoint
            run.keep(round_model=ck["round_model"])
            round_policy = copy.deepcopy(policy)
            round_policy.load_state_dict(ck["round_model"])
            self.candidates = score_candidates(round_policy, self.scenes, self.caches, run.device, self.workers)


if __name__ == "__main__":
    main()
