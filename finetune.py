"""Stage II of EMPlan (paper Sec. III-C): reward-guided fine-tuning, reward supervision + L_KTO (Eq. 6-10).

    python finetune.py                                   # checkpoints/pretrain.pt -> checkpoints/finetune.pt, runs/finetune/
    python finetune.py --preset paper                    # the paper's 10 epochs (GPU)
    python finetune.py --loss.sup score --out checkpoints/finetune_scoresup.pt     # Table VI 'KTO + Score Sup.'
    python finetune.py --seed 1 --init checkpoints/seed1/pretrain.pt --out checkpoints/seed1/finetune.pt

The Stage I checkpoint becomes pi_theta (trained) and a frozen copy pi_ref. Each round ("iterative manner"):
  1. run the current policy over the training scenes -> its N refined candidates V_hat per scene,
  2. score every candidate with scorer.py, the offline evaluator (all N of a scene in one call) -> S_eval (N, 5),
  3. then train: losses.L_finetune computes the evaluator reward R* (Eq. 6), the sets D+ / D- / D_ref, r_theta
     (Eq. 7-8), z0 (Eq. 9), L_KTO (Eq. 10) and the reward supervision, batch by batch.
The data and model configs come from the Stage I checkpoint; --loss.* flags set Stage II's losses.
"""
import copy
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

import data
import losses
from data import DataConfig
from losses import LossConfig
from model import ModelConfig, arg
from pretrain import (METRIC_FIELDS, build_source, load_checkpoint, parse_config, pick_device, predict,
                      save_checkpoint, score_many, seed_everything, to_device, val_pdms, write_config, write_logs,
                      default_run_dir)


@dataclass
class Config:
    # --- run
    seed: int = arg(0, "seed of the one seeding block (data order)")
    init: str = arg("checkpoints/pretrain.pt", "Stage I checkpoint: pi_theta starts from it, pi_ref is a frozen copy")
    out: str = arg("checkpoints/finetune.pt", "checkpoint path")
    run_dir: str = arg("", "folder for config.json and the log (default runs/<out file stem>)")
    device: str = arg("auto", "auto (CUDA when present, else CPU) | cpu | cuda")
    # --- optimisation (paper Sec. IV-A)
    epochs: int = arg(10, "Stage II epochs (paper 10)")
    batch_size: int = arg(16, "batch size (paper 16 per GPU, 2 GPUs)")
    lr: float = arg(5e-5, "AdamW learning rate (paper 5e-5)")
    weight_decay: float = arg(0.01, "AdamW weight decay (paper silent; PyTorch default 0.01)")
    round_every: int = arg(1, "regenerate and rescore the candidates with the current policy every k epochs "
                              "(paper: 'iterative manner', k not given)")
    eval_every: int = arg(1, "validation PDMS every k epochs and after the last")
    workers: int = arg(2, "processes that score candidates with scorer.py (1 = in process)")
    # --- losses of Stage II; data and model are copied from the Stage I checkpoint (computed in runtime)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig, metadata={"cli": False})
    model: ModelConfig = field(default_factory=ModelConfig, metadata={"cli": False})


PRESETS = {"tiny": {"epochs": 4, "round_every": 2}, "paper": {"epochs": 10, "round_every": 1, "workers": 16}}


def collect_candidates(net, train_set, caches, device, workers):
    """Steps 1-2 of a round: the current policy's refined candidates V_hat (n, N, 8, 3) and the offline evaluator's
    sub-scores S_eval (n, N, 5) of every one of them (NC, DAC, EP, TTC, C; a candidate the scorer rejects counts 0)."""
    V_hat = predict(net, train_set, device, keys=("V_hat",))["V_hat"]          # (n, N, 8, 3)
    res = score_many(caches, V_hat, workers, desc="scoring candidates")
    S_eval = np.stack([np.stack([getattr(r, k) for k in METRIC_FIELDS], -1) for r in res])  # (n, N, 5)
    return torch.from_numpy(V_hat).float(), torch.from_numpy(np.nan_to_num(S_eval, nan=0.0)).float()


def main(argv=None):
    cfg = parse_config(Config, PRESETS, argv, __doc__)
    t_start = time.time()
    seed_everything(cfg.seed)
    device = pick_device(cfg.device)

    # pi_theta and pi_ref from the Stage I checkpoint
    pi_theta, ckpt = load_checkpoint(cfg.init, device)
    if ckpt["config"]["model"]["variant"] != "emplan":
        raise SystemExit(f"{cfg.init} is a {ckpt['config']['model']['variant']!r} model; Stage II needs an EMPlan one")
    pi_ref = copy.deepcopy(pi_theta).eval().requires_grad_(False)
    cfg.data = DataConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["config"]["data"].items()})
    cfg.model = pi_theta.cfg
    cfg.loss.w, cfg.loss.eps = tuple(cfg.model.w), cfg.model.eps              # one Eq. (6) for R and R*
    cfg.run_dir = cfg.run_dir or default_run_dir(cfg.out)
    write_config(cfg.run_dir, cfg)

    root = build_source(ckpt["config"], cfg.data)                            # the data source of Stage I
    train_set = data.SceneDataset(root, "train", n_anchors=cfg.model.n_anchors)
    val_set = data.SceneDataset(root, "val", n_anchors=cfg.model.n_anchors)
    train_caches = [s.metric_cache for s in data.load_scenes(root, "train")]
    val_scenes = data.load_scenes(root, "val")
    anchors = pi_theta.V.detach().cpu()
    gen = torch.Generator().manual_seed(cfg.seed)
    optimizer = torch.optim.AdamW(pi_theta.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    print(f"Stage II from {cfg.init}: {len(train_set)} train scenes x {cfg.model.n_anchors} candidates; device "
          f"{device}; {cfg.epochs} epochs, lr {cfg.lr}, new candidates every {cfg.round_every} epoch(s), sup "
          f"{cfg.loss.sup}")

    val0 = val_pdms(pi_theta, val_set, val_scenes, device, cfg.workers)
    history = [{"epoch": 0, **{f"val_{k}": v for k, v in val0.items() if k != "n_invalid"}}]
    print(f"epoch   0/{cfg.epochs} | val PDMS {val0['PDMS']:.1f} (Stage I policy)")
    for epoch in range(1, cfg.epochs + 1):
        t0 = time.time()
        if (epoch - 1) % cfg.round_every == 0:  # a new round: candidates of the current policy, scored offline
            V_hat, S_eval = collect_candidates(pi_theta, train_set, train_caches, device, cfg.workers)
            t_round = time.time() - t0
        # BatchNorm keeps its Stage I statistics (eval mode) so that pi_theta = pi_ref exactly at the start (r = 0);
        # the model has no dropout, so eval mode changes nothing else and gradients flow as usual.
        pi_theta.eval()
        loader = torch.utils.data.DataLoader(train_set, batch_size=cfg.batch_size, shuffle=True, generator=gen,
                                             drop_last=len(train_set) > cfg.batch_size)
        sums, means, n = {}, {}, 0
        for batch in tqdm(loader, desc=f"epoch {epoch}/{cfg.epochs}", leave=False):
            batch = to_device(batch, device)
            idx = batch["index"].cpu()
            out = pi_theta(batch)
            with torch.no_grad():
                R_ref = pi_ref(batch)["R"]                                     # (B, N) frozen reference policy
            loss, terms = losses.L_finetune(out, R_ref, V_hat[idx].to(device), S_eval[idx].to(device),
                                            batch["expert"], cfg.loss)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            for k, v in terms.items():
                if k.startswith("n_"):
                    sums[k] = sums.get(k, 0) + v                              # set sizes: totals over the epoch
                elif not np.isnan(v):
                    means.setdefault(k, []).append(v)                         # the rest: mean over batches
            n += 1
        row = {"epoch": epoch, **{k: float(np.mean(v)) for k, v in means.items()}, **sums,
               "round_s": t_round if (epoch - 1) % cfg.round_every == 0 else 0.0}
        if epoch % cfg.eval_every == 0 or epoch == cfg.epochs:
            val = val_pdms(pi_theta, val_set, val_scenes, device, cfg.workers)
            row.update({f"val_{k}": v for k, v in val.items() if k != "n_invalid"})
        row["time_s"] = time.time() - t0
        history.append(row)
        g = lambda k: row.get(k, float("nan"))  # noqa: E731
        val_txt = f" | val PDMS {row['val_PDMS']:.1f}" if "val_PDMS" in row else ""
        print(f"epoch {epoch:3d}/{cfg.epochs} | loss {g('loss'):.4f} (L_KTO {g('L_KTO'):.4f} L_sup {g('L_sup'):.4f}) "
              f"| z0 {g('z0'):+.4f} | D+ {row.get('n_pos', 0)} R* {g('R_star_pos'):+.2f} | D- {row.get('n_neg', 0)} "
              f"R* {g('R_star_neg'):+.2f} | D_ref {row.get('n_ref', 0)}{val_txt} | {row['time_s']:.0f} s")
        save_checkpoint(cfg.out, "finetune", pi_theta, optimizer, epoch, anchors, cfg, history, gen)
        write_logs(cfg.run_dir, history)
    print(f"saved {cfg.out}; total {time.time() - t_start:.0f} s")


if __name__ == "__main__":
    main()
