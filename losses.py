"""Every objective of EMPlan (paper Sec. III-B Stage I, Sec. III-C Stage II), one function per equation.

    python -m pytest -q tests/test_losses.py

Stage I   L_total = lambda_map L_map + lambda_traj L_traj + lambda_im L_im + lambda_sim L_sim      (Eq. 4-5)
Stage II  L_finetune = lambda_kto L_KTO + lambda_sup L_sup                                        (Eq. 6-10)

Distances: d(a, b) = mean over the 8 poses of the xy Euclidean distance in metres (heading left out: radians and
metres do not mix). It picks the WTA winner (on the raw anchors), builds the imitation target softmax(-d / tau_im) and
ranks candidates by "L2 similarity to the expert" for the preference sets.
"""
import math
from dataclasses import dataclass
from typing import Dict, List, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from config import arg
from model import clip_log, log_pi_theta, pi_theta, reward_from_logits, reward_R
from scorer import METRICS

NC, DAC, EP = (METRICS.index(m) for m in ("NC", "DAC", "EP"))  # columns of S_sim / S_star / S_eval


@dataclass
class LossConfig:
    # --- Stage I (Eq. 4-5)
    lambda_map: float = arg(10.0, "weight of L_map (paper Sec. IV-A: 10)", lo=0.0)
    lambda_traj: float = arg(1.0, "weight of L_traj (paper: 1)", lo=0.0)
    lambda_im: float = arg(1.0, "weight of L_im (paper: 1)", lo=0.0)
    lambda_sim: Tuple[float, ...] = arg((5.0, 6.0, 3.0, 3.0, 1.0), "weights of L_sim for NC, DAC, EP, TTC, C (paper)",
                                        lo=0.0, length=5)
    map_alpha: float = arg(0.5, "softmax focal alpha of L_map (paper silent; WoTE focal_loss_alpha 0.5)", lo=0.0)
    map_gamma: float = arg(2.0, "softmax focal gamma of L_map (paper silent; WoTE 2.0)", lo=0.0)
    sim_alpha: float = arg(0.25, "sigmoid focal alpha of L_sim, <0 disables (paper silent; torchvision/RetinaNet "
                                 "0.25)", hi=1.0)
    sim_gamma: float = arg(2.0, "sigmoid focal gamma of L_sim (paper silent; torchvision/RetinaNet 2.0)", lo=0.0)
    sim_focal: bool = arg(True, "SFLoss for L_sim; false = plain BCE (Table IV 'SFLoss off' rows)")
    ep_bce: bool = arg(False, "the EP head by plain BCE even with SFLoss: the focal loss's minimiser of a soft target "
                              "is not the target (t = 0.7 -> p ~ 0.88), BCE's is (paper: SFLoss for all five)")
    tau_im: float = arg(1.0, "temperature (m) of the imitation target softmax(-d/tau) over our d (mean xy distance "
                             "of the 8 poses); paper silent. WoTE's 1.0 divides an L2 norm over all 24 numbers, about "
                             "0.35 m in our d", positive=True)
    # --- Stage II (Eq. 6-10); the reward weights w1..w4 of Eq. (6) are model.w (one Eq. 6 for R and R*)
    eps: float = arg(1e-3, "log clip log(max(S, eps)) of the evaluator's sub-scores in R* (paper silent)",
                     positive=True, hi=1.0)
    im_form: str = arg("softmax", "evaluator imitation score: softmax (over candidates, = L_im target) | exp "
                                  "(exp(-d/tau))", choices=("softmax", "exp"))
    top_frac: float = arg(0.25, "keep the top fraction of candidates by L2 similarity to the expert (paper 25%)",
                          positive=True, hi=1.0)
    set_rule: str = arg("threshold", "threshold (paper tau_high / tau_low) | quantile (q_high / q_low of kept "
                                     "rewards)", choices=("threshold", "quantile"))
    tau_high: float = arg(-0.6, "D+ = kept candidates with evaluator reward > tau_high (paper -0.6)")
    tau_low: float = arg(-1.0, "D- = kept candidates with evaluator reward < tau_low (paper -1.0)")
    q_high: float = arg(0.75, "quantile rule only: D+ above this per-scene quantile of kept rewards", lo=0.0, hi=1.0)
    q_low: float = arg(0.25, "quantile rule only: D- below this per-scene quantile of kept rewards", lo=0.0, hi=1.0)
    beta: float = arg(0.1, "KTO beta (paper silent; KTO paper / TRL / HALOs default 0.1)", positive=True)
    lambda_D: float = arg(1.0, "KTO desirable weight (paper silent; TRL / HALOs default 1.0)", lo=0.0)
    lambda_U: float = arg(1.0, "KTO undesirable weight (paper silent; TRL / HALOs default 1.0)", lo=0.0)
    z0_scope: str = arg("scene", "z0 per scene x as Eq. (9) writes it | batch (one scalar per batch, as TRL)",
                        choices=("scene", "batch"))
    z0_clamp: bool = arg(False, "clamp z0 >= 0 as TRL / HALOs do for their KL estimate (paper: no clamp)")
    lambda_kto: float = arg(1.0, "weight of L_KTO (paper silent)", lo=0.0)
    lambda_sup: float = arg(1.0, "weight of the auxiliary supervision (paper silent)", lo=0.0)
    sup: str = arg("reward", "reward: the paper's reward supervision (its form, a cross-entropy to softmax R*, is ours: "
                             "the paper gives none) | reward_mse | score (Table VI 'KTO + Score Sup.') | none",
                   choices=("reward", "reward_mse", "score", "none"))
    sup_heads: str = arg("all", "heads that reward supervision (sup reward / reward_mse) trains: all (paper) | im "
                                "(the rule heads' log S_sim detached in its R; L_sim and KTO still reach them) | rules "
                                "(log S_im detached)", choices=("all", "im", "rules"))
    sim_ft: float = arg(0.0, "ours (--recipe ours: 1): Stage II weight of L_sim (Eq. 4) on the evaluator's sub-scores "
                             "of the candidates, so the rule heads keep their per-metric supervision (0: the paper's "
                             "Stage II, reward supervision + L_KTO)", lo=0.0)
    im_ft: float = arg(0.0, "ours (--recipe ours: 1): Stage II weight of L_im (Sec. III-B, Stage I's target), so S_im "
                            "stays an imitation score (0: the paper's Stage II)", lo=0.0)

    def check(self) -> List[str]:
        """Thresholds in order: tau_low < tau_high (else D_ref is empty and z0 = 0), q_low < q_high; sup_heads only
        with a reward supervision."""
        problems = []
        if not self.tau_low < self.tau_high:
            problems.append(f"tau_low {self.tau_low} must be below tau_high {self.tau_high}")
        if not self.q_low < self.q_high:
            problems.append(f"q_low {self.q_low} must be below q_high {self.q_high}")
        if self.sup_heads != "all" and self.sup not in ("reward", "reward_mse"):
            problems.append(f"sup_heads {self.sup_heads} needs sup reward or reward_mse (sup {self.sup} has no R to "
                            f"detach heads from)")
        return problems


# ----------------------------------------------------------------------------- Stage I

def trajectory_distance(a: Tensor, b: Tensor) -> Tensor:
    """d(a, b) = mean over the T poses of the xy Euclidean distance (m). a (..., T, 3), b broadcastable -> (...)."""
    return (a[..., :2] - b[..., :2]).norm(dim=-1).mean(-1)


def focal_loss_softmax(logits: Tensor, target: Tensor, alpha: float = 0.5, gamma: float = 2.0) -> Tensor:
    """Multi-class focal loss, mean over pixels: FL = -alpha (1 - p_y)^gamma log p_y.
    logits (B, C, H, W), target (B, H, W) int64 -> scalar."""
    log_p_y = logits.log_softmax(1).gather(1, target[:, None].long()).squeeze(1)  # (B, H, W)
    p_y = log_p_y.exp()
    return (-alpha * (1 - p_y) ** gamma * log_p_y).mean()


def sigmoid_focal_loss(logits: Tensor, target: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Elementwise sigmoid focal loss (torchvision form), reduction 'none'. Soft targets t in [0, 1] enter through
    BCE(x, t), p_t = p t + (1-p)(1-t) and alpha_t = alpha t + (1-alpha)(1-t); alpha < 0 disables alpha_t.
    Note: for soft t the minimiser is not p = t (e.g. t = 0.7 -> p ~ 0.88); only t in {0, 0.5, 1} are fixed points."""
    p = logits.sigmoid()
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    loss = bce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * target + (1 - alpha) * (1 - target)) * loss
    return loss


def L_map(bev_logits: Tensor, bev: Tensor, cfg: LossConfig) -> Tensor:
    """BEV segmentation focal loss (paper Sec. III-B). bev_logits (B, 7, Hb, Wb), bev (B, Hb, Wb) int64 -> scalar."""
    return focal_loss_softmax(bev_logits, bev, cfg.map_alpha, cfg.map_gamma)


def L_traj(V_hat: Tensor, V: Tensor, expert: Tensor) -> Tensor:
    """Winner-takes-all L1: the refined trajectory of the anchor nearest to the expert (d on the raw anchors, as WoTE and
    DiffusionDrive: the assignment does not move with the offsets), L1 over (x, y, heading), mean.
    V_hat (B, N, T, 3), V (N, T, 3), expert (B, T, 3) -> scalar."""
    winner = trajectory_distance(V[None], expert[:, None]).argmin(-1)          # (B,)
    V_win = V_hat[torch.arange(len(winner), device=V_hat.device), winner]      # (B, T, 3)
    return F.l1_loss(V_win, expert)


def imitation_target(trajs: Tensor, expert: Tensor, tau: float) -> Tensor:
    """softmax_k(-d(traj_k, expert) / tau) over the candidate axis.
    trajs (N, T, 3) or (B, N, T, 3), expert (B, T, 3) -> (B, N)."""
    if trajs.dim() == 3:
        trajs = trajs[None]                                                    # (1, N, T, 3)
    return (-trajectory_distance(trajs, expert[:, None]) / tau).softmax(-1)    # (B, N)


# L_im (Sec. III-B, the imitation term of Eq. (5)): -sum_k softmax_k(-d(V_k, expert) / tau_im) log S_im,k
def L_im(S_im_logits: Tensor, target: Tensor) -> Tensor:
    """Soft cross-entropy -sum_k target_k log S_im,k with S_im = softmax over anchors, mean over the batch."""
    return -(target * S_im_logits.log_softmax(-1)).sum(-1).mean()


# Eq. (4): L_sim = Mask_EP * SFLoss(S_sim, S*_sim) if sim = EP else SFLoss(S_sim, S*_sim),
#          Mask_EP = (S*_NC > 0.5) and (S*_DAC > 0.5)
# (the paper writes the mask with S_NC, S_DAC; its reason, "EP [...] is set to zero when either NC or DAC is zero",
# is about the simulator's scores, so the mask reads the targets S*; lambda_sim is per metric (Sec. IV-A), so it
# weights each metric's term here, inside L_sim, and Eq. (5) adds L_sim with weight 1)
def L_sim(S_sim_logits: Tensor, S_star: Tensor, cfg: LossConfig) -> Tuple[Tensor, Tensor]:
    """S_sim_logits, S_star (B, N, 5) -> (sum_m lambda_sim[m] L_m, per-metric L_m (5,)).
    Each L_m is the mean over its unmasked (scene, anchor) entries; targets are used as they come (NC = 0.5 and the
    continuous EP are soft targets of the focal loss). An NC of exactly 0.5 fails the strict mask (S*_NC > 0.5)."""
    if cfg.sim_focal:
        loss = sigmoid_focal_loss(S_sim_logits, S_star, cfg.sim_alpha, cfg.sim_gamma)  # (B, N, 5)
    else:
        loss = F.binary_cross_entropy_with_logits(S_sim_logits, S_star, reduction="none")
    if cfg.ep_bce:                          # EP's continuous target by plain BCE, whose minimiser is the target itself
        bce = F.binary_cross_entropy_with_logits(S_sim_logits[..., EP], S_star[..., EP], reduction="none")
        loss = torch.cat([loss[..., :EP], bce[..., None], loss[..., EP + 1:]], -1)
    mask = torch.ones_like(loss)
    mask[..., EP] = ((S_star[..., NC] > 0.5) & (S_star[..., DAC] > 0.5)).float()  # Mask_EP
    L_m = (loss * mask).sum((0, 1)) / mask.sum((0, 1)).clamp_min(1)            # (5,)
    lam = torch.tensor(cfg.lambda_sim, dtype=L_m.dtype, device=L_m.device)
    return (lam * L_m).sum(), L_m


# Eq. (5): L_total = lambda_map L_map + lambda_traj L_traj + lambda_im L_im + lambda_sim L_sim
#          (lambda_sim L_sim = sum_m lambda_sim,m L_sim,m: applied in L_sim)
def L_total(out: Dict[str, Tensor], batch: Dict[str, Tensor], cfg: LossConfig) -> Tuple[Tensor, Dict[str, float]]:
    """Stage I loss for model(batch) output `out`.
    variant "emplan": out V_hat, V, S_im_logits, S_sim_logits, bev_logits; batch bev, expert, S_star.
    variants "single" / "ego_mlp": out["trajectory"] (B, T, 3) -> lambda_traj L1 (+ lambda_map L_map if bev_logits).
    Returns (loss, {"loss", "L_map", "L_traj", "L_im", "L_sim", "L_sim/NC", ...} as floats)."""
    expert, terms = batch["expert"], {}
    if "trajectory" in out:  # single-mode baselines: plain L1 regression (NAVSIM's EgoStatusMLP / TransFuser)
        loss = cfg.lambda_traj * F.l1_loss(out["trajectory"], expert)
        terms["L_traj"] = loss.item() / cfg.lambda_traj if cfg.lambda_traj else 0.0
        if "bev_logits" in out:
            l_map = L_map(out["bev_logits"], batch["bev"], cfg)
            loss = loss + cfg.lambda_map * l_map
            terms["L_map"] = l_map.item()
        terms["loss"] = loss.item()
        return loss, terms
    l_map = L_map(out["bev_logits"], batch["bev"], cfg)
    l_traj = L_traj(out["V_hat"], out["V"], expert)
    l_im = L_im(out["S_im_logits"], imitation_target(out["V"], expert, cfg.tau_im))
    l_sim, L_m = L_sim(out["S_sim_logits"], batch["S_star"], cfg)
    loss = cfg.lambda_map * l_map + cfg.lambda_traj * l_traj + cfg.lambda_im * l_im + l_sim
    terms = {"loss": loss.item(), "L_map": l_map.item(), "L_traj": l_traj.item(), "L_im": l_im.item(),
             "L_sim": l_sim.item(), **{f"L_sim/{m}": v for m, v in zip(METRICS, L_m.tolist())}}
    return loss, terms


# ----------------------------------------------------------------------------- Stage II

def evaluator_imitation_score(candidates: Tensor, expert: Tensor, cfg: LossConfig) -> Tensor:
    """log S*_im of each candidate against the expert, exact (never clipped):
    "softmax": log softmax_k(-d_k / tau_im) over the K candidates (the L_im target; same scale as the model's S_im);
    "exp": log exp(-d_k / tau_im) = -d_k / tau_im. candidates (B, K, T, 3), expert (B, T, 3) -> (B, K)."""
    logits = -trajectory_distance(candidates, expert[:, None]) / cfg.tau_im  # (B, K)
    if cfg.im_form == "softmax":
        return logits.log_softmax(-1)
    if cfg.im_form == "exp":
        return logits
    raise ValueError(f"im_form must be 'softmax' or 'exp', got {cfg.im_form!r}")


def evaluator_reward(S_eval: Tensor, log_S_im_star: Tensor, w: Tuple[float, ...], cfg: LossConfig) -> Tensor:
    """R*(x, y): Eq. (6) (model.reward_R, weights w = model.w) on the evaluator's sub-scores S_eval (B, K, 5) of the
    refined candidates and their imitation scores log S*_im (B, K). Each sub-score is clipped to [eps, 1] before its
    log, so log 0 -> log(eps) (a failed NC costs w2 log eps = -3.45 at eps = 1e-3; a zero EP inside the PDMS sum
    counts as eps)."""
    return reward_R(log_S_im_star, clip_log(S_eval, cfg.eps), w)              # (B, K)


def preference_sets(R_star: Tensor, candidates: Tensor, expert: Tensor, cfg: LossConfig
                    ) -> Tuple[Tensor, Tensor, Tensor]:
    """Keep the top cfg.top_frac candidates per scene by L2 similarity to the expert (smallest d), then split by the
    evaluator reward: D+ = R* > tau_high, D- = R* < tau_low, D_ref = the remaining kept ones (set_rule "threshold");
    or D+ / D- above / below the q_high / q_low quantiles of the scene's kept rewards (set_rule "quantile").
    R_star (B, K), candidates (B, K, T, 3), expert (B, T, 3) -> boolean masks D_pos, D_neg, D_ref, each (B, K)."""
    B, K = R_star.shape
    d = trajectory_distance(candidates, expert[:, None])                       # (B, K)
    n_keep = max(1, math.ceil(cfg.top_frac * K))
    kept = torch.zeros_like(R_star, dtype=torch.bool)
    kept.scatter_(1, d.topk(n_keep, dim=1, largest=False).indices, True)       # (B, K)
    if cfg.set_rule == "threshold":
        hi, lo = cfg.tau_high, cfg.tau_low
    elif cfg.set_rule == "quantile":
        R_kept = R_star.masked_fill(~kept, float("nan"))
        hi = torch.nanquantile(R_kept, cfg.q_high, dim=1, keepdim=True)       # (B, 1)
        lo = torch.nanquantile(R_kept, cfg.q_low, dim=1, keepdim=True)        # (B, 1)
    else:
        raise ValueError(f"set_rule must be 'threshold' or 'quantile', got {cfg.set_rule!r}")
    D_pos = kept & (R_star > hi)
    D_neg = kept & (R_star < lo) & ~D_pos
    return D_pos, D_neg, kept & ~D_pos & ~D_neg


# Eq. (8): r_theta(x, y) = log pi_theta(y|x) - log pi_ref(y|x),   pi = softmax_y R  (Eq. 7)
def r_theta(R: Tensor, R_ref: Tensor) -> Tensor:
    """R, R_ref (B, K) -> r (B, K). pi_ref is the frozen reference policy: detached here, so it never gets a gradient."""
    return log_pi_theta(R) - log_pi_theta(R_ref.detach())


# Eq. (9): z0 = E_{y' ~ D_ref}[ r_theta(x, y') ]
def z0_reference_point(r: Tensor, D_ref: Tensor, cfg: LossConfig) -> Tensor:
    """Detached reference point. r, D_ref (B, K) -> (B, 1) (scope "scene") or (1, 1) (scope "batch").
    Empty D_ref: a scene falls back to the batch mean over all D_ref samples; with no D_ref sample in the whole batch
    z0 = 0 (KTO then reduces to APO-zero; at the start of fine-tuning r = 0 anyway)."""
    r, m = r.detach(), D_ref.to(r.dtype)                                       # no gradient through z0 (KTO)
    n_all = m.sum()
    z_batch = (r * m).sum() / n_all if n_all > 0 else torch.zeros((), dtype=r.dtype, device=r.device)
    if cfg.z0_scope == "scene":
        n = m.sum(1, keepdim=True)                                             # (B, 1)
        z0 = torch.where(n > 0, (r * m).sum(1, keepdim=True) / n.clamp_min(1), z_batch)
    elif cfg.z0_scope == "batch":
        z0 = z_batch.view(1, 1)
    else:
        raise ValueError(f"z0_scope must be 'scene' or 'batch', got {cfg.z0_scope!r}")
    return z0.clamp_min(0) if cfg.z0_clamp else z0


# Eq. (10): L_KTO = E[ w(y) (1 - v(x, y)) ],  v = sigma(beta (r - z0)) on D+,  sigma(beta (z0 - r)) on D-
def L_KTO(r: Tensor, z0: Tensor, D_pos: Tensor, D_neg: Tensor, cfg: LossConfig) -> Tensor:
    """r (B, K), z0 (B, 1) or (1, 1), D_pos / D_neg (B, K) bool -> scalar. w = lambda_D on D+, lambda_U on D-.
    The mean runs over the samples of D+ and D- (divided by their count, not by sum w, as TRL); 0 (finite and
    connected to the graph) when both sets are empty."""
    z0 = z0.detach()
    v_pos = torch.sigmoid(cfg.beta * (r - z0))                                 # (B, K)
    v_neg = torch.sigmoid(cfg.beta * (z0 - r))                                 # (B, K)
    losses = torch.cat([cfg.lambda_D * (1 - v_pos[D_pos]), cfg.lambda_U * (1 - v_neg[D_neg])])
    return losses.mean() if losses.numel() > 0 else 0.0 * r.sum()


def L_reward_sup(R: Tensor, R_star: Tensor) -> Tensor:
    """Reward supervision (paper: 'reward supervision'; the form is ours): cross-entropy from the evaluator's policy
    pi* = softmax_y R* to pi_theta = softmax_y R (Eq. 7) over all K candidates, mean over scenes. R, R_star (B, K).
    It is invariant to a per-scene shift of R, so it teaches the ranking of the candidates without forcing the heads
    to reproduce R*'s absolute level (log 1e-3 = -6.9 for every failed metric), which Stage I's focal loss never
    calibrated them to. Minimised (for fixed R*) at R = R* + c."""
    return -(pi_theta(R_star.detach()) * log_pi_theta(R)).sum(-1).mean()


def R_supervised(out: Dict[str, Tensor], w: Tuple[float, ...], cfg: LossConfig) -> Tensor:
    """The R (B, K) that reward supervision sees: the model's R (Eq. 6) with one group of heads detached when
    cfg.sup_heads is "im" (rule heads) or "rules" (S_im). Same value as out["R"]; only the gradient path differs."""
    if cfg.sup_heads == "all":
        return out["R"]
    S_im_logits, S_sim_logits = out["S_im_logits"], out["S_sim_logits"]      # (B, K), (B, K, 5)
    if cfg.sup_heads == "im":
        return reward_from_logits(S_im_logits, S_sim_logits.detach(), w)
    if cfg.sup_heads == "rules":
        return reward_from_logits(S_im_logits.detach(), S_sim_logits, w)
    raise ValueError(f"sup_heads must be 'all', 'im' or 'rules', got {cfg.sup_heads!r}")


def L_reward_mse(R: Tensor, R_star: Tensor) -> Tensor:
    """An alternative form of reward supervision (--loss.sup reward_mse): mean squared error between R (B, K) and
    R* (B, K). It starts near 24 against L_KTO ~0.5 and drags every head toward R*'s clipped scale instead of ranking
    the candidates (docs/model.md)."""
    return F.mse_loss(R, R_star.detach())


def L_score_sup(out: Dict[str, Tensor], S_eval: Tensor, log_S_im_star: Tensor, cfg: LossConfig) -> Tensor:
    """Score supervision (Table VI 'KTO + Score Sup.'): the Stage I score losses lambda_im L_im + L_sim, against the
    evaluator's scores of the refined candidates instead of the aggregated reward."""
    target_im = log_S_im_star.detach().softmax(-1)                             # (B, K) a distribution for both forms
    return cfg.lambda_im * L_im(out["S_im_logits"], target_im) + L_sim(out["S_sim_logits"], S_eval.detach(), cfg)[0]


def L_finetune(out: Dict[str, Tensor], R_ref: Tensor, candidates: Tensor, S_eval: Tensor, expert: Tensor,
               w: Tuple[float, ...], cfg: LossConfig) -> Tuple[Tensor, Dict[str, float]]:
    """Stage II loss = lambda_kto L_KTO + lambda_sup L_sup (+ sim_ft L_sim on the candidates' evaluator scores,
    + im_ft L_im against the expert).
    out: current policy output with "R" (B, K), "S_im_logits" (B, K), "S_sim_logits" (B, K, 5) (K = N anchors), and
    "V" (K, T, 3), the anchors, when im_ft > 0;
    R_ref (B, K): the frozen reference policy's R on the same batch (no gradient flows into it);
    candidates (B, K, T, 3): the refined trajectories the evaluator scored; S_eval (B, K, 5): their sub-scores
    (NC, DAC, EP, TTC, C from scorer.py); expert (B, T, 3); w: the reward weights of Eq. (6) (the model's, so that
    R and R* aggregate alike).
    Returns (loss, terms) with terms: loss, L_KTO, L_sup, z0 (mean), n_pos, n_neg, n_ref (batch totals), R_star_pos,
    R_star_neg, R_star_ref (mean evaluator reward of D+ / D- / D_ref, nan if empty), rewards_desirable,
    rewards_undesirable (mean beta * r on D+ / D-, nan if empty), margin, frac_empty_pos / neg / ref (of scenes)."""
    candidates, S_eval = candidates.detach(), S_eval.detach()
    log_S_im_star = evaluator_imitation_score(candidates, expert, cfg)        # (B, K)
    R_star = evaluator_reward(S_eval, log_S_im_star, w, cfg)                   # (B, K)
    D_pos, D_neg, D_ref = preference_sets(R_star, candidates, expert, cfg)     # (B, K) each
    r = r_theta(out["R"], R_ref)                                               # (B, K)   Eq. (8)
    z0 = z0_reference_point(r, D_ref, cfg)                                     # (B, 1)   Eq. (9)
    l_kto = L_KTO(r, z0, D_pos, D_neg, cfg)                                    # Eq. (10)
    if cfg.sup == "reward":
        l_sup = L_reward_sup(R_supervised(out, w, cfg), R_star)
    elif cfg.sup == "reward_mse":
        l_sup = L_reward_mse(R_supervised(out, w, cfg), R_star)
    elif cfg.sup == "score":
        l_sup = L_score_sup(out, S_eval, log_S_im_star, cfg)
    elif cfg.sup == "none":
        l_sup = torch.zeros((), device=r.device)
    else:
        raise ValueError(f"sup must be 'reward', 'reward_mse', 'score' or 'none', got {cfg.sup!r}")
    loss = cfg.lambda_kto * l_kto + cfg.lambda_sup * l_sup
    if cfg.sim_ft:                                                             # per-metric supervision kept
        l_sim = L_sim(out["S_sim_logits"], S_eval, cfg)[0]
        loss = loss + cfg.sim_ft * l_sim
    if cfg.im_ft:  # imitation kept: else the reward's residual, with the rule heads pinned by L_sim, flows into S_im
        l_im = L_im(out["S_im_logits"], imitation_target(out["V"], expert, cfg.tau_im))
        loss = loss + cfg.im_ft * l_im

    def masked_mean(x, m):
        return x[m].mean().item() if m.any() else float("nan")

    br = cfg.beta * r.detach()
    terms = {"loss": loss.item(), "L_KTO": l_kto.item(), "L_sup": l_sup.item(), "z0": z0.mean().item(),
             "n_pos": int(D_pos.sum()), "n_neg": int(D_neg.sum()), "n_ref": int(D_ref.sum()),
             "R_star_pos": masked_mean(R_star, D_pos), "R_star_neg": masked_mean(R_star, D_neg),
             "R_star_ref": masked_mean(R_star, D_ref),
             "rewards_desirable": masked_mean(br, D_pos), "rewards_undesirable": masked_mean(br, D_neg),
             "frac_empty_pos": (~D_pos.any(1)).float().mean().item(),
             "frac_empty_neg": (~D_neg.any(1)).float().mean().item(),
             "frac_empty_ref": (~D_ref.any(1)).float().mean().item()}
    terms["margin"] = terms["rewards_desirable"] - terms["rewards_undesirable"]
    if cfg.sim_ft:
        terms["L_sim"] = l_sim.item()
    if cfg.im_ft:
        terms["L_im"] = l_im.item()
    return loss, terms
