"""Why the planner picks what it picks: the diagnosis of EMPlan checkpoints on one split.

    python evaluate.py --diagnose                                    # pretrain.pt and finetune.pt of checkpoints/
    python evaluate.py --diagnose --diagnose_ckpts checkpoints/seed1/finetune.pt --split val

For each checkpoint, with every candidate scored by scorer.py: the mean PDMS of the candidate each selection rule
picks (the oracle, the WTA winner, argmax S_im, the model's S_im with the true sub-scores, the model's R; on the raw
anchors and on the refined candidates), which head limits the choice (each head swapped for the truth, and the
reverse), NC and TTC against what the state at t = 0 shows, the within-scene AUC and calibration of every sub-score
head, and the offset statistics; once per split, the t = 0 ceiling of the NC / TTC heads' AUC (the scorer on the
true objects frozen at t = 0 or moved at constant velocity). evaluate.py parses the command line and opens the data;
this file holds the measurements.
"""
import time

import numpy as np
import torch
import torch.nn.functional as F

import data
import model as model_lib
import scorer
from pdm import closed
from common import load_checkpoint, markdown, predict, score_many, write_text


# PDMS of NAVSIM v1.1 from the sub-scores (paper Sec. IV-A): NC * DAC * (5 EP + 5 TTC + 2 C) / 12
def pdms(S):
    """S (..., 5) NC, DAC, EP, TTC, C -> (...)."""
    return S[..., 0] * S[..., 1] * (5 * S[..., 2] + 5 * S[..., 3] + 2 * S[..., 4]) / 12


def concordance(pred, target, mask=None):
    """Within-scene AUC (Harrell's C): over the pairs (i, j) of candidates of one scene with target_i > target_j, the
    share with pred_i > pred_j (ties count 1/2); equal to the ROC AUC for 0/1 targets, and defined for NC's three
    levels and the continuous EP. pred, target, mask (n, K) -> (mean over scenes that have such pairs, their count)."""
    per_scene = []
    for i in range(len(pred)):
        m = slice(None) if mask is None else mask[i]
        p, t = pred[i][m], target[i][m]
        above = t[:, None] > t[None, :]                                       # (k, k) pairs with a real order
        if above.any():
            dp = p[:, None] - p[None, :]
            per_scene.append(((dp > 0) + 0.5 * (dp == 0))[above].mean())
    return (float(np.mean(per_scene)) if per_scene else float("nan")), len(per_scene)


def calibration(prob, target, bins=10):
    """Reliability table of one sigmoid head: per bin of predicted probability, (mean predicted, mean target, count),
    and the expected calibration error sum_b n_b / n |mean predicted - mean target|."""
    edges = np.linspace(0, 1, bins + 1)
    b = np.clip(np.digitize(prob, edges) - 1, 0, bins - 1)
    rows = [(prob[b == k].mean(), target[b == k].mean(), int((b == k).sum())) if (b == k).any() else
            (float("nan"), float("nan"), 0) for k in range(bins)]
    ece = sum(n * abs(p - t) for p, t, n in rows if n) / max(len(prob), 1)
    return rows, float(ece)


def diagnose(net, dataset, scenes, expert, S_raw, device, workers, eps):
    """Why an EMPlan checkpoint picks what it picks, on one split. S_raw (n, N, 5): the evaluator's sub-scores of the
    raw anchors. Scores the model's refined candidates with scorer.py, then returns {section: rows}:
    - selection: the mean PDMS (%) of the candidate that each rule picks, on the raw anchors and on the refined
      candidates (oracle, the WTA winner = the anchor nearest the expert, argmax S_im, the model's S_im with the true
      sub-scores, the model's R);
    - swaps: the PDMS of the model's choice with one head replaced by the truth (and the reverse): which head limits;
    - forecast: the same choice with DAC, EP and C true and NC and TTC from the heads, from the scorer on the true
      objects frozen at t = 0 or moved at constant velocity, or true: are the NC / TTC heads below what t = 0 shows;
    - heads: within-scene AUC of each predicted sub-score against the true one of the same candidates (EP on the
      candidates with NC and DAC > 0.5, as Mask_EP), and the expected calibration error;
    - calibration: the reliability table of each head on the candidates it scores;
    - dac_extent: the DAC head on the candidates within the model's BEV and on those reaching past it;
    - offsets: winner ADE raw -> refined, min-ADE over the vocabulary, how often the chosen anchor is the winner."""
    out = predict(net, dataset, device, keys=("V_hat", "R", "S_im_logits", "S_sim_logits"), desc="planning")
    V_hat, R, S_im, S_sim = out["V_hat"], out["R"], out["S_im_logits"], out["S_sim_logits"]
    V = net.V.detach().cpu().numpy()                                           # (N, 8, 3)
    S_ref = np.nan_to_num(np.stack([r.subscores() for r in score_many([s.metric_cache for s in scenes], V_hat,
                                                                        workers, "scoring refined candidates")]))
    n, N = R.shape
    rows = np.arange(n)

    def ade(trajs):                                                            # (n, N): mean xy distance to the expert
        return np.linalg.norm(trajs[..., :2] - expert[:, None, :, :2], axis=-1).mean(-1)

    d_raw, d_ref = ade(np.broadcast_to(V, (n, N, 8, 3))), ade(V_hat)
    winner, chosen = d_raw.argmin(1), R.argmax(1)
    log_im = torch.from_numpy(S_im).log_softmax(-1)

    def with_true(S):                                                          # the model's S_im + true sub-scores
        R_true = model_lib.reward_R(log_im, model_lib.clip_log(torch.from_numpy(S), eps), net.cfg.w)
        return R_true.argmax(-1).numpy()

    selection = []
    for name, S in (("raw anchors", S_raw), ("refined candidates", S_ref)):
        P = 100 * pdms(S)                                                      # (n, N)
        picks = [("oracle: the best candidate", P.max(1).mean()),
                 ("the WTA winner (anchor nearest the expert)", P[rows, winner].mean()),
                 ("argmax S_im (imitation only)", P[rows, S_im.argmax(1)].mean()),
                 ("the model's S_im + the true sub-scores", P[rows, with_true(S)].mean()),
                 ("the model's R (EMPlan's choice)", P[rows, chosen].mean())]
        selection += [(name, rule, f"{v:.1f}") for rule, v in picks]
    # which head limits the choice: the model's R with one head's prediction replaced by the truth, and the true
    # sub-scores with one head's truth replaced by the prediction (refined candidates)
    P, log_pred = 100 * pdms(S_ref), F.logsigmoid(torch.from_numpy(S_sim))       # (n, N), (n, N, 5)
    log_true = model_lib.clip_log(torch.from_numpy(S_ref), eps)                 # float64, as with_true's

    def pdms_of_choice(log_S):
        return P[rows, model_lib.reward_R(log_im, log_S, net.cfg.w).argmax(-1).numpy()].mean()

    def ep_defined(S):                                                         # Mask_EP: NC, DAC > 0.5; (n, N)
        return (S[..., 0] > 0.5) & (S[..., 1] > 0.5)

    swaps = []
    safe = torch.from_numpy(ep_defined(S_ref))                                 # where EP is defined
    for m, metric in enumerate(scorer.METRICS):
        one_true, one_pred = log_pred.clone(), log_true.clone()
        # the true EP of an unsafe candidate is 0 by NAVSIM's masking: swapping it in would leak NC / DAC, so EP is
        # swapped only where its head is trained (NC, DAC > 0.5)
        where = safe if metric == "EP" else torch.ones_like(safe)
        one_true[..., m] = torch.where(where, log_true[..., m], log_pred[..., m])
        one_pred[..., m] = torch.where(where, log_pred[..., m], log_true[..., m])
        swaps.append((metric, f"{pdms_of_choice(one_true):.1f}", f"{pdms_of_choice(one_pred):.1f}"))
    # the NC / TTC heads against what the state at t = 0 can tell them: the other heads true, and NC and TTC from the
    # heads, from the scorer on the true objects frozen at t = 0 or moved at constant velocity, or true
    t0 = [("the model's NC and TTC heads", log_pred)]
    for name, moving in (("the objects frozen at t = 0 (one frame, perfect perception)", False),
                         ("the objects at their true constant velocity", True)):
        S_f = np.nan_to_num(np.stack([r.subscores() for r in score_many(
            [closed.forecast_cache(s.metric_cache, moving) for s in scenes], V_hat, workers, f"refined, {name}")]))
        t0.append((name, model_lib.clip_log(torch.from_numpy(S_f), eps)))
    t0.append(("the true NC and TTC", log_true))
    forecast = []
    for name, log_S in t0:
        mixed = log_true.clone()
        mixed[..., [0, 3]] = log_S[..., [0, 3]].to(mixed.dtype)
        forecast.append((name, f"{pdms_of_choice(mixed):.1f}"))
    heads, calib = [], []
    prob = 1 / (1 + np.exp(-S_sim))                                            # (n, N, 5)
    for m, metric in enumerate(scorer.METRICS):
        row = [metric]
        for S in (S_raw, S_ref):
            mask = ep_defined(S) if metric == "EP" else None
            auc, k = concordance(S_sim[..., m], S[..., m], mask)
            row.append(f"{auc:.3f} ({k})")
        keep = ep_defined(S_ref).ravel() if metric == "EP" else slice(None)
        table, ece = calibration(prob[..., m].ravel()[keep], S_ref[..., m].ravel()[keep])
        heads.append(row + [f"{ece:.3f}"])
        calib.append([metric] + [f"{t:.2f} ({c})" if c else "-" for _, t, c in table])
    # the DAC head where the model's BEV ends: candidates whose ego box reaches past the BEV's forward or side edge
    # (behind the rear axle is not counted) against those that stay within it
    cfg = net.cfg
    pts = model_lib.box_points(torch.from_numpy(V_hat)).numpy()                 # (n, N, T, 5, 2)
    ahead, aside = cfg.bev_hw[0] * cfg.bev_res, cfg.bev_hw[1] * cfg.bev_res / 2
    beyond = ((pts[..., 0] >= ahead) | (np.abs(pts[..., 1]) >= aside)).any((-1, -2))   # (n, N)
    fails = S_ref[rows, chosen, 1] == 0                                        # (n,) EMPlan's pick leaves the road
    dac_extent = []
    for name, where in ((f"within the BEV ({ahead:g} m ahead, {aside:g} m aside)", ~beyond),
                        ("reaching past it", beyond)):
        auc, k = concordance(S_sim[..., 1], S_ref[..., 1], where)
        dac_extent.append((name, f"{100 * where.mean():.1f}", f"{100 * (S_ref[..., 1][where] == 0).mean():.1f}",
                           f"{auc:.3f} ({k})", f"{int((fails & where[rows, chosen]).sum())}"))
    offsets = [("winner ADE to the expert, raw anchor -> refined (m)", f"{d_raw[rows, winner].mean():.3f} -> "
                                                                         f"{d_ref[rows, winner].mean():.3f}"),
               ("min-ADE over the vocabulary, raw -> refined (m)", f"{d_raw.min(1).mean():.3f} -> "
                                                                    f"{d_ref.min(1).mean():.3f}"),
               ("chosen candidate is the WTA winner (% of scenes)", f"{100 * (chosen == winner).mean():.1f}"),
               ("mean offset of the chosen candidate (m)",
                f"{np.linalg.norm((V_hat[rows, chosen] - V[chosen])[..., :2], axis=-1).mean():.3f}"),
               ("mean offset over all candidates (m)",
                f"{np.linalg.norm((V_hat - V[None])[..., :2], axis=-1).mean():.3f}")]
    return dict(selection=selection, swaps=swaps, forecast=forecast, heads=heads, calibration=calib,
                dac_extent=dac_extent, offsets=offsets)


def forecast_ceiling(scenes, anchors, S_raw, workers):
    """What the scene's state at t = 0 can tell the NC and TTC heads: the within-scene AUC, against the true
    sub-scores S_raw (n, N, 5) of the anchors, of the same scorer on the true objects frozen where they are at t = 0
    (all a single frame shows, seen perfectly) and moved at their true constant velocity (a perfect two-frame view)."""
    trajs = np.broadcast_to(anchors, (len(scenes),) + anchors.shape)
    S = {k: np.stack([r.subscores() for r in score_many(caches, trajs, workers, f"anchors, {k} objects")])
         for k, caches in (("frozen", [closed.forecast_cache(s.metric_cache, moving=False) for s in scenes]),
                           ("constant-velocity", [closed.forecast_cache(s.metric_cache) for s in scenes]))}
    rows = [[k] + [f"{concordance(S[k][..., m], S_raw[..., m])[0]:.3f}" for m in (0, 3)]
            for k in ("frozen", "constant-velocity")]
    return ("What the state at t = 0 can tell the NC and TTC heads: within-scene AUC against the true sub-scores of "
            "the anchors, of the same scorer on the true objects frozen at t = 0 (one frame, perfect perception) "
            "or moved at their true constant velocity (discrete predictions: ties count 1/2)\n\n"
            + markdown(["objects", "NC", "TTC"], rows))


def diagnosis_text(name, d):
    bins = [f"{k / 10:.1f}-{(k + 1) / 10:.1f}" for k in range(10)]
    return "\n\n".join([
        f"### {name}",
        "Selection: mean PDMS (%) of the candidate each rule picks\n\n" + markdown(["candidates", "rule", "PDMS"],
                                                                                    d["selection"]),
        "Which head limits the choice: PDMS (%) of the model's R on the refined candidates with one head's "
        "prediction replaced by the true sub-score (EP: on the candidates with NC, DAC > 0.5, where it is defined; "
        "elsewhere its true 0 would leak NC / DAC), and of the true sub-scores with only that head predicted\n\n"
        + markdown(["head", "this head true, the others predicted", "this head predicted, the others true"],
                   d["swaps"]),
        "NC and TTC against what t = 0 shows: PDMS (%) of the model's R on the refined candidates with DAC, EP and C "
        "true, and NC and TTC from\n\n" + markdown(["NC and TTC from", "PDMS"], d["forecast"]),
        "Sub-score heads: within-scene AUC against the true sub-scores of the raw anchors and of the refined "
        "candidates (scenes with ordered pairs in brackets; EP on NC, DAC > 0.5, as its loss), and the expected "
        "calibration error against the refined candidates\n\n"
        + markdown(["head", "AUC (raw)", "AUC (refined)", "ECE"], d["heads"]),
        "Reliability: mean true sub-score (count) of the refined candidates per bin of predicted probability\n\n"
        + markdown(["head"] + bins, d["calibration"]),
        "The DAC head where the BEV ends: refined candidates within the model's BEV and reaching past it (% of all "
        "candidates, % of them off the road, within-scene AUC among them, and how many of the model's picks fail "
        "DAC there)\n\n" + markdown(["candidates", "share (%)", "DAC = 0 (%)", "DAC AUC", "picks with DAC = 0"],
                                     d["dac_extent"]),
        "Offsets\n\n" + markdown(["statistic", "value"], d["offsets"])])


def diagnose_checkpoints(paths, root, split, scenes, dataset, device, workers, out):
    """Every EMPlan checkpoint of paths on the split of root (scenes, dataset: its loaded scenes and SceneDataset);
    printed and written to <out>/diagnosis.md."""
    parts = [f"Diagnosis on {root} / {split}: {len(scenes)} scenes; PDMS and sub-scores from scorer.py"]
    for path in paths:
        t0 = time.time()
        net, ck = load_checkpoint(path, device)
        if net.cfg.variant != "emplan":
            raise SystemExit(f"--diagnose: {path} is a {net.cfg.variant!r} model; only EMPlan checkpoints have heads")
        N, V = net.cfg.n_anchors, net.V.detach().cpu().numpy()
        try:                                                                   # the cache's S*_sim, if they fit
            S_raw = data.load_targets(root, split, N)
            same = np.array_equal(data.load_anchors(root, N), V)
        except data.CacheError:
            same = False
        if not same:                                                           # another vocabulary: score it here
            S_raw = np.nan_to_num(np.stack([r.subscores() for r in score_many(
                [s.metric_cache for s in scenes], np.broadcast_to(V, (len(scenes),) + V.shape), workers,
                "scoring the anchors")]))
        if len(parts) == 1:                                                    # once: the scenes' own ceiling
            parts.append(forecast_ceiling(scenes, V, S_raw, workers))
        eps = ck["config"].get("loss", {}).get("eps", 1e-3)
        d = diagnose(net, dataset, scenes, dataset.expert, S_raw, device, workers, eps)
        parts.append(diagnosis_text(f"{path} ({ck.get('stage')}, N = {N}; {time.time() - t0:.0f} s)", d))
    text = "\n\n".join(parts) + "\n"
    write_text(out / "diagnosis.md", text)
    print(text)
