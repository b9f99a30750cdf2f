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

import numpy as np
import torch
from tqdm import tqdm

import data
import losses
from common import (STOP, all_sum, catch_stop_signals, check_finite, check_resume, check_run_paths, default_run_dir,
                    epoch_batches, load_checkpoint, my_share, open_source, read_checkpoint, restore, run_stage,
                    save_checkpoint, score_candidates, seed_everything, stopped, to_device, val_pdms, wrap_ddp,
                    write_run)
from config import arg, flatten, nested, parse_config, to_dict
from data import DataConfig
from losses import LossConfig
from model import ModelConfig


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
    batch_size: int = arg(16, "batch size (paper 16 per GPU, 2 GPUs)", lo=1)
    lr: float = arg(5e-5, "AdamW learning rate (paper 5e-5)", positive=True)
    weight_decay: float = arg(0.01, "AdamW weight decay (paper silent; PyTorch default 0.01)", lo=0.0)
    round_every: int = arg(1, "regenerate and rescore the candidates with the current policy every k epochs "
                              "(paper: 'iterative manner', k not given)", lo=1)
    eval_every: int = arg(1, "validation PDMS every k epochs and after the last", lo=1)
    workers: int = arg(2, "processes that score candidates with scorer.py (1 = in process)", lo=1)
    resume: bool = arg(False, "continue the run in --out (weights, optimiser, pi_ref, the round's policy, epoch and "
                              "step, data order, RNG states)")
    # --- losses of Stage II; the data and model configs come from the Stage I checkpoint (of the model, only the
    # reward weights w of Eq. 6 are a flag here: R and R* aggregate with them)
    loss: LossConfig = nested(LossConfig)
    data: DataConfig = nested(DataConfig, only=())
    model: ModelConfig = nested(ModelConfig, only=("w",))


PRESETS = {"cpu": {"epochs": 10, "round_every": 2}, "paper": {"epochs": 10, "round_every": 1, "workers": 16}}
OUTPUTS = ("out", "run_dir")              # what a run writes: a --config replay never takes them from its file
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


def train(cfg, rank, world, device):
    log = print if rank == 0 else (lambda *a, **k: None)                      # only rank 0 prints and writes files
    if cfg.batch_size % world:
        raise SystemExit(f"--batch_size {cfg.batch_size} (the global batch) must be divisible by the {world} processes")
    if rank == 0:
        check_run_paths(cfg, {"--init": cfg.init, "--data.root": cfg.data.root})
    seed_everything(cfg.seed)

    # pi_theta and pi_ref from the Stage I checkpoint (with the model config of this run: its reward weights)
    pi_theta, ckpt = load_checkpoint(cfg.init, device)
    if ckpt["config"]["model"]["variant"] != "emplan" or ckpt["config"].get("variant") == "dense":
        raise SystemExit(f"{cfg.init} is a {ckpt['config'].get('variant')!r} model; Stage II needs an EMPlan one")
    if ckpt.get("stage") != "pretrain":
        raise SystemExit(f"{cfg.init} is a {ckpt.get('stage')} checkpoint; --init takes a Stage I (pretrain.py) one")
    pi_theta.cfg = cfg.model                                                   # model.w may differ from Stage I's
    pi_ref = copy.deepcopy(pi_theta).eval().requires_grad_(False)
    resumed = check_resume(cfg, "finetune") if cfg.resume else None

    try:  # the data Stage I was trained on: read as it is, never rebuilt (a missing or changed cache is an error)
        root = open_source(cfg.data)
        train_set = data.SceneDataset(root, "train")
        val_set = data.SceneDataset(root, "val")
        train_caches = [s.metric_cache for s in data.load_scenes(root, "train")]
        val_scenes = data.load_scenes(root, "val") if rank == 0 else None
    except data.CacheError as e:
        raise SystemExit(f"{e} (the data of Stage I checkpoint {cfg.init})") from None
    anchors = pi_theta.V.detach().cpu()
    gen = torch.Generator().manual_seed(cfg.seed)
    optimizer = torch.optim.AdamW(pi_theta.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    log(f"Stage II from {cfg.init}: {len(train_set)} train scenes x {cfg.model.n_anchors} candidates; device "
        f"{device}{f' x {world} processes' if world > 1 else ''}; {cfg.epochs} epochs, lr {cfg.lr}, new candidates "
        f"every {cfg.round_every} epoch(s), sup {cfg.loss.sup}")

    start_epoch, start_step, partial = 1, 0, ({}, {}, 0)
    if resumed:
        # pi_ref and the policy that generated the current round's candidates come from the checkpoint itself
        pi_ref.load_state_dict(resumed["ref_model"])
        restore(resumed, pi_theta, optimizer, gen)
        history, start_epoch, start_step = resumed["history"], resumed["epoch"] + 1, resumed.get("step", 0)
        partial = resumed.get("partial") or partial
        log(f"resumed {cfg.out}: epoch {resumed['epoch']} done" + f", {start_step} steps of the next" * bool(start_step))
        if start_epoch > cfg.epochs:
            return log(f"{cfg.out} has finished its {cfg.epochs} epochs; nothing to resume (raise --epochs to go on)")
    else:
        val0 = val_pdms(pi_theta, val_set, val_scenes, device, cfg.workers) if rank == 0 else {"PDMS": 0.0}
        history = [{"epoch": 0, **{f"val_{k}": v for k, v in val0.items() if k != "n_invalid"}}]
        log(f"epoch   0/{cfg.epochs} | val PDMS {val0['PDMS']:.1f} (Stage I policy)")
    model = wrap_ddp(pi_theta, device, world)
    catch_stop_signals()
    for epoch in range(start_epoch, cfg.epochs + 1):
        t0, t_round = time.time(), 0.0
        if (epoch - 1) % cfg.round_every == 0 and not (epoch == start_epoch and start_step):
            # a round: the current policy's refined candidates of every training scene, scored by the offline evaluator
            round_model = copy.deepcopy(pi_theta.state_dict())
            V_hat, S_eval = score_candidates(pi_theta, train_set, train_caches, device, cfg.workers)
            t_round = time.time() - t0
        elif epoch == start_epoch:
            # resumed inside a round: its candidates again, from the round's policy kept in the checkpoint (the same
            # candidates, bit for bit on CPU)
            round_model, gen_net = resumed["round_model"], copy.deepcopy(pi_theta)
            gen_net.load_state_dict(round_model)
            V_hat, S_eval = score_candidates(gen_net, train_set, train_caches, device, cfg.workers)
        # BatchNorm keeps its Stage I statistics (eval mode) so that pi_theta = pi_ref exactly at the start (r = 0);
        # the model has no dropout, so eval mode changes nothing else and gradients flow as usual.
        pi_theta.eval()
        gen_epoch = gen.get_state()                                            # replays this epoch's order on resume
        batches = epoch_batches(len(train_set), cfg.batch_size, gen)
        (sums, means, n), partial = partial, ({}, {}, 0)
        for step in tqdm(range(start_step, len(batches)), desc=f"epoch {epoch}/{cfg.epochs}", leave=False,
                         disable=rank > 0):
            # data: this process's share of the global batch and the round's candidates of its scenes
            idx = my_share(batches[step], rank, world)
            batch = to_device(torch.utils.data.default_collate([train_set[i] for i in idx]), device)
            batch["scored"] = V_hat[idx].to(device)                          # ours: the scorer reads them
            # forward: R of pi_theta and of the frozen pi_ref (Eq. 6)
            out = model(batch)
            with torch.no_grad():
                R_ref = pi_ref(batch)["R"]                                     # (B, N)
            # loss: R* and D+ / D- / D_ref from the evaluator, r_theta, z0, L_KTO and reward supervision (Eq. 6-10)
            loss, terms = losses.L_finetune(out, R_ref, V_hat[idx].to(device), S_eval[idx].to(device),
                                            batch["expert"], cfg.model.w, cfg.loss)
            # bookkeeping: the terms over the processes, a stop request, a non-finite loss stops before the update
            *vals, stop = all_sum([*terms.values(), float(STOP["signal"] > 0)], device, world)
            terms = {k: v if k.startswith("n_") else v / world for k, v in zip(terms, vals)}  # set sizes: totals
            check_finite(terms, f"epoch {epoch} step {step + 1}", cfg.out)
            # backward, update
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            # logging and checkpoints
            for k, v in terms.items():
                if k.startswith("n_"):
                    sums[k] = sums.get(k, 0) + int(v)                         # set sizes: totals over the epoch
                elif not np.isnan(v):
                    means.setdefault(k, []).append(v)                         # the rest: mean over batches
            n += 1
            if stop and step + 1 < len(batches):                              # a signal: checkpoint inside the epoch
                if rank == 0:                                                  # data state: this epoch's start
                    save_checkpoint(cfg.out, "finetune", pi_theta, optimizer, epoch - 1, anchors, cfg, history,
                                    torch.Generator().set_state(gen_epoch), step=step + 1, partial=(sums, means, n),
                                    ref_model=pi_ref.state_dict(), round_model=round_model)
                    write_run(cfg.run_dir, cfg, history)
                raise stopped(f"at epoch {epoch} step {step + 1}", cfg.out)
        start_step = 0
        row = {"epoch": epoch, **{k: float(np.mean(v)) for k, v in means.items()}, **sums, "round_s": t_round}
        if rank == 0 and (epoch % cfg.eval_every == 0 or epoch == cfg.epochs):
            val = val_pdms(pi_theta, val_set, val_scenes, device, cfg.workers)
            row.update({f"val_{k}": v for k, v in val.items() if k != "n_invalid"})
        row["time_s"] = time.time() - t0
        history.append(row)

        def g(k):                                                             # a logged value, NaN if absent
            return row.get(k, float("nan"))
        val_txt = f" | val PDMS {row['val_PDMS']:.1f}" if "val_PDMS" in row else ""
        log(f"epoch {epoch:3d}/{cfg.epochs} | loss {g('loss'):.4f} (L_KTO {g('L_KTO'):.4f} L_sup {g('L_sup'):.4f}) "
            f"| z0 {g('z0'):+.4f} | D+ {row.get('n_pos', 0)} R* {g('R_star_pos'):+.2f} | D- {row.get('n_neg', 0)} "
            f"R* {g('R_star_neg'):+.2f} | D_ref {row.get('n_ref', 0)}{val_txt} | {row['time_s']:.0f} s")
        if rank == 0:
            save_checkpoint(cfg.out, "finetune", pi_theta, optimizer, epoch, anchors, cfg, history, gen,
                            ref_model=pi_ref.state_dict(), round_model=round_model)
            write_run(cfg.run_dir, cfg, history)                       # with the checkpoint, never before
        if all_sum([float(STOP["signal"] > 0)], device, world)[0] and epoch < cfg.epochs:
            raise stopped(f"after epoch {epoch}", cfg.out)


def main(argv=None):
    run_stage(train, parse(argv))


if __name__ == "__main__":
    main()
