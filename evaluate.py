"""Evaluation on the test split: the paper's Tables I, II (and IV, V, VI) on our benchmark, NAVSIM CSVs, figures.

    python evaluate.py                      # Table I + Table II + figures, for every method whose checkpoint exists
    python evaluate.py --seeds 0 1 2        # EMPlan rows (both recipes) as mean +- std over checkpoints/seed{s}/
    python evaluate.py --ablations          # also Tables IV (offset, SFLoss), V (N, latency), VI (fine-tuning
                                            # objective) on the paper's recipe, and each departure of our recipe
    python evaluate.py --source real        # the real logs of ../shared/real (BEV-input planners of checkpoints/real)
    python evaluate.py --source real --show 12   # + PNGs of the real-log samples where the human fails NC or DAC
    python evaluate.py --diagnose           # why EMPlan picks what it picks: selection decomposition, head AUCs, offsets
    python evaluate.py --metric both        # Table I also in NAVSIM v2's EPDMS (table1_epdms.md, csv_v2/)

Every method is scored by scorer.py (NAVSIM v1.1 PDM score) on the same split and writes one NAVSIM-format CSV,
results/csv/<method>.csv (a row per scene and the `average` row). Table columns are NAVSIM's average row in percent:
the mean over valid scenes of each sub-score, and PDMS = the mean of the per-scene scores (never recombined).
A method whose checkpoint is missing is listed with the command that trains it. EMPlan has four rows: the paper's
recipe (pretrain.pt, finetune.pt) and ours (ours_pretrain.pt, ours_finetune.pt: --recipe ours), each w/o and with
fine-tuning; rows are compared by their paired per-scene difference with a bootstrap CI over the scenes.
Outputs: results/table1.md (+ table1_epdms.md, table2.md, ablations.md), results/csv/ (+ csv_v2/),
results/figures/{fig3_qualitative,fig5_rewards,training_curves}.png; with --source real: results/real/ (and
results/real/show/ with --show).
"""
import dataclasses
import io
import re
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Tuple

import numpy as np
import torch
from matplotlib.path import Path as MplPath

import data
import scorer
import world
from analysis import figures
from common import (check_outputs, check_writable, load_checkpoint, markdown, model_config, pick_device,
                    predict, read_checkpoint, score_many, summarise, to_device, write_text)
from config import arg, from_dict, parse_config
from pdm import geometry


@dataclass
class Config:
    ckpt_dir: str = arg("checkpoints", "folder holding the checkpoints named in METHODS and ABLATIONS")
    out_dir: str = arg("results", "tables, CSVs and figures are written here")
    data_root: str = arg("", "dataset folder (default: the one stored in the EMPlan checkpoint)")
    split: str = arg("test", "split to evaluate", choices=("test", "val"))
    seeds: Tuple[int, ...] = arg((), "EMPlan and ablation rows over checkpoints/seed{s}/ (mean +- std)")
    ablations: bool = arg(False, "also Tables IV, V, VI (the paper's recipe) and our recipe's departures (D, E)")
    figures: bool = arg(True, "write the figures")
    n_scenes: int = arg(4, "test scenes per figure", lo=1)
    latency_repeats: int = arg(30, "timed batch-1 forward passes per model (median reported)", lo=1)
    device: str = arg("auto", "auto (CUDA when present, else CPU) | cpu | cuda", choices=("auto", "cpu", "cuda"))
    workers: int = arg(2, "processes that run scorer.py", lo=1)
    source: str = arg("synthetic", "synthetic | navsim (the cache pretrain.py --source navsim built) | real (AV2 + "
                                   "nuScenes logs in --source_root; BEV-input and ego-status planners only)",
                      choices=("synthetic", "navsim", "real"))
    source_root: str = arg("../shared/real", "--source real: folder holding av2/ and nuscenes_scenarionet/")
    show: int = arg(0, "--source real: PNGs of this many samples where the human fails NC or DAC (<out>/show)", lo=0)
    diagnose: bool = arg(False, "only the diagnosis of EMPlan checkpoints (selection decomposition, within-scene AUC "
                                "and calibration of every sub-score head, offset statistics) -> <out>/diagnosis.md")
    diagnose_ckpts: Tuple[str, ...] = arg((), "--diagnose: these checkpoints (default: pretrain.pt and finetune.pt of "
                                              "--ckpt_dir)")
    export: str = arg("", "only write the planner export that real/navsim_bridge.py's EMPlanAgent runs in NAVSIM's own "
                          "environment (EMPlan of --ckpt_dir: finetune.pt, else pretrain.pt) to this file")
    train_missing: bool = arg(False, "first train, one run after another, every checkpoint the tables lack (Table I, "
                                     "then IV, V, VI, D; with --seeds, per seed), skipping finished runs and resuming "
                                     "unfinished ones; logs in <ckpt_dir>/logs (analysis/experiments.py)")
    metric: str = arg("pdms", "Table I's score: pdms (NAVSIM v1.1, the paper's) | epdms (NAVSIM v2: Table I in "
                              "EPDMS -> table1_epdms.md, csv_v2/) | both (both printed); table1.md is always written",
                      choices=("pdms", "epdms", "both"))


# Table I rows: name, Input, Supervision, Anchor (paper's columns), how it plans (a rule, or the checkpoint file of a
# trained row), and for a trained row the flags that make it (train_command adds --seed, --init and --out). EMPlan in
# both recipes: the paper's (the defaults) and ours (--recipe ours), each without and with Stage II.
PAPER, OURS = "EMPlan (paper recipe)", "EMPlan (--recipe ours)"
METHODS = [
    ("Human", "-", "-", "-", "expert", None),
    ("PDM-Closed", "Perception GT", "-", "-", "pdm_closed", None),
    ("Anchor nearest the expert", "Human future", "-", "256", "nearest_anchor", None),
    ("Constant Velocity", "Ego status", "-", "-", "constant_velocity", None),
    ("Ego-status MLP", "Ego status", "Human", "-", "ego_mlp.pt", "--variant ego_mlp"),
    ("TransFuser-like", "C", "Human", "-", "transfuser.pt", "--variant single"),
    ("Hydra-MDP-like", "C", "Human & Rule", "8192", "hydra_dense.pt", "--variant dense"),
    ("EMPlan w/o FT (paper recipe)", "C", "Human & Rule", "256", "pretrain.pt", ""),
    (PAPER, "C", "Human & Rule", "256", "finetune.pt", ""),
    ("EMPlan w/o FT (--recipe ours)", "C", "Human & Rule", "256", "ours_pretrain.pt", "--recipe ours"),
    (OURS, "C", "Human & Rule", "256", "ours_finetune.pt", "--recipe ours"),
]
# Ablation tables: title, rows (label, checkpoint file, the flags that make it), the pairs whose per-scene difference
# is reported with its bootstrap CI, and (Table IV) the checkpoint whose offsets are also taken away at test time.
# Tables IV-VI test the paper's claims on the paper's recipe; table D tests each of our departures on our recipe;
# table E holds further design rows of our recipe (read when present, never trained by --train_missing).
W_O_FT, KTO_RS = "w/o Fine-tuning", "KTO + Reward Sup. (paper recipe)"
OURS_1, OURS_2 = "ours, w/o FT (--recipe ours)", "ours, EMPlan (--recipe ours)"
REF_ONLY = "KTO + Reward Sup., candidates from pi_ref only"
ABLATIONS = {
    "IV": dict(title="offset refinement and SFLoss (paper recipe, Stage I models)", rows=[
        ("offset off, SFLoss off", "abl_nooffset_nosf.pt", "--model.use_offset false --loss.sim_focal false"),
        ("offset on, SFLoss off", "abl_nosf.pt", "--loss.sim_focal false"),
        ("offset on, SFLoss off, BCE at the focal loss's gradient scale", "abl_nosf_matched.pt",
         "--loss.sim_focal false --loss.lambda_sim 1.14 1.36 0.68 0.68 0.23"),
        ("offset on, SFLoss on (paper recipe)", "pretrain.pt", "")],
        pairs=[("offset on, SFLoss off", "offset off, SFLoss off"),
               ("offset on, SFLoss on (paper recipe)", "offset on, SFLoss off"),
               ("offset on, SFLoss on (paper recipe)", "offset on, SFLoss off, BCE at the focal loss's gradient scale"),
               ("offset on, SFLoss on (paper recipe)", "offset on, SFLoss on (paper recipe); offsets removed at test")],
        no_offsets="pretrain.pt"),
    "V": dict(title="number of anchors N (paper recipe, Stage I models; N = 128 and 256 by k-means on the training "
                    "experts, N = 512 on an augmented pool of them: data.DataConfig.anchor_sizes)", rows=[
        ("N = 128", "abl_n128.pt", "--model.n_anchors 128"),
        ("N = 256", "pretrain.pt", ""),
        ("N = 512", "abl_n512.pt", "--model.n_anchors 512")],
        pairs=[("N = 256", "N = 128"), ("N = 512", "N = 256")]),
    "VI": dict(title="the fine-tuning objective (paper recipe; every Stage II row from the same Stage I models)", rows=[
        (W_O_FT, "pretrain.pt", ""),
        ("KTO + Score Sup.", "finetune_scoresup.pt", "--loss.sup score"),
        (KTO_RS, "finetune.pt", ""),
        ("Reward Sup. alone (no KTO)", "finetune_nokto.pt", "--loss.lambda_kto 0"),
        ("KTO alone (no reward sup.)", "finetune_nosup.pt", "--loss.sup none"),
        (REF_ONLY, "finetune_refonly.pt", "--round_every 10")],
        pairs=[("KTO + Score Sup.", W_O_FT), (KTO_RS, W_O_FT), (KTO_RS, "KTO + Score Sup."),
               (KTO_RS, "Reward Sup. alone (no KTO)"), (KTO_RS, "KTO alone (no reward sup.)"),
               ("KTO alone (no reward sup.)", W_O_FT), (KTO_RS, REF_ONLY)]),
    "D": dict(name="Our recipe", title="each departure from the paper taken away alone (--recipe ours)", rows=[
        ("w/o FT, the paper's recipe", "pretrain.pt", ""),
        ("w/o FT, without the scored trajectory's Fourier input", "ours_scoreraw.pt",
         "--recipe ours --model.score_refined false"),
        ("w/o FT, without the BEV along the trajectory", "ours_notrajbev.pt", "--recipe ours --model.traj_bev false"),
        ("w/o FT, without refined targets (the anchors' S*_sim)", "ours_norefine.pt",
         "--recipe ours --refine_every 0"),
        ("w/o FT, anchors by k-means on the training experts", "ours_trainanchors.pt",
         "--recipe ours --data.anchor_pool 0 --data.root data/synthetic"),
        (OURS_1, "ours_pretrain.pt", "--recipe ours"),
        ("EMPlan, the paper's recipe", "finetune.pt", ""),
        ("EMPlan, Stage II without L_sim", "ours_finetune_nosim.pt", "--recipe ours --loss.sim_ft 0"),
        ("EMPlan, Stage II without L_im", "ours_finetune_noim.pt", "--recipe ours --loss.im_ft 0"),
        (OURS_2, "ours_finetune.pt", "--recipe ours")],
        pairs=[(OURS_1, "w/o FT, the paper's recipe"),
               (OURS_1, "w/o FT, without the scored trajectory's Fourier input"),
               (OURS_1, "w/o FT, without the BEV along the trajectory"),
               (OURS_1, "w/o FT, without refined targets (the anchors' S*_sim)"),
               (OURS_1, "w/o FT, anchors by k-means on the training experts"),
               (OURS_2, "EMPlan, the paper's recipe"),
               (OURS_2, "EMPlan, Stage II without L_sim"),
               (OURS_2, "EMPlan, Stage II without L_im")]),
    "E": dict(name="Further design rows", title="of our recipe (--recipe ours; Stage I unless noted)", optional=True,
              rows=[
        ("tau_im = 0.35 m (WoTE's temperature in our d)", "ours_tau035.pt", "--recipe ours --loss.tau_im 0.35"),
        ("tau_im = 0.5 m", "ours_tau05.pt", "--recipe ours --loss.tau_im 0.5"),
        ("2,400 training scenes, 6 epochs (the same steps)", "ours_n2400.pt",
         "--recipe ours --data.n_train 2400 --data.root data/synthetic_ours_n2400 --epochs 6 --refine_every 2"),
        ("the frame 0.5 s earlier as input", "ours_pastframe.pt",
         "--recipe ours --data.past_frame true --data.root data/synthetic_ours_past"),
        ("fine BEV grid 32 x 64 (bev_fine_up 2, as --preset paper)", "ours_fine2.pt",
         "--recipe ours --model.bev_fine_up 2"),
        ("BEV 64 m ahead (128 x 128 pixels, 16 x 16 scene tokens)", "ours_bev64.pt",
         "--recipe ours --data.bev_hw 128 128 --data.root data/synthetic_ours_bev64 --model.env_hw 16 16"),
        (OURS_1, "ours_pretrain.pt", "--recipe ours"),
        ("EMPlan, balanced lambda_D = 3.2", "ours_finetune_balanced.pt", "--recipe ours --loss.lambda_D 3.2"),
        ("EMPlan, no KTO", "ours_finetune_nokto.pt", "--recipe ours --loss.lambda_kto 0"),
        ("EMPlan, new candidates every epoch", "ours_finetune_r1.pt", "--recipe ours --round_every 1"),
        ("EMPlan, reward sup. through S_im only", "ours_finetune_supim.pt", "--recipe ours --loss.sup_heads im"),
        (OURS_2, "ours_finetune.pt", "--recipe ours")],
        pairs=[(OURS_1, "tau_im = 0.35 m (WoTE's temperature in our d)"), (OURS_1, "tau_im = 0.5 m"),
               ("2,400 training scenes, 6 epochs (the same steps)", OURS_1),
               ("the frame 0.5 s earlier as input", OURS_1),
               ("fine BEV grid 32 x 64 (bev_fine_up 2, as --preset paper)", OURS_1),
               ("BEV 64 m ahead (128 x 128 pixels, 16 x 16 scene tokens)", OURS_1),
               (OURS_2, "EMPlan, balanced lambda_D = 3.2"), (OURS_2, "EMPlan, no KTO"),
               ("EMPlan, new candidates every epoch", OURS_2), (OURS_2, "EMPlan, reward sup. through S_im only")]),
}


def train_command(fname, flags, folder, seed=None):
    """The command that trains a row's checkpoint folder/fname: its script (finetune*.pt: Stage II from the Stage I
    checkpoint of its recipe in the same folder), --seed when given, the row's flags, --out. A folder outside
    checkpoints/ also gets its own --run_dir (the default run folder follows checkpoints/ only)."""
    folder, stage2 = Path(folder), "finetune" in fname
    argv = ["python", "finetune.py" if stage2 else "pretrain.py"] + (["--seed", str(seed)] if seed is not None else [])
    argv += flags.split()
    if stage2:
        argv += ["--init", str(folder / ("ours_pretrain.pt" if "--recipe ours" in flags else "pretrain.pt"))]
    argv += ["--out", str(folder / fname)]
    if folder.parts[:1] != ("checkpoints",):
        argv += ["--run_dir", str(folder / "runs" / Path(fname).stem)]
    return argv


TABLE1_FILES = tuple(how for *_, how, flags in METHODS if flags is not None)   # the trained rows of Table I
# Table I directions reported with their paired CI
TABLE1_PAIRS = [(PAPER, "EMPlan w/o FT (paper recipe)"), (OURS, "EMPlan w/o FT (--recipe ours)"), (OURS, PAPER),
                ("EMPlan w/o FT (--recipe ours)", "EMPlan w/o FT (paper recipe)"), (PAPER, "Hydra-MDP-like"),
                ("EMPlan w/o FT (paper recipe)", "TransFuser-like"), (PAPER, "Anchor nearest the expert"),
                (OURS, "Anchor nearest the expert")]
COLS = scorer.METRICS + ("PDMS",)


# ----------------------------------------------------------------------------- planners

def constant_velocity(scene):
    """NAVSIM ConstantVelocityAgent: speed = |v|, poses ((i+1) 0.5 s * speed, 0, 0), i = 0..7."""
    speed = float(np.linalg.norm(scene.velocity))
    return np.stack([(np.arange(1, 9) * 0.5 * speed), np.zeros(8), np.zeros(8)], -1)   # (8, 3)


def rule_plan(rule, s, anchors=None):
    if rule == "nearest_anchor":  # privileged: EMPlan's best imitation (the WTA winner), what the rule heads must beat
        return anchors[np.linalg.norm(anchors[..., :2] - s.expert[:, :2], axis=-1).mean(-1).argmin()]
    if rule == "expert":
        return s.expert
    if rule == "pdm_closed":  # privileged: PDM-Closed on the ground-truth objects and map
        return s.metric_cache.reference if s.metric_cache.reference is not None else scorer.pdm_closed(s.metric_cache)
    if rule == "constant_velocity":
        return constant_velocity(s)
    raise ValueError(rule)


def rule_plans(rule, scenes, anchors=None):
    """(n, 8, 3) plans and {scene index: reason} of the scenes whose planner failed (their plan is NaN)."""
    plans, failed = [], {}
    for i, s in enumerate(scenes):
        try:
            plans.append(np.asarray(rule_plan(rule, s, anchors), np.float64).reshape(8, 3))
        except Exception as e:  # noqa: BLE001 (one scene's failure is that scene's row, valid=False)
            plans.append(np.full((8, 3), np.nan))
            failed[i] = f"planner failed: {type(e).__name__}: {e}"
    return np.stack(plans), failed


def report_invalid(name, tokens, plans, res, failed, log):
    """NAVSIM's treatment of a failed scene: valid=False in the CSV, left out of the averages, the reason logged."""
    why = [(t, failed.get(i) or getattr(r, "reason", None) or ("non-finite planner output" if not
            np.isfinite(plans[i]).all() else "scorer: valid=False")) for i, (t, r) in enumerate(zip(tokens, res))
           if not r.valid[0]]
    if why:
        log.writelines(f"{name}\t{t}\t{reason}\n" for t, reason in why)
        print(f"  {name}: {len(why)} of {len(res)} scenes invalid (valid=False, not in the averages), e.g. "
              f"{why[0][0]}: {why[0][1]}")


@torch.no_grad()
def latency_ms(net, dataset, device, repeats):
    """Median wall time of one batch-1 forward pass + selection (model.plan) on real test inputs."""
    batch = to_device(torch.utils.data.default_collate([dataset[0]]), device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times = []
    for it in range(repeats + 3):
        sync()
        t0 = time.perf_counter()
        net.plan(batch)
        sync()
        if it >= 3:
            times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times)


# ----------------------------------------------------------------------------- the statistical protocol

def seed_paths(ckdir, fname, seeds):
    """The checkpoint of a row: <ckdir>/<fname>, or <ckdir>/seed<s>/<fname> for each seed."""
    return [ckdir / f"seed{s}" / fname for s in seeds] if seeds else [ckdir / fname]


def paired_ci(a, b, n_boot=10000, seed=0):
    """Paired per-scene difference of two rows: a, b (seeds, scenes) per-scene PDMS (0..1) -> mean difference in
    points and the 95 % percentile bootstrap CI over scenes of (mean over seeds of a) - (mean over seeds of b)."""
    d = 100 * (np.nanmean(a, 0) - np.nanmean(b, 0))                           # (scenes,)
    d = d[np.isfinite(d)]
    idx = np.random.default_rng(seed).integers(0, len(d), (n_boot, len(d)))
    boot = d[idx].mean(1)
    return float(d.mean()), float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def per_seed(per_row, score="PDMS"):
    """One line of the rows measured over several seeds: each seed's score (the mean over its valid scenes)."""
    rows = [f"{name} {' / '.join(f'{100 * np.nanmean(s):.1f}' for s in v)}" for name, v in per_row.items()
            if len(v) > 1]
    return [f"{score} per seed: " + "; ".join(rows)] if rows else []


def comparisons(per_row, pairs, score="PDMS"):
    """One line per pair (A, B) with both rows present: the paired difference, its CI, and whether A > B holds."""
    lines = []
    for a, b in pairs:
        if a in per_row and b in per_row:
            m, lo, hi = paired_ci(per_row[a], per_row[b])
            verdict = "holds" if lo > 0 else ("reversed" if hi < 0 else "not shown (the CI contains 0)")
            lines.append(f"- {a} − {b}: {m:+.1f} {score}, 95 % CI [{lo:+.1f}, {hi:+.1f}] (paired over "
                         f"{per_row[a].shape[1]} scenes, {per_row[a].shape[0]} / {per_row[b].shape[0]} seeds): "
                         f"{a} > {b} {verdict}")
    return lines


@torch.no_grad()
def plan_without_offsets(net, dataset, device):
    """Table IV's within-model offset ablation: the model scores its raw anchors (the scorer sees V, not V_hat) and
    outputs the chosen anchor as it is. -> (n, 8, 3)."""
    net.eval()
    plans = []
    for batch in torch.utils.data.DataLoader(dataset, batch_size=32, shuffle=False):
        batch = to_device(batch, device)
        batch["scored"] = net.V.expand(len(batch["status"]), -1, -1, -1)
        best = net(batch)["R"].argmax(-1)                                      # (B,)
        plans.append(net.V[best].cpu())
    return torch.cat(plans).numpy()


# ----------------------------------------------------------------------------- tables

def fmt(vals):
    """One value or a list over seeds -> '87.3' or '87.3 ± 0.4' (population std over seeds)."""
    vals = [v for v in np.atleast_1d(vals)]
    if len(vals) == 1:
        return f"{vals[0]:.1f}"
    return f"{np.mean(vals):.1f} ± {np.std(vals):.1f}"


# ----------------------------------------------------------------------------- the real logs (--source real)

def footprint_ok(scene):
    """Expert poses 0.5..4 s with the scene's ego car: all corners in the drivable area and no overlap with an
    object box of the same keyframe (the logged-footprint check of docs/real-data.md; no
    re-simulation). -> (8,) bool."""
    c, e = scene.metric_cache, scene.expert
    L, W, C = c.ego_length, c.ego_width, c.ego_rear_axle_to_center
    centre = e[:, :2] + C * np.stack([np.cos(e[:, 2]), np.sin(e[:, 2])], -1)  # (8, 2) box centres
    corners = world.box_corners(centre[:, 0], centre[:, 1], e[:, 2], L, W)   # (8, 4, 2)
    inside = np.zeros(32, bool)
    for p, holes in zip(c.drivable_polygons, c.drivable_holes or [[]] * len(c.drivable_polygons)):
        crossings = sum(MplPath(r).contains_points(corners.reshape(-1, 2)) for r in [p, *holes])
        inside |= crossings % 2 == 1                                          # even-odd rule
    ok = inside.reshape(8, 4).all(1)
    m, k = np.nonzero(c.obj_present[:, 1:9])                                  # (object, pose) pairs present
    ob = c.obj_boxes[m, k + 1]                                                # (n, 7) x, y, heading, length, width, ..
    hit = geometry.boxes_overlap(ob[:, :2] - centre[k], np.cos(e[k, 2]), np.sin(e[k, 2]), L / 2, W / 2,
                                 np.cos(ob[:, 2]), np.sin(ob[:, 2]), ob[:, 3] / 2, ob[:, 4] / 2)
    ok[k[hit]] = False
    return ok


def real_log_notes(scenes, human, scores):
    """Lines under the real-log table: how often the logged human scores NC = DAC = 1 and, per source, the recording
    car, the logged footprint check and each method's PDMS. human: per-scene PDMResults; scores: {method: (n,)}."""
    ok = np.array([r.no_at_fault_collisions[0] == 1 and r.drivable_area_compliance[0] == 1 for r in human])
    lines = [f"Human NC = 1 and DAC = 1: {ok.sum()}/{len(ok)} = {100 * ok.mean():.1f}% of samples"]
    for fam in sorted({s.family for s in scenes}):
        idx = [i for i, s in enumerate(scenes) if s.family == fam]
        fp, c = sum(footprint_ok(scenes[i]).sum() for i in idx), scenes[idx[0]].metric_cache
        pdms = ", ".join(f"{n} {100 * np.nanmean(v[idx]):.1f}" for n, v in scores.items())
        lines.append(f"  {fam} ({len(idx)} samples; ego {c.ego_length:.3f} x {c.ego_width:.3f} m, wheel base "
                     f"{c.ego_wheel_base:.3f} m): human NC = DAC = 1 in {ok[idx].sum()}/{len(idx)}; logged expert "
                     f"footprint (no re-simulation) in the drivable area and clear of objects in {fp}/{8 * len(idx)} "
                     f"poses; PDMS {pdms}")
    return lines


# ----------------------------------------------------------------------------- the NAVSIM agent's checkpoint (--export)

def export_agent(ckdir, path):
    """real/navsim_bridge.py's planner export of EMPlan's checkpoint (finetune.pt, else pretrain.pt, of ckdir): a dict of
    plain tensors and a string, {state_dict, anchors (N, 8, 3), config (JSON: model config, data sizes, source)},
    that torch.load(weights_only=True) reads under NAVSIM's torch 2.0.1 / numpy 1.23 (no numpy arrays, no pickled
    classes). A planner that reads the ground-truth BEV is refused: no NAVSIM agent is given it."""
    import json
    import os
    check_outputs({"--export": path}, {"--ckpt_dir": ckdir})
    if Path(path).is_dir():
        raise SystemExit(f"--export {path} is a folder; name the file to write (nothing was changed)")
    if Path(path).exists() and not is_agent_export(path):
        raise SystemExit(f"--export {path} exists and is not a planner export of ours; nothing was changed: choose "
                         "another --export")
    check_writable(Path(path).parent, flag="--export")
    src = next((Path(ckdir) / n for n in ("finetune.pt", "pretrain.pt") if (Path(ckdir) / n).is_file()), None)
    if src is None:
        raise SystemExit(f"--export: no finetune.pt or pretrain.pt in {ckdir} (train one first, see the README; or "
                         "pass --ckpt_dir)")
    net, ckpt = load_checkpoint(src)
    if net.cfg.input_mode == "bev" and net.cfg.variant != "ego_mlp":
        raise SystemExit(f"--export: {src} reads the ground-truth BEV raster (--model.input_mode bev), a privileged "
                         "input no NAVSIM agent gets; export a camera-input planner")
    data_cfg = ckpt["config"].get("data", {})
    config = dict(format="emplan-navsim-agent/1", model=json.loads(json.dumps(dataclasses.asdict(net.cfg))),
                  data={k: data_cfg.get(k) for k in ("image_hw", "bev_hw", "bev_res")}, checkpoint=str(src),
                  stage=ckpt.get("stage"), epoch=ckpt.get("epoch"))
    anchors = ckpt["anchors"] if ckpt.get("anchors") is not None else torch.zeros(0, 8, 3)
    export = {"state_dict": {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()},
              "anchors": torch.as_tensor(anchors).float().contiguous(), "config": json.dumps(config)}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        torch.save(export, tmp)
        torch.load(tmp, map_location="cpu", weights_only=True)              # what the bridge will do
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return src, Path(path)


def is_agent_export(path) -> bool:
    """Whether a file is a planner export of ours (export_agent: weights only, its config naming our format)."""
    import json
    try:
        ex = torch.load(path, map_location="cpu", weights_only=True)
        return json.loads(ex["config"])["format"].startswith("emplan-navsim-agent/")
    except Exception:  # noqa: BLE001 (whatever a foreign file makes torch.load raise)
        return False


# ----------------------------------------------------------------------------- Table I in EPDMS (--metric epdms | both)

COLS_V2 = scorer.METRICS_V2 + ("EPDMS",)


def score_v2_job(job):
    """One scene in NAVSIM v2: the plans (R, 8, 3) of every Table I row in one scorer call (one per-scene
    preparation; pairwise EP keeps the rows independent), the human filter with the logged expert, EC against each
    row's plan made 0.5 s earlier (previous None: EC missing). A scene the scorer cannot score gets valid=False and
    the reason in `.reason`, as in the PDMS table."""
    cache, plans, human, previous = job
    try:
        return scorer.score(cache, plans, version="v2", human=human, previous=previous)
    except Exception as e:  # noqa: BLE001 (one scene's failure is that scene's row, valid=False)
        nan = np.full(len(plans), np.nan)
        res = scorer.EPDMResults(*[nan] * 10, np.zeros(len(plans), bool), nan, nan, nan)
        res.reason = f"scorer failed: {type(e).__name__}: {e}"
        return res


def row_of(res, r):
    """Candidate r of a scene's EPDMResults as a one-row result (what write_csv and average take per scene)."""
    arrays = {f.name: getattr(res, f.name)[r:r + 1] for f in dataclasses.fields(res)
              if isinstance(getattr(res, f.name), np.ndarray)}
    out = scorer.EPDMResults(**arrays)
    out.reason = getattr(res, "reason", None)
    return out


def epdms_table(cfg, out, root, scenes, present, memo, anchors, device, log):
    """Table I in NAVSIM v2's EPDMS, for the rows Table I has (present: name -> (Input, Supervision, Anchor, how,
    checkpoint paths)). Every row plans on each scene and on the same scene 0.5 s earlier, for the two-frame
    extended comfort: a checkpoint on the previous observation (camera, BEV, status), Human's previous plan is the
    logged future from the previous frame, PDM-Closed re-plans on the previous frame's metric cache, Constant
    Velocity keeps the previous speed, the nearest anchor is the one nearest the previous expert. The human filter
    uses the logged expert. memo: Table I's {checkpoint: (summary, scores, plans, net)}. Writes
    <out>/csv_v2/<method>.csv (NAVSIM v2's columns) and <out>/table1_epdms.md; returns the table's text."""
    t0 = time.time()
    prev_scenes = [s.previous for s in scenes]
    has_prev = all(p is not None for p in prev_scenes)
    try:
        prev_set = data.SceneDataset(root, cfg.split, previous=True) if has_prev else None
    except data.CacheError:
        prev_set, has_prev = None, False
    runs = []                                                                  # (name, csv name, plans, previous)
    for name, (inp, sup, anc, how, paths) in present.items():
        if not how.endswith(".pt"):
            plans = rule_plans(how, scenes, anchors)[0]
            prev = rule_plans(how, prev_scenes, anchors)[0] if has_prev else None
            runs.append((name, slug(name), plans, prev))
            continue
        seeded = bool(cfg.seeds)                                              # Table I's CSV names
        for p, s in zip(paths, cfg.seeds or [0]):
            _, _, plans, net = memo[p]
            prev = predict(net, prev_set, device)["plan"] if has_prev else None
            runs.append((name, slug(name) + (f"_seed{s}" if seeded else ""), plans, prev))
    jobs = []
    for i, sc in enumerate(scenes):
        plans = np.stack([r[2][i] for r in runs]).astype(np.float64)
        previous = (sc.metric_cache.past_ego_states[-1], np.stack([r[3][i] for r in runs])) if has_prev else None
        jobs.append((sc.metric_cache, plans, sc.expert, previous))
    with data.worker_pool(cfg.workers) as pool:
        res = data.pool_map(pool, score_v2_job, jobs, "EPDMS")
    (out / "csv_v2").mkdir(parents=True, exist_ok=True)                       # only now: after the start-up checks
    tokens, by_name, per_scene = [s.token for s in scenes], {}, {}
    for r, (name, csv_name, plans, _) in enumerate(runs):
        rows = [row_of(x, r) for x in res]
        report_invalid(f"{csv_name} (EPDMS)", tokens, plans, rows, {}, log)
        scorer.write_csv(out / "csv_v2" / f"{csv_name}.csv", tokens, rows)
        by_name.setdefault(name, []).append(scorer.average(rows))
        per_scene.setdefault(name, []).append([float(x.score[0]) for x in rows])
    table = []
    for name, (inp, sup, anc, how, paths) in present.items():
        avgs = by_name[name]
        vals = [[100 * a[f] for a in avgs] for f in scorer.METRIC_FIELDS_V2 + ("score",)]
        table.append([name, inp, sup, anc] + [fmt(v) if np.all(np.isfinite(v)) else "-" for v in vals])
    header = ["Method", "Input", "Supervision", "Anchor"] + [c + " ↑" for c in COLS_V2]
    notes = [f"Split {cfg.split} of {root}: {len(scenes)} scenes; NAVSIM v2 extended PDM score (scorer.py, version "
             "v2), in percent: the mean over valid scenes of each sub-score of NAVSIM v2's CSV "
             f"({out / 'csv_v2'}), EPDMS the mean of the per-scene scores. Human filter with the logged expert; HC "
             "over the logged past (-1.5, -1.0, -0.5 s, NAVSIM's 2 Hz history)."]
    if has_prev:
        notes.append("EC: each method's plan against its own plan on the same scene 0.5 s earlier (checkpoints on the "
                     "previous observation; Human: the logged future from the previous frame; PDM-Closed re-planned "
                     "on the previous frame; Constant Velocity at the previous speed; nearest anchor to the previous "
                     "expert).")
    else:
        notes.append(f"EC: not computed (no scenes 0.5 s earlier in {root} / {cfg.split}; only the test split of a "
                     "synthetic cache has them): its weight is dropped (/ 14), as NAVSIM does without a previous "
                     "frame.")
    if cfg.seeds:
        notes.append(f"EMPlan rows: mean ± std over seeds {list(cfg.seeds)}.")
    notes += comparisons({name: np.array(v) for name, v in per_scene.items()}, TABLE1_PAIRS, "EPDMS")
    title = "on the real logs (AV2 + nuScenes)" if cfg.source == "real" else "(our benchmark)"
    text = f"Table I in EPDMS, NAVSIM v2 {title}\n\n{markdown(header, table)}\n\n" + "\n".join(notes) + "\n"
    write_text(out / "table1_epdms.md", text)
    print(f"  EPDMS of {len(runs)} rows: {time.time() - t0:.1f} s")
    return text


def slug(name):
    """A method's CSV name: 'EMPlan w/o FT (--recipe ours)' -> 'emplan_wo_ft_recipe_ours'."""
    return "_".join(re.findall(r"[a-z0-9]+", name.lower().replace("/", "")))


# ----------------------------------------------------------------------------- start-up checks

ROLES = {"ego_mlp.pt": "ego_mlp", "transfuser.pt": "single", "hydra_dense.pt": "dense"}   # other files: EMPlan


def role(fname):
    """(stage, variant) the checkpoint file of a METHODS / ABLATIONS row must hold: Stage II only in finetune*.pt."""
    return ("finetune" if "finetune" in fname else "pretrain"), ROLES.get(fname, "emplan")


def planned_checkpoints(cfg, ckdir):
    """{path: (stage, variant)} of every existing checkpoint this evaluation will read (stage None: any stage)."""
    if cfg.diagnose:                                                          # EMPlan checkpoints, of any stage
        asked = {Path(p): (None, "emplan") for p in cfg.diagnose_ckpts}
        default = {ckdir / n: role(n) for n in ("pretrain.pt", "finetune.pt")}
        return {p: r for p, r in (asked or default).items() if p.is_file()}
    names = [how for *_, how, _ in METHODS if how.endswith(".pt")]
    if cfg.ablations and cfg.source != "real":                               # --source real has no ablation tables
        names += [fname for spec in ABLATIONS.values() for _, fname, _ in spec["rows"]]
    paths = {ckdir / n: role(n) for n in names}                              # figures and curves read these too
    for n in names:
        paths.update({p: role(n) for p in seed_paths(ckdir, n, cfg.seeds)})
    return {p: r for p, r in paths.items() if p.is_file()}


def input_fields(model_cfg, variant):
    """The data fields a model's input depends on: the camera strip or the BEV raster (the ego MLP reads neither).
    Sizes, seeds and splits may differ: any split of the same world is a fair test."""
    if variant == "ego_mlp":
        return ()
    past = ("past_frame",) if model_cfg.get("past_frame") else ()
    return (("image_hw",) if model_cfg["input_mode"] == "camera" else ("bev_hw", "bev_res")) + past


def past_frame_root(path, dataset) -> str:
    """The data root a checkpoint was trained on when it reads the frame 0.5 s earlier (--data.past_frame) and the
    evaluated dataset has none (the same test scenes with past frames are there); "" when it can be read here."""
    trained = read_checkpoint(path)["config"]
    return trained["data"]["root"] if trained["model"].get("past_frame") and dataset.past_bev is None else ""


def data_config_here(cfg, root):
    """The data config of the cache this evaluation reads. --source real: the planners' cache at root, whose BEV
    grid the real cache gets, and its target folder must be replaceable; else root's own, of the same source."""
    if cfg.source == "real":
        conf = data.read_meta(root)["config"] if data.is_cache(root) else data.cache_config(data.DataConfig())
        target = Path(conf["root"]).parent / "real"
        if not data.is_cache(target):
            data.check_replaceable(target)
        return conf
    meta = data.read_meta(root)
    kind = (meta.get("source") or {}).get("kind", "synthetic")
    if kind != cfg.source:
        raise data.CacheError(f"{root} holds a {kind} cache, not a {cfg.source} one; nothing was evaluated: pass "
                              f"--source {kind}")
    return meta["config"]


def check_checkpoint(path, want, source, conf, root):
    """One checkpoint against its row (stage and variant), its model config, and the inputs the cache holds."""
    ck = read_checkpoint(path)
    c, (stage, variant) = ck["config"], want
    got = c.get("variant") or c["model"]["variant"]                          # Stage II configs have no --variant
    if got != variant or (stage and ck.get("stage") != stage):
        takes = f"a {stage} checkpoint" if stage else "a checkpoint"
        raise SystemExit(f"{path} is a {ck.get('stage')} checkpoint of variant {got}, but its row takes {takes} of "
                         f"variant {variant}; nothing was evaluated: move it away or pass --ckpt_dir")
    model_config(path, ck)
    if source == "real" and c["model"]["input_mode"] == "camera" and got != "ego_mlp":
        return                                                                # listed as missing: no cameras there
    if c["model"].get("past_frame") and not conf.get("past_frame"):
        return                                                                # listed as missing: no past frames
    diff = [f"{k} {c['data'].get(k)} vs {conf.get(k)}" for k in input_fields(c["model"], got)
            if c["data"].get(k) != conf.get(k)]
    if diff:
        raise SystemExit(f"{path} was trained on other inputs than {root} holds ({'; '.join(diff)}); nothing was "
                         "evaluated: pass the --data_root it was trained on")


def unfinished(paths):
    """The checkpoints among paths whose run has not finished its epochs (interrupted, or still running: each epoch
    saves one), each with how far it got; [] when every one is finished. Such a file is never scored as its row."""
    short = []
    for p in paths:
        ck = read_checkpoint(p)
        done, total = ck.get("epoch", 0), ck["config"].get("epochs", 0)
        if done < total:
            short.append(f"{p} has {done} of its {total} epochs (an interrupted or running run: finish it with its "
                         "command and --resume)")
    return short


def check_inputs(cfg, ckdir, root):
    """Before any work: the paths, then every checkpoint this evaluation reads against its row and the data."""
    if ckdir.exists() and not ckdir.is_dir():
        raise SystemExit(f"--ckpt_dir {ckdir} is a file, not a folder of checkpoints")
    if cfg.source == "real" and not Path(cfg.source_root).is_dir():
        raise SystemExit(f"--source_root {cfg.source_root}: no such folder (it holds the real logs: av2/ and "
                         "nuscenes_scenarionet/)")
    try:
        conf = data_config_here(cfg, root)
    except data.CacheError as e:
        raise SystemExit(f"{e} (or pass --data_root)") from None
    for path, want in planned_checkpoints(cfg, ckdir).items():
        check_checkpoint(path, want, cfg.source, conf, root)


# ----------------------------------------------------------------------------- --train_missing

def planned_runs(cfg, ckdir):
    """Every trained row's run in the order of the tables (Table I, its EMPlan rows first: the other tables start
    from them; with --ablations then IV, V, VI, D; the optional table E is never trained), per seed with --seeds,
    each checkpoint once."""
    from analysis.experiments import Run
    rows = [(how, flags) for *_, how, flags in METHODS if flags is not None]
    rows = [r for r in rows if "--variant" not in r[1]] + [r for r in rows if "--variant" in r[1]]   # EMPlan first
    if cfg.ablations:
        rows += [(fname, flags) for spec in ABLATIONS.values() if not spec.get("optional")
                 for _, fname, flags in spec["rows"]]
    runs, seen = [], set()
    for fname, flags in rows:
        for seed, path in zip(cfg.seeds or [None], seed_paths(ckdir, fname, cfg.seeds)):
            if path in seen:
                continue
            seen.add(path)
            argv = train_command(fname, flags, path.parent, seed)
            needs = Path(argv[argv.index("--init") + 1]) if "--init" in argv else None
            runs.append(Run(str(path.relative_to(ckdir)), argv, path, needs))
    return runs


# ----------------------------------------------------------------------------- main

def main(argv=None):
    cfg = parse_config(Config, argv, __doc__, outputs=("out_dir", "export"))
    if cfg.export:  # the NAVSIM agent's checkpoint, and nothing else
        print("exported {} -> {} (real.navsim_bridge.EMPlanAgent)".format(*export_agent(cfg.ckpt_dir, cfg.export)))
        return
    t_start = time.time()
    device = pick_device(cfg.device)
    ckdir, out = Path(cfg.ckpt_dir), Path(cfg.out_dir)
    if cfg.train_missing:
        if cfg.source != "synthetic" or cfg.diagnose:
            raise SystemExit("--train_missing trains the synthetic benchmark's tables; run it without --source / "
                             "--diagnose")
        from analysis import experiments
        failed = experiments.train_missing(planned_runs(cfg, ckdir), ckdir)
        print(f"--train_missing: {len(failed)} run(s) failed: {', '.join(failed)} (their logs: {ckdir / 'logs'})"
              if failed else "--train_missing: every run is done; the tables follow")
    if cfg.source == "real":  # never overwrite the synthetic tables; the bev checkpoints of checkpoints/real by default
        out = out / "real" if cfg.out_dir == Config().out_dir else out
        if cfg.ckpt_dir == Config().ckpt_dir and Path("checkpoints/real").is_dir():
            ckdir = Path("checkpoints/real")
    check_writable(out / "csv", out / "figures", *([out / "csv_v2"] if cfg.metric != "pdms" else []))
    torch.manual_seed(0)

    root = cfg.data_root
    if not root:                                                               # the data of the EMPlan checkpoints
        for path in [Path(p) for p in cfg.diagnose_ckpts] + [ckdir / "finetune.pt", ckdir / "pretrain.pt"]:
            if path.is_file():
                root = read_checkpoint(path)["config"]["data"]["root"]
                break
        root = root or data.DataConfig().root
    check_inputs(cfg, ckdir, root)
    metric = (data.read_meta(root).get("config") or {}).get("metric", "v1.1") if cfg.source != "real" else "v1.1"
    if cfg.diagnose and metric != "v1.1":    # the diagnosis reads the cache's S*_sim as the v1.1 truth of the anchors
        raise SystemExit(f"--diagnose: {root} was built with --data.metric {metric}, and the diagnosis compares the "
                         "heads with NAVSIM v1.1 scores; nothing was diagnosed: pass a v1.1 cache as --data_root")
    check_outputs({"--out_dir": out}, {"--ckpt_dir": ckdir, "--data_root": root,
                                       **{f"--diagnose_ckpts {p}": p for p in cfg.diagnose_ckpts}})
    try:
        if cfg.source == "real":  # the real logs as a cache beside the planners' data: their BEV size, their anchors
            from real import logs
            dcfg = from_dict(data.DataConfig, data.read_meta(root)["config"]) if data.is_cache(root) \
                else data.DataConfig()
            try:
                root = logs.build_cache("real", cfg.source_root, dataclasses.replace(
                    dcfg, root=str(Path(dcfg.root).parent / "real"), image_hw=None), anchors_root=dcfg.root)
            except (FileNotFoundError, RuntimeError, logs.LogFormatError) as e:
                raise SystemExit(f"--source real: {e}") from None
            cfg.figures, cfg.ablations = False, False
        scenes = data.load_scenes(root, cfg.split)
        dataset = data.SceneDataset(root, cfg.split)
    except data.CacheError as e:
        raise SystemExit(f"{e} (or pass --data_root)") from None
    for d in (out / "csv", out / "figures"):                                 # only now: a failed start makes none
        d.mkdir(parents=True, exist_ok=True)
    caches, tokens = [s.metric_cache for s in scenes], [s.token for s in scenes]
    print(f"evaluating on {root} / {cfg.split}: {len(scenes)} scenes; device {device}")
    if cfg.diagnose:                                                           # diagnosis.py, and nothing else
        paths = [Path(p) for p in cfg.diagnose_ckpts] or [ckdir / n for n in ("pretrain.pt", "finetune.pt")
                                                           if (ckdir / n).is_file()]
        if not paths:
            raise SystemExit(f"--diagnose: no EMPlan checkpoint in {ckdir} (pass --diagnose_ckpts)")
        for p in paths:
            if past_root := past_frame_root(p, dataset):
                raise SystemExit(f"--diagnose: {p} reads the frame 0.5 s earlier, which {root} lacks; nothing was "
                                 f"diagnosed: pass --data_root {past_root}")
        from analysis import diagnosis
        diagnosis.diagnose_checkpoints(paths, root, cfg.split, scenes, dataset, device, cfg.workers, out)
        print(f"evaluate.py --diagnose: {time.time() - t_start:.0f} s")
        return
    invalid_log = io.StringIO()  # method, token, reason of every scene with valid=False (written at the end)

    cache = {}  # checkpoint path -> (summary, per-scene scores, plans, net)

    def run(ckpt_path, csv_name):
        """Plan with a checkpoint over the split, score with scorer.py, write its CSV."""
        if ckpt_path in cache:
            return cache[ckpt_path]
        net, ckpt = load_checkpoint(ckpt_path, device)
        plans = predict(net, dataset, device, desc=f"planning {csv_name}")["plan"]   # (n, 8, 3)
        res = score_many(caches, plans[:, None], cfg.workers, desc=f"scoring {csv_name}", robust=True)
        report_invalid(csv_name, tokens, plans, res, {}, invalid_log)
        scorer.write_csv(out / "csv" / f"{csv_name}.csv", tokens, res)
        cache[ckpt_path] = (summarise(res), np.array([float(r.score[0]) for r in res]), plans, net)
        return cache[ckpt_path]

    # ---- Table I: every method on the same split
    rows, plans_all, scores_all, results_all, seed_scores, missing = [], {}, {}, {}, {}, []
    present = {}                                                               # name -> its row, for the EPDMS table
    lat, n_invalid = {}, {}
    emplan = next((p for p in seed_paths(ckdir, "pretrain.pt", cfg.seeds)[:1] if p.is_file()), None)
    try:                                                                       # EMPlan's anchors, else the cache's
        anchors = read_checkpoint(emplan)["anchors"].numpy() if emplan else data.load_anchors(root, 256)
    except data.CacheError:
        anchors = None
    for name, inp, sup, anc, how, flags in METHODS:
        t0 = time.time()
        if how == "nearest_anchor" and anchors is None:
            missing.append((name, ["no anchors (no EMPlan checkpoint, no anchors_256.npy)"], "python pretrain.py"))
            continue
        if not how.endswith(".pt"):
            plans, failed = rule_plans(how, scenes, anchors)
            res = score_many(caches, plans[:, None], cfg.workers, desc=f"scoring {name}", robust=True)
            report_invalid(slug(name), tokens, plans, res, failed, invalid_log)
            scorer.write_csv(out / "csv" / f"{slug(name)}.csv", tokens, res)
            summ, per_scene = [summarise(res)], np.array([float(r.score[0]) for r in res])
            results_all[name], seed_scores[name] = res, per_scene[None]
        else:
            seeded = bool(cfg.seeds)
            paths = seed_paths(ckdir, how, cfg.seeds)
            cmd = " ".join(train_command(how, flags, paths[0].parent, cfg.seeds[0] if seeded else None))
            if not all(p.is_file() for p in paths):
                missing.append((name, [str(p) for p in paths if not p.is_file()], cmd))
                continue
            if short := unfinished(paths):
                missing.append((name, short, cmd))
                continue
            mc = read_checkpoint(paths[0])["config"]["model"]
            if cfg.source == "real" and mc["input_mode"] == "camera" and mc["variant"] != "ego_mlp":
                bev = (f"python finetune.py --init checkpoints/real/pretrain.pt --out checkpoints/real/{how}"
                       if how.startswith("finetune") else
                       f"{cmd.split(' --out ')[0]} --model.input_mode bev --out checkpoints/real/{how}")
                missing.append((name, [f"{paths[0]} has camera input (none in the real logs)"],
                                f"{bev}; then --ckpt_dir checkpoints/real"))
                continue
            if cfg.source == "real" and mc.get("past_frame"):
                missing.append((name, [f"{paths[0]} reads the frame 0.5 s earlier (the real-log readers keep the "
                                       "current frame only)"], cmd))
                continue
            if past_root := past_frame_root(paths[0], dataset):
                missing.append((name, [f"{paths[0]} reads the frame 0.5 s earlier, which {root} lacks"],
                                f"python evaluate.py --data_root {past_root}"))
                continue
            got = [run(p, slug(name) + (f"_seed{s}" if seeded else "")) for p, s in zip(paths, cfg.seeds or [0])]
            summ, per_scene, plans, net = [g[0] for g in got], got[0][1], got[0][2], got[0][3]
            seed_scores[name] = np.stack([g[1] for g in got])                 # (seeds, scenes)
            lat[name] = latency_ms(net, dataset, device, cfg.latency_repeats)
            if not seeded:
                inp = {"camera": "C", "bev": "BEV GT"}.get(net.cfg.input_mode, inp) if inp == "C" else inp
        plans_all[name], scores_all[name] = plans, per_scene
        n_invalid[name] = sum(s["n_invalid"] for s in summ)
        rows.append([name, inp, sup, anc] + [fmt([s[c] for s in summ]) for c in COLS])
        present[name] = (inp, sup, anc, how, paths if how.endswith(".pt") else [])
        print(f"  {name:20s} PDMS {rows[-1][-1]:>12s}  ({time.time() - t0:.1f} s)")
    header = ["Method", "Input", "Supervision", "Anchor"] + [c + " ↑" for c in COLS]
    table1 = markdown(header, rows)
    notes = [f"Split {cfg.split} of {root}: {len(scenes)} scenes; NAVSIM v1.1 PDM score (scorer.py), in percent."]
    if cfg.seeds:
        notes.append(f"EMPlan rows: mean ± std over seeds {list(cfg.seeds)}.")
    notes += [f"{name}: {k} invalid scene(s) (valid=False, left out of the averages; reasons in "
              f"{out / 'invalid_scenes.tsv'})" for name, k in n_invalid.items() if k]
    for name, paths, cmd in missing:
        verb = "read it with" if cmd.startswith("python evaluate.py") else "train with"   # a checkpoint on other data
        notes.append(f"missing {name}: {', '.join(paths)} ({verb} `{cmd}`)")
    notes += per_seed(seed_scores)
    notes += comparisons(seed_scores, TABLE1_PAIRS)
    if cfg.source == "real":
        notes += real_log_notes(scenes, results_all["Human"], scores_all)
    title = "Table I layout on the real logs (AV2 + nuScenes)" if cfg.source == "real" else "Table I (our benchmark)"
    text = f"{title}\n\n{table1}\n\n" + "\n".join(notes) + "\n"
    write_text(out / "table1.md", text)
    if cfg.metric != "epdms":
        print("\n" + text)
    if cfg.metric != "pdms":                                                  # Table I in NAVSIM v2's EPDMS
        print("\n" + epdms_table(cfg, out, root, scenes, present, cache, anchors, device, invalid_log))
    if cfg.source == "real" and cfg.show:
        bad = figures.human_failures(out / "show", scenes, results_all["Human"], cfg.show)
        print(f"human NC or DAC failures ({len(bad)}): {', '.join(scenes[i].token for i in bad)}; PNGs of the first "
              f"{min(cfg.show, len(bad))} in {out / 'show'}")

    # ---- Table II: efficiency of the anchor-based methods
    rows2 = [[n, rows[[r[0] for r in rows].index(n)][-1], f"{lat[n]:.1f} ms"] for n in
             ("Hydra-MDP-like", "EMPlan") if n in lat]
    if rows2:
        text2 = (f"Table II (efficiency; batch 1, median of {cfg.latency_repeats}, {device.type}, "
                 f"{torch.get_num_threads()} threads)\n\n" + markdown(["Method", "PDMS ↑", "Latency ↓"], rows2) + "\n")
        write_text(out / "table2.md", text2)
        print(text2)

    # ---- Tables IV, V, VI and the design choices: ablations, every row over the seeds when --seeds is given
    if cfg.ablations:
        parts = []
        for tab, spec in ABLATIONS.items():
            own = [f for _, f, _ in spec["rows"] if f not in TABLE1_FILES]          # the table's own checkpoints
            if spec.get("optional") and not any(p.is_file() for f in own for p in seed_paths(ckdir, f, cfg.seeds)):
                parts.append(f"{spec['name']} {spec['title']}: none trained (their commands: docs/experiments.md)")
                continue
            rows_a, miss, per_row = [], [], {}
            for label, fname, flags in spec["rows"]:
                paths = seed_paths(ckdir, fname, cfg.seeds)
                cmd = " ".join(train_command(fname, flags, paths[0].parent, cfg.seeds[0] if cfg.seeds else None))
                if not all(p.is_file() for p in paths):
                    miss.append(f"missing {label}: {', '.join(str(p) for p in paths if not p.is_file())} (train "
                                f"with `{cmd}`{', and so for each seed' if cfg.seeds else ''})")
                    continue
                if short := unfinished(paths):
                    miss.append(f"missing {label}: {'; '.join(short)}")
                    continue
                if past_root := past_frame_root(paths[0], dataset):
                    miss.append(f"not read {label}: it takes the frame 0.5 s earlier, which {root} lacks (the same "
                                f"test scenes with past frames: `python evaluate.py --data_root {past_root}`)")
                    continue
                got = [run(p, Path(fname).stem + (f"_seed{s}" if cfg.seeds else "")) for p, s in
                       zip(paths, cfg.seeds or [0])]
                per_row[label] = np.stack([g[1] for g in got])                 # (seeds, scenes)
                extra = []
                if tab == "V":
                    net = got[0][3]
                    extra = [f"{latency_ms(net, dataset, device, cfg.latency_repeats):.1f} ms",
                             f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f} M"]
                rows_a.append([label] + [fmt([g[0][c] for g in got]) for c in COLS] + extra)
                if spec.get("no_offsets") == fname:                           # the offset's own effect, in one model
                    res = [score_many(caches, plan_without_offsets(g[3], dataset, device)[:, None], cfg.workers,
                                      robust=True) for g in got]
                    label = f"{label}; offsets removed at test"
                    per_row[label] = np.stack([[float(r.score[0]) for r in rs] for rs in res])
                    rows_a.append([label] + [fmt([summarise(rs)[c] for rs in res]) for c in COLS] + extra)
            head = ["Setting"] + [c + " ↑" for c in COLS] + (["Latency ↓", "Param."] if tab == "V" else [])
            parts.append(f"{spec.get('name', 'Table ' + tab)}: {spec['title']}\n\n" + markdown(head, rows_a)
                         + "\n\n" + "\n".join(per_seed(per_row) + comparisons(per_row, spec["pairs"]) + miss))
        text3 = "\n\n".join(parts) + "\n"
        write_text(out / "ablations.md", text3)
        print(text3)

    # ---- figures
    if cfg.figures:
        own = ckdir / f"seed{cfg.seeds[0]}" if cfg.seeds else ckdir         # with --seeds: the first seed's run
        emplan = own / "finetune.pt" if (own / "finetune.pt").is_file() else own / "pretrain.pt"
        hist = {n: read_checkpoint(own / n)["history"]
                for n in ("pretrain.pt", "finetune.pt") if (own / n).is_file()}
        figures.curves(out / "figures" / "training_curves.png", hist.get("pretrain.pt"), hist.get("finetune.pt"))
        if emplan.is_file():
            # challenging scenes: lowest TransFuser-like (else EMPlan w/o FT) score, one per scenario family
            ref = next((n for n in ("TransFuser-like", "EMPlan w/o FT (paper recipe)", PAPER) if n in scores_all),
                       None)
            order = np.lexsort((np.arange(len(scenes)), scores_all[ref]))
            picks, fams = [], set()
            for i in order:
                if scenes[i].family not in fams:
                    picks.append(int(i))
                    fams.add(scenes[i].family)
                if len(picks) == cfg.n_scenes:
                    break
            picks += [int(i) for i in order if int(i) not in picks][: cfg.n_scenes - len(picks)]
            net, _ = load_checkpoint(emplan, device)
            sub = torch.utils.data.Subset(dataset, picks)
            pred = predict(net, sub, device, keys=("plan", "V_hat", "R"))
            V_hat = np.zeros((len(scenes),) + pred["V_hat"].shape[1:], np.float32)
            R = np.full((len(scenes), pred["R"].shape[1]), np.nan, np.float32)
            V_hat[picks], R[picks] = pred["V_hat"], pred["R"]
            res = score_many([caches[i] for i in picks], pred["V_hat"], cfg.workers)
            unsafe = np.zeros(R.shape, bool)
            unsafe[picks] = np.stack([(r.no_at_fault_collisions == 0) | (r.drivable_area_compliance == 0)
                                      | ~r.valid for r in res])
            figures.qualitative(out / "figures" / "fig3_qualitative.png", scenes, picks, plans_all, scores_all, V_hat)
            figures.rewards(out / "figures" / "fig5_rewards.png", scenes, picks, V_hat, R, unsafe)
        print(f"figures in {out / 'figures'}")
    write_text(out / "invalid_scenes.tsv", invalid_log.getvalue())
    print(f"evaluate.py: {time.time() - t_start:.0f} s")


if __name__ == "__main__":
    main()
