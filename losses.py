"""Every objective of EMPlan (paper Sec. III-B Stage I, Sec. III-C Stage II), one function per equation.

    python -m pytest -q tests/test_losses.py

Stage I   L_total = lambda_map L_map + lambda_traj L_traj + lambda_im L_im + lambda_sim L_sim      (Eq. 5)
Stage II  L_finetune = lambda_kto L_KTO + lambda_sup L_sup                                        (Eq. 6-10)
(SIGNATURE STUBS: bodies follow; the signatures and return values below are the contract.)
"""
from dataclasses import dataclass
from typing import Dict, Tuple

import torch
from torch import Tensor

METRICS = ("NC", "DAC", "EP", "TTC", "C")  # column order of S_sim / S_star / S_eval


@dataclass
class LossConfig:
    # --- Stage I (Eq. 5), paper Sec. IV-A
    lambda_map: float = 10.0                               # paper: lambda_map = 10
    lambda_traj: float = 1.0                               # paper: lambda_traj = 1
    lambda_im: float = 1.0                                 # paper: lambda_im = 1
    lambda_sim: Tuple[float, ...] = (5.0, 6.0, 3.0, 3.0, 1.0)  # paper: NC 5, DAC 6, EP 3, TTC 3, C 1
    map_alpha: float = 0.5                                 # softmax focal alpha for L_map (paper silent; WoTE 0.5)
    map_gamma: float = 2.0                                 # softmax focal gamma for L_map (paper silent; WoTE 2.0)
    sim_alpha: float = 0.25                                # sigmoid focal alpha for L_sim (paper silent; torchvision/RetinaNet 0.25)
    sim_gamma: float = 2.0                                 # sigmoid focal gamma for L_sim (paper silent; torchvision/RetinaNet 2.0)
    sim_focal: bool = True                                 # False = plain BCE (Table IV 'SFLoss off' row)
    tau_im: float = 1.0                                    # temperature (m) of the imitation target softmax(-d/tau) (paper silent; WoTE 1)
    # --- Stage II (Eq. 6-10), paper Sec. III-C
    w: Tuple[float, ...] = (0.1, 0.5, 0.5, 1.0)            # reward weights w1..w4 (paper Sec. IV-A)
    eps: float = 1e-3                                      # log clip: log(max(S, eps)) in the evaluator's reward (paper silent)
    im_form: str = "softmax"                               # evaluator imitation score: "softmax" over candidates | "exp" = exp(-d/tau)
    top_frac: float = 0.25                                 # keep the top 25% candidates by L2 similarity to the expert (paper)
    set_rule: str = "threshold"                            # "threshold" (paper tau_high/tau_low) | "quantile" (q_high/q_low of kept)
    tau_high: float = -0.6                                 # D+ = reward > tau_high (paper)
    tau_low: float = -1.0                                  # D- = reward < tau_low (paper)
    q_high: float = 0.75                                   # quantile rule only: D+ above this quantile of kept rewards
    q_low: float = 0.25                                    # quantile rule only: D- below this quantile of kept rewards
    beta: float = 0.1                                      # KTO beta (paper silent; KTO paper / TRL / HALOs default 0.1)
    lambda_D: float = 1.0                                  # KTO desirable weight (TRL/HALOs default 1.0)
    lambda_U: float = 1.0                                  # KTO undesirable weight (TRL/HALOs default 1.0)
    z0_scope: str = "scene"                                # z0 per scene x (paper Eq. 9 notation) | "batch" (one scalar, as TRL)
    z0_clamp: bool = False                                 # clamp z0 >= 0 as TRL/HALOs do for their KL estimate (paper: no clamp)
    lambda_kto: float = 1.0                                # weight of L_KTO (paper silent)
    lambda_sup: float = 1.0                                # weight of the auxiliary supervision (paper silent)
    sup: str = "reward"                                    # "reward" (paper's best, Table VI) | "score" ('KTO + Score Sup.') | "none"


# ----------------------------------------------------------------------------- Stage I

def trajectory_distance(a: Tensor, b: Tensor) -> Tensor:
    """d(a, b) = mean over the T poses of the xy Euclidean distance (m). a (..., T, 3), b broadcastable -> (...)."""
    raise NotImplementedError


def focal_loss_softmax(logits: Tensor, target: Tensor, alpha: float = 0.5, gamma: float = 2.0) -> Tensor:
    """Multi-class focal loss, mean over pixels: FL = -alpha (1 - p_y)^gamma log p_y. logits (B,C,H,W), target (B,H,W) int64."""
    raise NotImplementedError


def sigmoid_focal_loss(logits: Tensor, target: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Elementwise sigmoid focal loss (torchvision form, soft targets allowed), reduction 'none'.
    FL = alpha_t (1 - p_t)^gamma BCE(x, t), p_t = p t + (1-p)(1-t), alpha_t = alpha t + (1-alpha)(1-t); alpha < 0 disables it."""
    raise NotImplementedError


def L_map(bev_logits: Tensor, bev: Tensor, cfg: LossConfig) -> Tensor:
    """BEV segmentation focal loss. bev_logits (B,7,Hb,Wb), bev (B,Hb,Wb) int64 -> scalar."""
    raise NotImplementedError


def L_traj(V_hat: Tensor, V: Tensor, expert: Tensor) -> Tensor:
    """Winner-takes-all L1: the refined trajectory of the anchor nearest to the expert (d = trajectory_distance on the
    raw anchors), L1 over (x, y, heading). V_hat (B,N,T,3), V (N,T,3), expert (B,T,3) -> scalar."""
    raise NotImplementedError


def imitation_target(trajs: Tensor, expert: Tensor, tau: float) -> Tensor:
    """softmax_k(-d(traj_k, expert) / tau) over the candidate axis. trajs (N,T,3) or (B,N,T,3), expert (B,T,3) -> (B,N)."""
    raise NotImplementedError


def L_im(S_im_logits: Tensor, target: Tensor) -> Tensor:
    """Soft cross-entropy -sum_k target_k log softmax(S_im_logits)_k, mean over the batch. (B,N), (B,N) -> scalar."""
    raise NotImplementedError


def L_sim(S_sim_logits: Tensor, S_star: Tensor, cfg: LossConfig) -> Tuple[Tensor, Tensor]:
    """Eq. (4): per-metric (sigmoid focal) loss with Mask_EP = (S*_NC > 0.5) & (S*_DAC > 0.5) on EP.
    S_sim_logits, S_star (B,N,5) -> (sum_m lambda_sim[m] L_m scalar, per-metric L_m (5,))."""
    raise NotImplementedError


def L_total(out: Dict[str, Tensor], batch: Dict[str, Tensor], cfg: LossConfig) -> Tuple[Tensor, Dict[str, float]]:
    """Eq. (5) Stage I loss for model(batch) output `out`.
    variant "emplan": needs out V_hat, V, S_im_logits, S_sim_logits, bev_logits; batch bev, expert, S_star.
    variants "single"/"ego_mlp": out["trajectory"] (B,T,3) -> lambda_traj L1 (+ lambda_map L_map if bev_logits).
    Returns (loss, {"loss", "L_map", "L_traj", "L_im", "L_sim", "L_sim/NC", ...} as floats)."""
    raise NotImplementedError


# ----------------------------------------------------------------------------- Stage II

def evaluator_reward(S_eval: Tensor, S_im_star: Tensor, cfg: LossConfig) -> Tensor:
    """R*(x,y): the reward formula (Eq. 6, model.reward_R) on the evaluator's sub-scores S_eval (B,K,5) of the refined
    candidates and their imitation scores S_im_star (B,K), with log clipped at log(cfg.eps) -> (B,K)."""
    raise NotImplementedError


def evaluator_imitation_score(candidates: Tensor, expert: Tensor, cfg: LossConfig) -> Tensor:
    """S*_im of each candidate against the expert: softmax_k(-d_k/tau_im) ("softmax") or exp(-d_k/tau_im) ("exp").
    candidates (B,K,T,3), expert (B,T,3) -> (B,K)."""
    raise NotImplementedError


def preference_sets(R_star: Tensor, candidates: Tensor, expert: Tensor, cfg: LossConfig
                    ) -> Tuple[Tensor, Tensor, Tensor]:
    """Keep the top cfg.top_frac candidates per scene by L2 similarity to the expert, then split by evaluator reward:
    D+ = R* > tau_high, D- = R* < tau_low, D_ref = the rest of the kept (or the quantile rule).
    R_star (B,K), candidates (B,K,T,3), expert (B,T,3) -> boolean masks D_pos, D_neg, D_ref, each (B,K)."""
    raise NotImplementedError


def r_theta(R: Tensor, R_ref: Tensor) -> Tensor:
    """Eq. (8) r = log pi_theta(y|x) - log pi_ref(y|x), pi = softmax_y R (Eq. 7); pi_ref is detached. (B,K),(B,K)->(B,K)."""
    raise NotImplementedError


def z0_reference_point(r: Tensor, D_ref: Tensor, cfg: LossConfig) -> Tensor:
    """Eq. (9) z0 = E_{y' in D_ref}[r(x, y')], detached. Returns (B,1) (scope "scene") or (1,1) (scope "batch").
    Empty D_ref: a scene falls back to the batch mean over all D_ref; an all-empty batch gives z0 = 0."""
    raise NotImplementedError


def L_KTO(r: Tensor, z0: Tensor, D_pos: Tensor, D_neg: Tensor, cfg: LossConfig) -> Tensor:
    """Eq. (10) L_KTO = mean over the samples of D+ and D- of w(y) (1 - v(x,y)),
    v = sigmoid(beta (r - z0)) on D+ (w = lambda_D), sigmoid(beta (z0 - r)) on D- (w = lambda_U).
    Mean over examples (not over sum w), as TRL; 0 (finite, graph-connected) when both sets are empty."""
    raise NotImplementedError


def L_reward_sup(R: Tensor, R_star: Tensor) -> Tensor:
    """Reward supervision: mean squared error between the predicted R (B,K) and the evaluator's R* (B,K) -> scalar."""
    raise NotImplementedError


def L_score_sup(out: Dict[str, Tensor], S_eval: Tensor, S_im_star: Tensor, cfg: LossConfig) -> Tensor:
    """Score supervision (Table VI 'KTO + Score Sup.'): Stage-I losses lambda_im L_im + L_sim against the evaluator's
    scores of the refined candidates instead of the aggregated reward -> scalar."""
    raise NotImplementedError


def L_finetune(out: Dict[str, Tensor], R_ref: Tensor, candidates: Tensor, S_eval: Tensor, expert: Tensor,
               cfg: LossConfig) -> Tuple[Tensor, Dict[str, float]]:
    """Stage II loss = lambda_kto L_KTO + lambda_sup L_sup.
    out: current policy output with "R" (B,K), "S_im_logits" (B,K), "S_sim_logits" (B,K,5) (K = N anchors);
    R_ref (B,K): the frozen reference policy's R on the same batch (no gradient flows into it);
    candidates (B,K,T,3): the refined trajectories the evaluator scored; S_eval (B,K,5): their sub-scores
    (NC, DAC, EP, TTC, C from scorer.py); expert (B,T,3).
    Returns (loss, terms) with terms: loss, L_KTO, L_sup, z0, n_pos, n_neg, n_ref (batch totals),
    R_star_pos, R_star_neg (mean evaluator reward of D+ / D-, nan if empty), rewards_desirable,
    rewards_undesirable (mean beta*r on D+ / D-), margin, frac_empty_pos/neg/ref (fraction of scenes)."""
    raise NotImplementedError
