"""losses.py against independent truth: golden numbers (computed by hand from torchvision.ops.sigmoid_focal_loss
and TRL's KTO arithmetic), formulas transcribed from their source, gradient signs and invariants.
    python -m pytest -q tests/test_losses.py

KTO cross-check: `trl_kto_loss` below is transcribed independently from the arithmetic of huggingface/trl
trl/trainer/kto_trainer.py (`KTOTrainer._compute_loss` from v1.6.0, the `kto_loss` method before it), namely
kl = mean(policy_KL_logps - reference_KL_logps).clamp(min=0).detach();
chosen losses 1 - sigmoid(beta (chosen_logratios - kl)); rejected losses 1 - sigmoid(beta (kl - rejected_logratios));
loss = mean(cat(desirable_weight * chosen, undesirable_weight * rejected)) (mean over examples).
"""
import dataclasses
import math
import os
import sys

import pytest
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import losses as Lo  # noqa: E402
import model as M  # noqa: E402

D64 = torch.float64
W = (0.1, 0.5, 0.5, 1.0)                                 # reward weights w1..w4 (paper Sec. IV-A)


def trl_kto_loss(policy_chosen_logps, policy_rejected_logps, policy_KL_logps, reference_chosen_logps,
                 reference_rejected_logps, reference_KL_logps, beta=0.1, desirable_weight=1.0,
                 undesirable_weight=1.0, loss_type="kto"):
    if loss_type == "kto":
        kl = (policy_KL_logps - reference_KL_logps).mean().clamp(min=0).detach()
        chosen_losses = 1 - torch.sigmoid(beta * ((policy_chosen_logps - reference_chosen_logps) - kl))
        rejected_losses = 1 - torch.sigmoid(beta * (kl - (policy_rejected_logps - reference_rejected_logps)))
    else:  # apo_zero_unpaired
        chosen_losses = 1 - torch.sigmoid(beta * (policy_chosen_logps - reference_chosen_logps))
        rejected_losses = torch.sigmoid(beta * (policy_rejected_logps - reference_rejected_logps))
    losses = torch.cat((desirable_weight * chosen_losses, undesirable_weight * rejected_losses), 0)
    return losses.nanmean()


def kto_cfg(**kw):
    return dataclasses.replace(Lo.LossConfig(), **kw)


# ----------------------------------------------------------------------------- focal losses

def test_sigmoid_focal_golden_numbers():
    x = torch.tensor([-2.0, 0.0, 3.0, 1.0], dtype=D64)
    t = torch.tensor([0.0, 1.0, 1.0, 0.0], dtype=D64)
    fl = Lo.sigmoid_focal_loss(x, t, alpha=0.25, gamma=2.0)
    assert torch.allclose(fl, torch.tensor([0.001353, 0.043322, 0.000027, 0.526401], dtype=D64), atol=1e-6)
    assert abs(fl.sum().item() - 0.571103) < 1e-6 and abs(fl.mean().item() - 0.142776) < 1e-6
    bce = Lo.sigmoid_focal_loss(torch.zeros(1, dtype=D64), torch.ones(1, dtype=D64), alpha=-1, gamma=0)
    assert abs(bce.item() - 0.693147) < 1e-6


def test_sigmoid_focal_equals_transcribed_formula_on_soft_targets():
    g = torch.Generator().manual_seed(1)
    x = 3 * torch.randn(200, generator=g, dtype=D64)
    t = torch.rand(200, generator=g, dtype=D64)
    p = 1 / (1 + torch.exp(-x))
    ce = -(t * torch.log(p) + (1 - t) * torch.log(1 - p))
    p_t = p * t + (1 - p) * (1 - t)
    ref = (0.25 * t + 0.75 * (1 - t)) * ce * (1 - p_t) ** 2
    assert torch.allclose(Lo.sigmoid_focal_loss(x, t, 0.25, 2.0), ref, atol=1e-10)


def test_softmax_focal_hand_value_and_ce_limit():
    logits = torch.tensor([2.0, 0.0, -1.0], dtype=D64).view(1, 3, 1, 1)
    target = torch.zeros(1, 1, 1, dtype=torch.long)
    p0 = math.exp(2) / (math.exp(2) + 1 + math.exp(-1))
    hand = -0.5 * (1 - p0) ** 2 * math.log(p0)
    assert abs(Lo.focal_loss_softmax(logits, target, 0.5, 2.0).item() - hand) < 1e-12
    g = torch.Generator().manual_seed(2)
    logits = torch.randn(2, 7, 4, 5, generator=g, dtype=D64)
    target = torch.randint(0, 7, (2, 4, 5), generator=g)
    assert torch.allclose(Lo.focal_loss_softmax(logits, target, 1.0, 0.0), F.cross_entropy(logits, target), atol=1e-12)
    cfg = Lo.LossConfig()
    assert torch.allclose(Lo.L_map(logits, target, cfg), Lo.focal_loss_softmax(logits, target, 0.5, 2.0))


# ----------------------------------------------------------------------------- Stage I

def anchors_and_expert():
    V = M.fan_anchors(16).double()                                            # (16, 8, 3)
    expert = torch.stack([V[3] + 0.05, V[11] - 0.05])                         # (2, 8, 3) nearest: anchors 3 and 11
    return V, expert


def test_wta_selects_the_nearest_anchor():
    V, expert = anchors_and_expert()
    offsets = torch.randn(2, 16, 8, 3, dtype=D64, requires_grad=True)
    V_hat = V + offsets
    loss = Lo.L_traj(V_hat, V, expert)
    hand = (0.5 * ((V_hat[0, 3] - expert[0]).abs().mean() + (V_hat[1, 11] - expert[1]).abs().mean()))
    assert abs(loss.item() - hand.item()) < 1e-12
    loss.backward()
    touched = offsets.grad.abs().sum((-1, -2)) > 0                            # (2, 16)
    assert touched[0].nonzero().flatten().tolist() == [3] and touched[1].nonzero().flatten().tolist() == [11]


def test_distance_is_mean_xy_euclidean():
    a = torch.zeros(1, 8, 3, dtype=D64)
    b = a.clone()
    b[..., 0], b[..., 1], b[..., 2] = 3.0, 4.0, 2.0                           # heading ignored
    assert Lo.trajectory_distance(a, b).item() == 5.0


def test_imitation_target_and_L_im():
    V, expert = anchors_and_expert()
    tgt = Lo.imitation_target(V, expert, tau=1.0)                             # (2, 16)
    d = torch.stack([torch.stack([(V[k, :, :2] - expert[b, :, :2]).norm(dim=-1).mean() for k in range(16)])
                     for b in range(2)])
    assert torch.allclose(tgt, torch.exp(-d) / torch.exp(-d).sum(-1, keepdim=True), atol=1e-12)
    assert tgt.argmax(-1).tolist() == [3, 11]
    logits = torch.randn(2, 16, dtype=D64)
    assert abs(Lo.L_im(logits, tgt).item() - (-(tgt * logits.log_softmax(-1)).sum(-1).mean()).item()) < 1e-12
    best = tgt.log().requires_grad_()                                         # minimum of the soft CE
    Lo.L_im(best, tgt).backward()
    assert best.grad.abs().max() < 1e-12


def test_ep_mask_zeroes_ep_loss_where_nc_or_dac_fail():
    g = torch.Generator().manual_seed(3)
    S_star = torch.rand(2, 6, 5, generator=g, dtype=D64)
    S_star[0, 0, 0] = 0.0        # collision
    S_star[0, 1, 1] = 0.0        # off-road
    S_star[0, 2, 0] = 0.5        # NC = 0.5 (static-object collision) fails the strict mask
    S_star[:, 3:, :2] = 1.0      # safe and legal
    logits = torch.randn(2, 6, 5, generator=g, dtype=D64, requires_grad=True)
    cfg = Lo.LossConfig()
    total, L_m = Lo.L_sim(logits, S_star, cfg)
    total.backward()
    assert (logits.grad[0, :3, 2] == 0).all()                                # masked EP: no gradient
    assert (logits.grad[:, 3:, 2] != 0).all()
    assert (logits.grad[0, :3, 0] != 0).all()                                # NC itself is still supervised
    mask = (S_star[..., 0] > 0.5) & (S_star[..., 1] > 0.5)
    fl = Lo.sigmoid_focal_loss(logits.detach(), S_star, 0.25, 2.0)
    assert abs(L_m[2].item() - fl[..., 2][mask].mean().item()) < 1e-12
    assert abs(L_m[0].item() - fl[..., 0].mean().item()) < 1e-12
    assert abs(total.item() - (torch.tensor(cfg.lambda_sim, dtype=D64) * L_m).sum().item()) < 1e-12
    # the 'SFLoss off' ablation is plain BCE
    _, L_bce = Lo.L_sim(logits.detach(), S_star, dataclasses.replace(cfg, sim_focal=False))
    assert abs(L_bce[4].item() - F.binary_cross_entropy_with_logits(logits[..., 4], S_star[..., 4]).item()) < 1e-12


def test_L_total_combines_the_terms_with_the_paper_lambdas():
    V, expert = anchors_and_expert()
    g = torch.Generator().manual_seed(4)
    out = {"V": V, "V_hat": V + 0.1 * torch.randn(2, 16, 8, 3, generator=g, dtype=D64),
           "S_im_logits": torch.randn(2, 16, generator=g, dtype=D64),
           "S_sim_logits": torch.randn(2, 16, 5, generator=g, dtype=D64),
           "bev_logits": torch.randn(2, 7, 4, 8, generator=g, dtype=D64)}
    batch = {"expert": expert, "bev": torch.randint(0, 7, (2, 4, 8), generator=g),
             "S_star": torch.rand(2, 16, 5, generator=g, dtype=D64)}
    cfg = Lo.LossConfig()
    assert (cfg.lambda_map, cfg.lambda_traj, cfg.lambda_im, cfg.lambda_sim) == (10.0, 1.0, 1.0, (5.0, 6.0, 3.0, 3.0, 1.0))
    loss, t = Lo.L_total(out, batch, cfg)
    assert abs(loss.item() - (10 * t["L_map"] + t["L_traj"] + t["L_im"] + t["L_sim"])) < 1e-9
    assert abs(t["L_sim"] - sum(l * t[f"L_sim/{m}"] for l, m in zip(cfg.lambda_sim, Lo.METRICS))) < 1e-9
    single = {"trajectory": expert + 1.0}
    loss, t = Lo.L_total(single, batch, cfg)
    assert abs(loss.item() - 1.0) < 1e-12 and "L_map" not in t


# ----------------------------------------------------------------------------- KTO

def golden_case(ref_values):
    """Case A / B of the spec as one scene: r = [D+ 2, -1 | D- 0.5, -3 | D_ref ...], pi_ref uniform."""
    r = torch.tensor([[2.0, -1.0, 0.5, -3.0, *ref_values]], dtype=D64)
    D_pos = torch.tensor([[1, 1, 0, 0, 0, 0]], dtype=torch.bool)
    D_neg = torch.tensor([[0, 0, 1, 1, 0, 0]], dtype=torch.bool)
    return r, D_pos, D_neg, ~(D_pos | D_neg)


@pytest.mark.parametrize("ref_values,z0_expected,loss_expected", [([0.5, 0.1], 0.3, 0.554492),
                                                                  ([-0.6, -0.2], 0.0, 0.555690)])
def test_kto_golden_cases(ref_values, z0_expected, loss_expected):
    r, D_pos, D_neg, D_ref = golden_case(ref_values)
    cfg = kto_cfg(beta=0.1, lambda_D=1.0, lambda_U=1.33, z0_scope="batch", z0_clamp=True)
    z0 = Lo.z0_reference_point(r, D_ref, cfg)
    assert abs(z0.item() - z0_expected) < 1e-12
    assert abs(Lo.L_KTO(r, z0, D_pos, D_neg, cfg).item() - loss_expected) < 1e-6
    z = torch.zeros(())
    trl = trl_kto_loss(r[0, :2], r[0, 2:4], r[0, 4:], z, z, z, beta=0.1, desirable_weight=1.0, undesirable_weight=1.33)
    assert abs(trl.item() - loss_expected) < 1e-6


def test_kto_per_example_golden_losses():
    r, D_pos, D_neg, D_ref = golden_case([0.5, 0.1])
    cfg = kto_cfg(lambda_U=1.33)
    z0 = torch.tensor([[0.3]], dtype=D64)
    for i, want in [(0, 0.457602), (1, 0.532454)]:
        m = torch.zeros_like(D_pos)
        m[0, i] = True
        assert abs(Lo.L_KTO(r, z0, m, torch.zeros_like(m), cfg).item() - want) < 1e-6
    for i, want in [(2, 0.671650), (3, 0.556260)]:
        m = torch.zeros_like(D_pos)
        m[0, i] = True
        assert abs(Lo.L_KTO(r, z0, torch.zeros_like(m), m, cfg).item() - want) < 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("loss_type", ["kto", "apo_zero_unpaired"])
def test_kto_matches_trl_transcription_on_random_policies(seed, loss_type):
    g = torch.Generator().manual_seed(seed)
    K = 40
    R, R_ref = 3 * torch.randn(1, K, generator=g, dtype=D64), 3 * torch.randn(1, K, generator=g, dtype=D64)
    perm = torch.randperm(K, generator=g)
    D_pos, D_neg, D_ref = (torch.zeros(1, K, dtype=torch.bool) for _ in range(3))
    D_pos[0, perm[:7]], D_neg[0, perm[7:20]], D_ref[0, perm[20:31]] = True, True, True
    beta, lD, lU = 0.3, 1.2, 0.9
    cfg = kto_cfg(beta=beta, lambda_D=lD, lambda_U=lU, z0_scope="batch", z0_clamp=True)
    r = Lo.r_theta(R, R_ref)
    z0 = Lo.z0_reference_point(r, D_ref, cfg) if loss_type == "kto" else torch.zeros(1, 1, dtype=D64)
    ours = Lo.L_KTO(r, z0, D_pos, D_neg, cfg)
    lp, lr = R.log_softmax(-1)[0], R_ref.log_softmax(-1)[0]
    trl = trl_kto_loss(lp[D_pos[0]], lp[D_neg[0]], lp[D_ref[0]], lr[D_pos[0]], lr[D_neg[0]], lr[D_ref[0]],
                       beta, lD, lU, loss_type)
    assert abs(ours.item() - trl.item()) < 1e-10


def test_kto_gradient_signs_and_values():
    cfg = kto_cfg(beta=0.1)
    z0 = torch.tensor([[0.3]], dtype=D64)
    r = torch.tensor([[2.0]], dtype=D64, requires_grad=True)
    yes, no = torch.ones(1, 1, dtype=torch.bool), torch.zeros(1, 1, dtype=torch.bool)
    Lo.L_KTO(r, z0, yes, no, cfg).backward()
    assert abs(r.grad.item() - (-0.0248202)) < 1e-7          # desirable: raise r
    r = torch.tensor([[0.5]], dtype=D64, requires_grad=True)
    Lo.L_KTO(r, z0, no, yes, cfg).backward()
    assert abs(r.grad.item() - 0.0249975) < 1e-7             # undesirable: lower r


def test_kto_limits():
    r, D_pos, D_neg, D_ref = golden_case([0.5, 0.1])
    cfg = kto_cfg(beta=1e-9, lambda_D=1.0, lambda_U=1.33)
    z0 = Lo.z0_reference_point(r, D_ref, cfg)
    assert abs(Lo.L_KTO(r, z0, D_pos, D_neg, cfg).item() - (1.0 + 1.0 + 1.33 + 1.33) / 4 / 2) < 1e-8


def test_z0_is_detached_and_parameter_gradients_match_a_constant():
    g = torch.Generator().manual_seed(5)
    R = torch.randn(2, 12, generator=g, dtype=D64, requires_grad=True)
    R_ref = torch.randn(2, 12, generator=g, dtype=D64)
    D_pos = torch.zeros(2, 12, dtype=torch.bool); D_pos[:, :3] = True
    D_neg = torch.zeros(2, 12, dtype=torch.bool); D_neg[:, 3:6] = True
    D_ref = torch.zeros(2, 12, dtype=torch.bool); D_ref[:, 6:9] = True
    cfg = Lo.LossConfig()
    r = Lo.r_theta(R, R_ref)
    z0 = Lo.z0_reference_point(r, D_ref, cfg)
    assert not z0.requires_grad
    (g1,) = torch.autograd.grad(Lo.L_KTO(r, z0, D_pos, D_neg, cfg), R)
    r2 = Lo.r_theta(R, R_ref)
    (g2,) = torch.autograd.grad(Lo.L_KTO(r2, z0.clone(), D_pos, D_neg, cfg), R)
    assert torch.allclose(g1, g2, atol=1e-14)
    z_leaf = z0.clone().requires_grad_()              # L_KTO itself never backpropagates into z0
    Lo.L_KTO(Lo.r_theta(R, R_ref), z_leaf, D_pos, D_neg, cfg).backward()
    assert z_leaf.grad is None
    # per-scene z0 (Eq. 9) is the mean of r over that scene's D_ref
    assert torch.allclose(z0[:, 0], r.detach()[:, 6:9].mean(-1), atol=1e-12)


def test_z0_empty_reference_set_rules():
    r = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], dtype=D64)
    D_ref = torch.tensor([[1, 1, 0], [0, 0, 0]], dtype=torch.bool)
    z0 = Lo.z0_reference_point(r, D_ref, Lo.LossConfig())
    assert z0.flatten().tolist() == [1.5, 1.5]               # scene 2 falls back to the batch mean over D_ref
    z0 = Lo.z0_reference_point(r, torch.zeros_like(D_ref), Lo.LossConfig())
    assert z0.flatten().tolist() == [0.0, 0.0]               # no D_ref at all: z0 = 0
    z0 = Lo.z0_reference_point(-r, D_ref, kto_cfg(z0_clamp=True))
    assert z0.flatten().tolist() == [0.0, 0.0]               # TRL-style clamp


# ----------------------------------------------------------------------------- Stage II pieces

def test_evaluator_reward_and_clip():
    cfg = Lo.LossConfig()
    S = torch.tensor([[[1.0, 1.0, 1.0, 1.0, 1.0], [0.0, 1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 0.0, 0.0, 0.0]]], dtype=D64)
    log_im = torch.log(torch.tensor([[0.5, 0.3, 0.2]], dtype=D64))
    R = Lo.evaluator_reward(S, log_im, W, cfg)[0]
    eps = cfg.eps
    assert torch.allclose(R, torch.tensor([0.1 * math.log(0.5), 0.1 * math.log(0.3) + 0.5 * math.log(eps),
                                           0.1 * math.log(0.2) + math.log(eps)], dtype=D64), atol=1e-12)
    S = torch.tensor([[[1.0, 1.0, 0.0, 1.0, 1.0]]], dtype=D64)                # EP = 0 counts as eps in the sum
    R = Lo.evaluator_reward(S, torch.zeros(1, 1, dtype=D64), W, cfg)
    assert abs(R.item() - math.log((5 * eps + 5 + 2) / 12)) < 1e-12
    V, expert = anchors_and_expert()
    cand = V.expand(2, -1, -1, -1)
    assert torch.allclose(Lo.evaluator_imitation_score(cand, expert, cfg).exp(), Lo.imitation_target(V, expert, 1.0))
    ex = Lo.evaluator_imitation_score(cand, expert, kto_cfg(im_form="exp"))
    assert torch.allclose(ex, -Lo.trajectory_distance(cand, expert[:, None]))


def test_preference_sets_top_quarter_and_thresholds():
    K = 8
    cand = torch.zeros(1, K, 8, 3, dtype=D64)
    cand[0, :, :, 1] = torch.arange(K, dtype=D64)[:, None]                    # candidate k is k metres to the left
    expert = torch.zeros(1, 8, 3, dtype=D64)
    R_star = torch.tensor([[-0.5, -1.5, -0.8, -0.1, -3.0, -0.2, -5.0, -0.3]], dtype=D64)
    cfg = Lo.LossConfig()
    P, N, Rf = Lo.preference_sets(R_star, cand, expert, cfg)                 # keep 2 nearest: k = 0, 1
    assert P[0].nonzero().flatten().tolist() == [0] and N[0].nonzero().flatten().tolist() == [1] and not Rf.any()
    P, N, Rf = Lo.preference_sets(R_star, cand, expert, kto_cfg(top_frac=0.5))  # keep k = 0..3
    assert (P[0].nonzero().flatten().tolist(), N[0].nonzero().flatten().tolist(),
            Rf[0].nonzero().flatten().tolist()) == ([0, 3], [1], [2])
    assert not (P & N).any() and not (P & Rf).any() and not (N & Rf).any()
    P, N, Rf = Lo.preference_sets(R_star, cand, expert, kto_cfg(top_frac=1.0, set_rule="quantile"))
    assert P.sum() == 2 and N.sum() == 2 and Rf.sum() == 4


def make_stage2(K=16, B=3, seed=6):
    g = torch.Generator().manual_seed(seed)
    V = M.fan_anchors(K).double()
    expert = V[torch.randint(0, K, (B,), generator=g)] + 0.1
    out = {"R": torch.randn(B, K, generator=g, dtype=D64, requires_grad=True),
           "S_im_logits": torch.randn(B, K, generator=g, dtype=D64, requires_grad=True),
           "S_sim_logits": torch.randn(B, K, 5, generator=g, dtype=D64, requires_grad=True), "V": V}
    R_ref = (out["R"].detach() + 0.3 * torch.randn(B, K, generator=g, dtype=D64)).requires_grad_()
    cand = V.expand(B, -1, -1, -1) + 0.05 * torch.randn(B, K, 8, 3, generator=g, dtype=D64)
    S_eval = (torch.rand(B, K, 5, generator=g, dtype=D64) > 0.3).to(D64)
    S_eval[..., 2] = torch.rand(B, K, generator=g, dtype=D64)
    return out, R_ref, cand, S_eval, expert


@pytest.mark.parametrize("sup", ["reward", "reward_mse", "score", "none"])
def test_finetune_pi_ref_gets_no_gradient_and_terms_are_logged(sup):
    out, R_ref, cand, S_eval, expert = make_stage2()
    cfg = kto_cfg(top_frac=1.0, tau_high=-0.9, tau_low=-2.0, sup=sup)
    loss, t = Lo.L_finetune(out, R_ref, cand, S_eval, expert, W, cfg)
    loss.backward()
    assert R_ref.grad is None
    assert out["R"].grad is not None and out["R"].grad.abs().sum() > 0
    if sup == "score":
        assert out["S_sim_logits"].grad.abs().sum() > 0
    for k in ["loss", "L_KTO", "L_sup", "z0", "n_pos", "n_neg", "n_ref", "R_star_pos", "R_star_neg",
              "rewards_desirable", "rewards_undesirable", "margin", "frac_empty_pos", "frac_empty_neg", "frac_empty_ref"]:
        assert k in t, k
    assert t["n_pos"] + t["n_neg"] + t["n_ref"] == 3 * 16
    assert t["R_star_pos"] > -0.9 > -2.0 > t["R_star_neg"]


def test_im_ft_adds_stage_I_imitation_loss_by_hand():
    """im_ft adds im_ft x L_im (a term of Eq. (5)) with Stage I's target (softmax over the anchors of -d / tau_im),
    hand-written here; with sup none and no KTO samples it is the only gradient S_im gets."""
    out, R_ref, cand, S_eval, expert = make_stage2()
    V = out["V"]
    base = kto_cfg(top_frac=1.0, tau_high=50.0, tau_low=-50.0, sup="none", sim_ft=0.0, im_ft=0.0)  # all terms off
    loss0, t0 = Lo.L_finetune(out, R_ref, cand, S_eval, expert, W, base)
    loss1, t1 = Lo.L_finetune(out, R_ref, cand, S_eval, expert, W, kto_cfg(
        top_frac=1.0, tau_high=50.0, tau_low=-50.0, sup="none", sim_ft=0.0, im_ft=0.5))
    d = (V[None] - expert[:, None])[..., :2].norm(dim=-1).mean(-1)            # (B, K) mean xy distance
    target = torch.softmax(-d / base.tau_im, -1)
    hand = -(target * torch.log_softmax(out["S_im_logits"], -1)).sum(-1).mean()
    assert "L_im" not in t0 and t1["L_im"] == pytest.approx(hand.item(), rel=1e-12)
    assert (loss1 - loss0).item() == pytest.approx(0.5 * hand.item(), rel=1e-12)
    loss1.backward()
    assert out["S_im_logits"].grad.abs().sum() > 0 and out["S_sim_logits"].grad is None


def test_reward_mse_pulls_R_toward_the_evaluator():
    R = torch.zeros(1, 3, dtype=D64, requires_grad=True)
    R_star = torch.tensor([[-1.0, 0.0, 1.0]], dtype=D64, requires_grad=True)
    Lo.L_reward_mse(R, R_star).backward()
    assert R.grad[0, 0] > 0 and R.grad[0, 1] == 0 and R.grad[0, 2] < 0 and R_star.grad is None


def test_reward_supervision_is_cross_entropy_to_softmax_R_star():
    # hand computation: R = 0 (uniform pi_theta over 3), R* = (-1, 0, 1): pi* = e^(R*) / (e^-1 + 1 + e)
    R = torch.zeros(1, 3, dtype=D64, requires_grad=True)
    R_star = torch.tensor([[-1.0, 0.0, 1.0]], dtype=D64, requires_grad=True)
    loss = Lo.L_reward_sup(R, R_star)
    loss.backward()
    Z = math.exp(-1) + 1 + math.e
    p_star = [math.exp(-1) / Z, 1 / Z, math.e / Z]
    assert loss.item() == pytest.approx(math.log(3))              # -sum p* log(1/3)
    for k in range(3):                                              # d/dR_k = pi_theta_k - pi*_k
        assert R.grad[0, k].item() == pytest.approx(1 / 3 - p_star[k], abs=1e-12)
    assert R_star.grad is None
    # invariant to a per-scene shift of R; minimised at R = R* + c with the entropy of pi* as its value
    shifted = Lo.L_reward_sup(R_star.detach() - 7.0, R_star)
    assert shifted.item() == pytest.approx(-sum(p * math.log(p) for p in p_star), abs=1e-12)
    assert shifted.item() < loss.item()
    assert Lo.L_reward_sup(torch.tensor([[1.0, 2.0, 3.0]], dtype=D64), R_star).item() == pytest.approx(shifted.item())


@pytest.mark.parametrize("case", ["no_pos", "no_neg", "no_ref", "none_kept_split", "all_empty"])
def test_every_loss_is_finite_with_empty_sets(case):
    out, R_ref, cand, S_eval, expert = make_stage2()
    cfg = kto_cfg(top_frac=1.0)
    if case == "no_pos":
        S_eval[..., 0] = 0.0                       # every candidate collides -> D+ empty
    elif case == "no_neg":
        S_eval[:] = 1.0                            # every candidate perfect (R* = w1 log S_im > -1) -> D- empty
        cfg = kto_cfg(top_frac=1.0, tau_low=-50.0)
    elif case == "no_ref":
        cfg = kto_cfg(top_frac=1.0, tau_high=-1.0, tau_low=-1.0)
    elif case == "none_kept_split":
        cfg = kto_cfg(tau_high=50.0, tau_low=-50.0)  # everything kept lands in D_ref: no KTO samples
    elif case == "all_empty":
        cfg = kto_cfg(top_frac=1e-9, tau_high=50.0, tau_low=-50.0, z0_scope="batch")
        S_eval[:] = 1.0
    loss, t = Lo.L_finetune(out, R_ref, cand, S_eval, expert, W, cfg)
    loss.backward()
    assert math.isfinite(loss.item()) and math.isfinite(t["z0"]) and math.isfinite(t["L_KTO"])
    for k in ["R", "S_im_logits", "S_sim_logits"]:
        assert out[k].grad is None or torch.isfinite(out[k].grad).all()
    if case == "no_pos":
        assert t["n_pos"] == 0 and t["frac_empty_pos"] == 1.0 and math.isnan(t["R_star_pos"])
    if case == "no_neg":
        assert t["n_neg"] == 0
    if case == "no_ref":
        assert t["n_ref"] == 0
    if case == "none_kept_split":
        assert t["n_pos"] == t["n_neg"] == 0 and t["L_KTO"] == 0.0


def test_finetune_on_model_output_end_to_end():
    """A real EMPlan forward pass: gradients reach the scorer head, none reach the frozen reference."""
    torch.manual_seed(0)
    cfg = M.ModelConfig(input_mode="bev", n_anchors=32)
    V = M.fan_anchors(32)
    pol, ref = M.build_model(cfg, V), M.build_model(cfg, V)
    ref.load_state_dict(pol.state_dict())
    for p in ref.parameters():
        p.requires_grad_(False)
    batch = {"bev": torch.randint(0, 7, (2, *cfg.bev_hw)), "status": torch.randn(2, 8)}
    out = pol(batch)
    with torch.no_grad():
        R_ref = ref(batch)["R"]
    S_eval = torch.ones(2, 32, 5)
    S_eval[:, ::3, 0] = 0.0
    loss, t = Lo.L_finetune(out, R_ref, out["V_hat"], S_eval, V[[0, 5]], cfg.w, Lo.LossConfig())
    loss.backward()
    assert abs(t["z0"]) < 1e-6                     # pi_theta = pi_ref at the start: r = 0
    assert pol.scorer_head[-1].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in ref.parameters())


@pytest.mark.parametrize("heads", ["im", "rules"])
def test_sup_heads_detaches_one_group_of_heads_from_reward_supervision(heads):
    """sup_heads im / rules: the R that reward supervision sees equals the model's R (Eq. 6 on a real forward pass),
    but its gradient reaches only S_im (im) or only the rule heads (rules); with sup_heads all both move."""
    torch.manual_seed(0)
    cfg = M.ModelConfig(input_mode="bev", n_anchors=32)
    V = M.fan_anchors(32)
    pol = M.build_model(cfg, V)
    out = pol({"bev": torch.randint(0, 7, (2, *cfg.bev_hw)), "status": torch.randn(2, 8)})
    for k in ("S_im_logits", "S_sim_logits"):
        out[k].retain_grad()
    R_star = torch.randn(2, 32)
    grads = {}
    for h in ("all", heads):
        lc = Lo.LossConfig(sup_heads=h)
        R = Lo.R_supervised(out, cfg.w, lc)
        assert torch.allclose(R, out["R"], atol=1e-6)
        out["S_im_logits"].grad, out["S_sim_logits"].grad = None, None
        Lo.L_reward_sup(R, R_star).backward(retain_graph=True)
        grads[h] = {k: 0.0 if out[k].grad is None else out[k].grad.abs().sum().item()   # None: nothing reached it
                    for k in ("S_im_logits", "S_sim_logits")}
    assert grads["all"]["S_im_logits"] > 0 and grads["all"]["S_sim_logits"] > 0
    dead, alive = ("S_sim_logits", "S_im_logits") if heads == "im" else ("S_im_logits", "S_sim_logits")
    assert grads[heads][dead] == 0.0
    assert grads[heads][alive] == pytest.approx(grads["all"][alive], rel=1e-5)


def test_ep_bce_replaces_only_the_ep_column():
    """ep_bce: the EP term is BCE, whose minimiser over p for a soft target t is p = t (the focal loss's is not);
    the other four heads keep the focal loss."""
    torch.manual_seed(0)
    logits, target = torch.randn(2, 6, 5, dtype=D64), torch.rand(2, 6, 5, dtype=D64)
    target[..., :2] = 1.0                                                    # Mask_EP keeps every EP entry
    _, focal = Lo.L_sim(logits, target, Lo.LossConfig())
    _, mixed = Lo.L_sim(logits, target, Lo.LossConfig(ep_bce=True))
    bce = F.binary_cross_entropy_with_logits(logits[..., 2], target[..., 2])
    assert torch.allclose(mixed[[0, 1, 3, 4]], focal[[0, 1, 3, 4]]) and torch.allclose(mixed[2], bce)
    x = torch.zeros(1, 1, 5, dtype=D64, requires_grad=True)                  # gradient 0 exactly at logit(t)
    t = torch.tensor([[[1.0, 1.0, 0.7, 1.0, 1.0]]], dtype=D64)
    with torch.no_grad():
        x[..., 2] = math.log(0.7 / 0.3)
    Lo.L_sim(x, t, Lo.LossConfig(ep_bce=True))[1][2].backward()
    assert abs(x.grad[0, 0, 2].item()) < 1e-12
