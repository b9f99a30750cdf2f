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
from analysis.tables import (ABLATIONS, METHODS, OURS, PAPER, PAPER_PDMS, TABLE1_FILES, TABLE1_PAIRS, mismatch,
                             planned_runs, role, seed_paths, train_command)
from common import (check_outputs, check_results, check_writable, load_checkpoint, markdown, model_config,
                    pick_device, predict, read_checkpoint, score_many, summarise, to_device, write_text)
from config import arg, from_dict, parse_config
from pdm import geometry
from store import cache as store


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


def comparisons(per_row, pairs, score="PDMS", claims=None, table=""):
    """One line per pair (A, B) with both rows present: the paired difference, its CI, and whether A > B holds (the
    paper's difference beside it where the paper has both rows: analysis.tables.PAPER_PDMS). Each such paper claim
    is also appended to the list claims as (table, A, B, paper, here, CI low, CI high)."""
    lines = []
    for a, b in pairs:
        if a in per_row and b in per_row:
            m, lo, hi = paired_ci(per_row[a], per_row[b])
            verdict = "holds" if lo > 0 else ("reversed" if hi < 0 else "not shown (the CI contains 0)")
            paper = ""
            if score == "PDMS" and a in PAPER_PDMS and b in PAPER_PDMS:
                d_paper = PAPER_PDMS[a] - PAPER_PDMS[b]
                paper = f"paper {d_paper:+.1f}; here "
                if claims is not None:
                    claims.append((table, a, b, d_paper, m, lo, hi))
            lines.append(f"- {a} − {b}: {paper}{m:+.1f} {score}, 95 % CI [{lo:+.1f}, {hi:+.1f}] (paired over "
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


def planned_checkpoints(cfg, ckdir):
    """{path: its row's file name (None: any EMPlan checkpoint, for --diagnose)} of every existing checkpoint this
    evaluation will read."""
    if cfg.diagnose:
        asked = {Path(p): None for p in cfg.diagnose_ckpts}
        default = {ckdir / n: n for n in ("pretrain.pt", "finetune.pt")}
        return {p: n for p, n in (asked or default).items() if p.is_file()}
    names = [how for *_, how, _ in METHODS if how.endswith(".pt")]
    if cfg.ablations and cfg.source != "real":                               # --source real has no ablation tables
        names += [fname for spec in ABLATIONS.values() for _, fname, _ in spec["rows"]]
    paths = {ckdir / n: n for n in names}                                    # figures and curves read these too
    for n in names:
        paths.update({p: n for p in seed_paths(ckdir, n, cfg.seeds)})
    return {p: n for p, n in paths.items() if p.is_file()}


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
            store.check_replaceable(target)
        return conf
    meta = data.read_meta(root)
    kind = (meta.get("source") or {}).get("kind", "synthetic")
    if kind != cfg.source:
        raise data.CacheError(f"{root} holds a {kind} cache, not a {cfg.source} one; nothing was evaluated: pass "
                              f"--source {kind}")
    return meta["config"]


def check_checkpoint(path, fname, source, conf, root):
    """One checkpoint against its row: the stage and variant its file name says, the recipe and fields of the row
    (tables.mismatch: labels follow content, not file names), its model config, and the inputs the cache holds."""
    ck = read_checkpoint(path)
    c, (stage, variant) = ck["config"], role(fname) if fname else (None, "emplan")
    got = c.get("variant") or c["model"]["variant"]                          # Stage II configs have no --variant
    if got != variant or (stage and ck.get("stage") != stage):
        takes = f"a {stage} checkpoint" if stage else "a checkpoint"
        raise SystemExit(f"{path} is a {ck.get('stage')} checkpoint of variant {got}, but its row takes {takes} of "
                         f"variant {variant}; nothing was evaluated: move it away or pass --ckpt_dir")
    if fname and (why := mismatch(c, fname)):
        raise SystemExit(f"{path} holds {why}; nothing was evaluated: move it away (or pass --ckpt_dir)")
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
    for path, fname in planned_checkpoints(cfg, ckdir).items():
        check_checkpoint(path, fname, cfg.source, conf, root)


# ----------------------------------------------------------------------------- the split every table reads

class Bench:
    """The split every table is scored on (scenes, their dataset and metric caches), where the tables go, and the
    checkpoints scored so far: a checkpoint plans and is scored once, whichever tables read it."""

    def __init__(self, cfg, root, out, device):
        self.cfg, self.root, self.out, self.device = cfg, root, out, device
        store.reading(root)                                                   # no build replaces it meanwhile
        self.scenes = data.load_scenes(root, cfg.split)
        self.dataset = data.SceneDataset(root, cfg.split)
        self.caches, self.tokens = [s.metric_cache for s in self.scenes], [s.token for s in self.scenes]
        self.invalid_log = io.StringIO()  # method, token, reason of every scene with valid=False (written at the end)
        self.memo = {}                    # checkpoint path -> (summary, per-scene scores, plans, net)
        self.claims = []                  # every paper claim measured, for figures/claims.png (see comparisons)

    def checkpoint(self, path, csv_name):
        """Plan with a checkpoint over the split, score with scorer.py, write its CSV -> (summary, per-scene
        scores (n,), plans (n, 8, 3), net)."""
        if path not in self.memo:
            net, _ = load_checkpoint(path, self.device)
            plans = predict(net, self.dataset, self.device, desc=f"planning {csv_name}")["plan"]   # (n, 8, 3)
            res = self.score(csv_name, plans)
            self.memo[path] = (summarise(res), np.array([float(r.score[0]) for r in res]), plans, net)
        return self.memo[path]

    def score(self, csv_name, plans, failed=None):
        """One plan per scene scored, its CSV written, its invalid scenes logged -> per-scene PDMResults."""
        res = score_many(self.caches, plans[:, None], self.cfg.workers, desc=f"scoring {csv_name}", robust=True)
        report_invalid(csv_name, self.tokens, plans, res, failed or {}, self.invalid_log)
        scorer.write_csv(self.out / "csv" / f"{csv_name}.csv", self.tokens, res)
        return res

    def unavailable(self, name, fname, flags, paths):
        """Why a trained row cannot be read here, as the note under its table (its command), or None."""
        cfg, seeded = self.cfg, bool(self.cfg.seeds)
        lacking = [p for p in paths if not p.is_file()]
        seed, path = next(((s, p) for s, p in zip(cfg.seeds or [None], paths) if not p.is_file()),
                          ((cfg.seeds or [None])[0], paths[0]))
        cmd = " ".join(train_command(fname, flags, path.parent, seed))
        if lacking:
            return f"missing {name}: {', '.join(map(str, lacking))} (train with `{cmd}`" + \
                   (", and so for each seed; or every missing row: `python evaluate.py --seeds " +
                    " ".join(map(str, cfg.seeds)) + " --ablations --train_missing`)" if seeded else ")")
        if short := unfinished(paths):
            return f"missing {name}: {'; '.join(short)}"
        mc = read_checkpoint(paths[0])["config"]["model"]
        if cfg.source == "real" and mc["input_mode"] == "camera" and mc["variant"] != "ego_mlp":
            bev = (f"python finetune.py --init checkpoints/real/pretrain.pt --out checkpoints/real/{fname}"
                   if "finetune" in fname else
                   f"{cmd.split(' --out ')[0]} --model.input_mode bev --out checkpoints/real/{fname}")
            return f"missing {name}: {paths[0]} has camera input (none in the real logs; train with `{bev}`; then " \
                   "--ckpt_dir checkpoints/real)"
        if cfg.source == "real" and mc.get("past_frame"):
            return f"missing {name}: {paths[0]} reads the frame 0.5 s earlier (the real-log readers keep the " \
                   "current frame only)"
        if past_root := past_frame_root(paths[0], self.dataset):
            return f"not read {name}: {paths[0]} reads the frame 0.5 s earlier, which {self.root} lacks (read it " \
                   f"with `python evaluate.py --data_root {past_root}`)"
        return None


# ----------------------------------------------------------------------------- the tables

def table1(b, ckdir, anchors):
    """Table I: every method on the same split; with --seeds, each trained row over its seeds. Writes
    <out>/table1.md; returns its text and {name: (Input, Supervision, Anchor, how, paths, per-scene scores (seeds,
    n), plans, PDMResults or None, latency or None, the row's cells)} of the rows it holds."""
    cfg, rows, notes, n_invalid = b.cfg, {}, [], {}
    for name, inp, sup, anc, how, flags in METHODS:
        t0 = time.time()
        if how == "nearest_anchor" and anchors is None:
            notes.append(f"missing {name}: no anchors (no EMPlan checkpoint, no anchors_256.npy; train with "
                         "`python pretrain.py`)")
            continue
        if flags is None:                                                      # a rule: one deterministic plan
            plans, failed = rule_plans(how, b.scenes, anchors)
            res = b.score(slug(name), plans, failed)
            summ, scores, paths, lat = [summarise(res)], np.array([[float(r.score[0]) for r in res]]), [], None
        else:
            paths = seed_paths(ckdir, how, cfg.seeds)
            if why := b.unavailable(name, how, flags, paths):
                notes.append(why)
                continue
            got = [b.checkpoint(p, slug(name) + (f"_seed{s}" if cfg.seeds else "")) for p, s in
                   zip(paths, cfg.seeds or [0])]
            summ, scores, plans, res = [g[0] for g in got], np.stack([g[1] for g in got]), got[0][2], None
            lat = latency_ms(got[0][3], b.dataset, b.device, cfg.latency_repeats)
            if not cfg.seeds and inp == "C":
                inp = {"camera": "C", "bev": "BEV GT"}.get(got[0][3].cfg.input_mode, inp)
        n_invalid[name] = sum(s["n_invalid"] for s in summ)
        cells = [name, inp, sup, anc] + [fmt([s[c] for s in summ]) for c in COLS]
        rows[name] = (inp, sup, anc, how, paths, scores, plans, res, lat, cells)
        print(f"  {name:20s} PDMS {cells[-1]:>12s}  ({time.time() - t0:.1f} s)")
    header = ["Method", "Input", "Supervision", "Anchor"] + [c + " ↑" for c in COLS]
    head = [f"Split {cfg.split} of {b.root}: {len(b.scenes)} scenes; NAVSIM v1.1 PDM score (scorer.py), in percent."]
    if cfg.seeds:
        head.append(f"Trained rows: mean ± std over seeds {list(cfg.seeds)}.")
    head += [f"{name}: {k} invalid scene(s) (valid=False, left out of the averages; reasons in "
             f"{b.out / 'invalid_scenes.tsv'})" for name, k in n_invalid.items() if k]
    scores = {name: r[5] for name, r in rows.items()}
    notes = head + notes + per_seed(scores) + comparisons(scores, TABLE1_PAIRS, claims=b.claims, table="Table I")
    if cfg.source == "real":
        notes += real_log_notes(b.scenes, rows["Human"][7], {name: s[0] for name, s in scores.items()})
    title = "Table I layout on the real logs (AV2 + nuScenes)" if cfg.source == "real" else "Table I (our benchmark)"
    text = f"{title}\n\n{markdown(header, [r[9] for r in rows.values()])}\n\n" + "\n".join(notes) + "\n"
    write_text(b.out / "table1.md", text)
    return text, rows


def table2(b, rows):
    """Table II: PDMS and latency of the anchor-based planners (EMPlan of both recipes, the Hydra-MDP-like dense
    scorer), batch 1 on this machine. Writes <out>/table2.md; returns its text ("" without those rows)."""
    cells = [[n, rows[n][9][-1], f"{rows[n][8]:.1f} ms"] for n in ("Hydra-MDP-like", PAPER, OURS) if n in rows]
    if not cells:
        return ""
    text = (f"Table II (efficiency; batch 1, median of {b.cfg.latency_repeats}, {b.device.type}, "
            f"{torch.get_num_threads()} threads)\n\n" + markdown(["Method", "PDMS ↑", "Latency ↓"], cells) + "\n")
    if "Hydra-MDP-like" in rows and PAPER in rows:                     # the paper: 104.7 / 21.4 ms on an RTX A6000
        text += (f"\nHydra-MDP-like / {PAPER}: {rows['Hydra-MDP-like'][8] / rows[PAPER][8]:.1f} x the latency "
                 "(paper: 104.7 / 21.4 ms = 4.9 x, on a GPU)\n")
    write_text(b.out / "table2.md", text)
    return text


def ablation_table(b, ckdir, tab, spec):
    """One ablation table (IV, V, VI, D, E) over --seeds: its rows, the paired differences of its pairs, what is
    missing. An optional table none of whose own rows is trained is one line."""
    cfg, rows, notes, scores = b.cfg, [], [], {}
    own = [f for _, f, _ in spec["rows"] if f not in TABLE1_FILES]            # the table's own checkpoints
    if spec.get("optional") and not any(p.is_file() for f in own for p in seed_paths(ckdir, f, cfg.seeds)):
        return f"{spec['name']} {spec['title']}: none trained (their commands: docs/experiments.md)"
    for label, fname, flags in spec["rows"]:
        paths = seed_paths(ckdir, fname, cfg.seeds)
        if why := b.unavailable(label, fname, flags, paths):
            notes.append(why)
            continue
        got = [b.checkpoint(p, Path(fname).stem + (f"_seed{s}" if cfg.seeds else "")) for p, s in
               zip(paths, cfg.seeds or [0])]
        scores[label] = np.stack([g[1] for g in got])                         # (seeds, scenes)
        extra = []
        if tab == "V":
            net = got[0][3]
            extra = [f"{latency_ms(net, b.dataset, b.device, cfg.latency_repeats):.1f} ms",
                     f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f} M"]
        rows.append([label] + [fmt([g[0][c] for g in got]) for c in COLS] + extra)
        if spec.get("no_offsets") == fname:                                  # the offset's own effect, in one model
            res = [score_many(b.caches, plan_without_offsets(g[3], b.dataset, b.device)[:, None], cfg.workers,
                              robust=True) for g in got]
            label = f"{label}; offsets removed at test"
            scores[label] = np.stack([[float(r.score[0]) for r in rs] for rs in res])
            rows.append([label] + [fmt([summarise(rs)[c] for rs in res]) for c in COLS] + extra)
    head = ["Setting"] + [c + " ↑" for c in COLS] + (["Latency ↓", "Param."] if tab == "V" else [])
    return (f"{spec.get('name', 'Table ' + tab)}: {spec['title']}\n\n" + markdown(head, rows) + "\n\n"
            + "\n".join(per_seed(scores) + comparisons(scores, spec["pairs"], claims=b.claims,
                                                        table=spec.get("name", "Table " + tab)) + notes))


def draw_figures(b, ckdir, rows):
    """Fig. 3 (chosen trajectories) and Fig. 5 (candidates by reward) on the most challenging scenes (lowest
    TransFuser-like, else EMPlan w/o FT, score; one per scenario family), and both stages' training curves, of the
    first seed's EMPlan (paper recipe); and every paper claim the tables measured (claims.png)."""
    cfg, scenes, fig = b.cfg, b.scenes, b.out / "figures"
    own = ckdir / f"seed{cfg.seeds[0]}" if cfg.seeds else ckdir
    emplan = own / "finetune.pt" if (own / "finetune.pt").is_file() else own / "pretrain.pt"
    hist = {n: read_checkpoint(own / n)["history"] for n in ("pretrain.pt", "finetune.pt") if (own / n).is_file()}
    figures.curves(fig / "training_curves.png", hist.get("pretrain.pt"), hist.get("finetune.pt"))
    if b.claims:
        figures.claims(fig / "claims.png", b.claims)
    ref = next((n for n in ("TransFuser-like", "EMPlan w/o FT (paper recipe)", PAPER) if n in rows), None)
    if not emplan.is_file() or ref is None:
        return
    order = np.lexsort((np.arange(len(scenes)), rows[ref][5][0]))
    picks, fams = [], set()
    for i in order:
        if scenes[i].family not in fams:
            picks.append(int(i))
            fams.add(scenes[i].family)
        if len(picks) == cfg.n_scenes:
            break
    picks += [int(i) for i in order if int(i) not in picks][: cfg.n_scenes - len(picks)]
    net, _ = load_checkpoint(emplan, b.device)
    pred = predict(net, torch.utils.data.Subset(b.dataset, picks), b.device, keys=("plan", "V_hat", "R"))
    V_hat = np.zeros((len(scenes),) + pred["V_hat"].shape[1:], np.float32)
    R = np.full((len(scenes), pred["R"].shape[1]), np.nan, np.float32)
    V_hat[picks], R[picks] = pred["V_hat"], pred["R"]
    res = score_many([b.caches[i] for i in picks], pred["V_hat"], cfg.workers)
    unsafe = np.zeros(R.shape, bool)
    unsafe[picks] = np.stack([(r.no_at_fault_collisions == 0) | (r.drivable_area_compliance == 0) | ~r.valid
                              for r in res])
    plans = {name: r[6] for name, r in rows.items()}
    figures.qualitative(fig / "fig3_qualitative.png", scenes, picks, plans, {n: r[5][0] for n, r in rows.items()},
                        V_hat)
    figures.rewards(fig / "fig5_rewards.png", scenes, picks, V_hat, R, unsafe)


def diagnose(b, ckdir, t_start):
    """--diagnose: analysis/diagnosis.py on the EMPlan checkpoints (default: pretrain.pt and finetune.pt)."""
    cfg = b.cfg
    paths = [Path(p) for p in cfg.diagnose_ckpts] or [ckdir / n for n in ("pretrain.pt", "finetune.pt")
                                                       if (ckdir / n).is_file()]
    if not paths:
        raise SystemExit(f"--diagnose: no EMPlan checkpoint in {ckdir} (pass --diagnose_ckpts)")
    for p in paths:
        if past_root := past_frame_root(p, b.dataset):
            raise SystemExit(f"--diagnose: {p} reads the frame 0.5 s earlier, which {b.root} lacks; nothing was "
                             f"diagnosed: pass --data_root {past_root}")
    from analysis import diagnosis
    diagnosis.diagnose_checkpoints(paths, b.root, cfg.split, b.scenes, b.dataset, b.device, cfg.workers, b.out)
    print(f"evaluate.py --diagnose: {time.time() - t_start:.0f} s")


# ----------------------------------------------------------------------------- main

def data_root(cfg, ckdir):
    """The dataset to evaluate on: --data_root, else the one the EMPlan checkpoints were trained on, else the
    default cache; with --source real, the real logs as a cache beside it (their BEV size, its anchors)."""
    root = cfg.data_root
    seeded = [p for n in ("finetune.pt", "pretrain.pt") for p in seed_paths(ckdir, n, cfg.seeds)[:1]]
    for path in [Path(p) for p in cfg.diagnose_ckpts] + [ckdir / "finetune.pt", ckdir / "pretrain.pt"] + seeded:
        if not root and path.is_file():
            root = read_checkpoint(path)["config"]["data"]["root"]
    return root or data.DataConfig().root


def real_cache(cfg, root):
    """--source real: the real logs of --source_root converted into a cache beside the planners' data."""
    from real import logs
    dcfg = from_dict(data.DataConfig, data.read_meta(root)["config"]) if data.is_cache(root) else data.DataConfig()
    try:
        return logs.build_cache("real", cfg.source_root, dataclasses.replace(
            dcfg, root=str(Path(dcfg.root).parent / "real"), image_hw=None), anchors_root=dcfg.root)
    except (FileNotFoundError, RuntimeError, logs.LogFormatError) as e:
        raise SystemExit(f"--source real: {e}") from None


def main(argv=None):
    cfg = parse_config(Config, argv, __doc__, outputs=("out_dir", "export"))
    try:
        evaluate(cfg)
    finally:
        store.release_locks()                     # the cache read, the outputs held


def evaluate(cfg):
    if cfg.export:  # the NAVSIM agent's checkpoint, and nothing else
        from real import export
        print("exported {} -> {} (real.navsim_bridge.EMPlanAgent)".format(*export.export_agent(cfg.ckpt_dir,
                                                                                                cfg.export)))
        return
    t_start, device = time.time(), pick_device(cfg.device)
    ckdir, out = Path(cfg.ckpt_dir), Path(cfg.out_dir)
    if cfg.train_missing:
        if cfg.source != "synthetic" or cfg.diagnose:
            raise SystemExit("--train_missing trains the synthetic benchmark's tables; run it without --source / "
                             "--diagnose")
        from analysis import experiments
        failed = experiments.train_missing(planned_runs(ckdir, cfg.seeds, cfg.ablations), ckdir)
        print(f"--train_missing: {len(failed)} run(s) failed: {', '.join(failed)} (their logs: {ckdir / 'logs'})"
              if failed else "--train_missing: every run is done; the tables follow")
    if cfg.source == "real":  # never overwrite the synthetic tables; the bev checkpoints of checkpoints/real by default
        out = out / "real" if cfg.out_dir == Config().out_dir else out
        if cfg.ckpt_dir == Config().ckpt_dir and Path("checkpoints/real").is_dir():
            ckdir = Path("checkpoints/real")
    check_writable(out / "csv", out / "figures", *([out / "csv_v2"] if cfg.metric != "pdms" else []))
    torch.manual_seed(0)

    # before any work: every input checked, and every output where only files this project wrote are replaced
    root = data_root(cfg, ckdir)
    check_inputs(cfg, ckdir, root)
    metric = (data.read_meta(root).get("config") or {}).get("metric", "v1.1") if cfg.source != "real" else "v1.1"
    if cfg.diagnose and metric != "v1.1":    # the diagnosis reads the cache's S*_sim as the v1.1 truth of the anchors
        raise SystemExit(f"--diagnose: {root} was built with --data.metric {metric}, and the diagnosis compares the "
                         "heads with NAVSIM v1.1 scores; nothing was diagnosed: pass a v1.1 cache as --data_root")
    check_outputs({"--out_dir": out}, {"--ckpt_dir": ckdir, "--data_root": root,
                                       **({"--source_root": cfg.source_root} if cfg.source == "real" else {}),
                                       **{f"--diagnose_ckpts {p}": p for p in cfg.diagnose_ckpts}})
    check_results(out)                                              # only files this project wrote are replaced
    try:
        if cfg.source == "real":
            root = real_cache(cfg, root)
            cfg.figures, cfg.ablations = False, False
        b = Bench(cfg, root, out, device)
    except data.CacheError as e:
        raise SystemExit(f"{e} (or pass --data_root)") from None
    for d in (out / "csv", out / "figures"):                                 # only now: a failed start makes none
        d.mkdir(parents=True, exist_ok=True)
    print(f"evaluating on {root} / {cfg.split}: {len(b.scenes)} scenes; device {device}")
    if cfg.diagnose:
        return diagnose(b, ckdir, t_start)

    emplan = next((p for p in seed_paths(ckdir, "pretrain.pt", cfg.seeds)[:1] if p.is_file()), None)
    try:                                                                       # EMPlan's anchors, else the cache's
        anchors = read_checkpoint(emplan)["anchors"].numpy() if emplan else data.load_anchors(root, 256)
    except data.CacheError:
        anchors = None
    text, rows = table1(b, ckdir, anchors)
    if cfg.metric != "epdms":
        print("\n" + text)
    if cfg.metric != "pdms":                                                  # Table I in NAVSIM v2's EPDMS
        present = {name: r[:5] for name, r in rows.items()}
        print("\n" + epdms_table(cfg, out, root, b.scenes, present, b.memo, anchors, device, b.invalid_log))
    if cfg.source == "real" and cfg.show:
        bad = figures.human_failures(out / "show", b.scenes, rows["Human"][7], cfg.show)
        print(f"human NC or DAC failures ({len(bad)}): {', '.join(b.scenes[i].token for i in bad)}; PNGs of the first "
              f"{min(cfg.show, len(bad))} in {out / 'show'}")
    print(table2(b, rows))
    if cfg.ablations:                                                         # Tables IV, V, VI, D (and E)
        text = "\n\n".join(ablation_table(b, ckdir, tab, spec) for tab, spec in ABLATIONS.items()) + "\n"
        write_text(out / "ablations.md", text)
        print(text)
    if cfg.figures:
        draw_figures(b, ckdir, rows)
        print(f"figures in {out / 'figures'}")
    write_text(out / "invalid_scenes.tsv", b.invalid_log.getvalue())
    print(f"evaluate.py: {time.time() - t_start:.0f} s")


if __name__ == "__main__":
    main()
