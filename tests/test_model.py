"""model.py against hand-computed values and invariants (random tensors; no data.py).   python -m pytest -q tests/test_model.py"""
import dataclasses
import math
import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import model as M  # noqa: E402

B = 2


def make_batch(cfg: M.ModelConfig, b: int = B, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    H, W = cfg.image_hw
    return {"camera": torch.rand(b, 3, H, W, generator=g),
            "bev": torch.randint(0, cfg.n_bev_classes, (b, *cfg.bev_hw), generator=g),
            "status": torch.randn(b, 8, generator=g)}


@pytest.fixture(scope="module")
def small():
    torch.manual_seed(0)
    cfg = M.ModelConfig(n_anchors=32)
    return cfg, M.build_model(cfg, M.fan_anchors(32)).eval()


def test_fourier_encoding_exact_values():
    # Eq. (1): Gamma(v) = [v, sin(pi v), cos(pi v), sin(2 pi v), cos(2 pi v)] for L = 2, written out by hand
    V = torch.tensor([[[0.5, -0.25, 1.0]]], dtype=torch.float64)               # (N=1, T=1, 3)
    s = math.sqrt(0.5)
    expected = [0.5, -0.25, 1.0,
                1.0, -s, 0.0,     0.0, s, -1.0,        # k = 0: sin(pi v), cos(pi v)
                0.0, -1.0, 0.0,   -1.0, 0.0, 1.0]      # k = 1: sin(2 pi v), cos(2 pi v)
    got = M.fourier_encode(V, L=2)
    assert got.shape == (1, 1, 3 + 6 * 2)
    assert torch.allclose(got[0, 0], torch.tensor(expected, dtype=torch.float64), atol=1e-12)


def test_fourier_encoding_shape():
    V = torch.randn(256, 8, 3)
    for L in (1, 4, 6):
        assert M.fourier_encode(V, L).shape == (256, 8, 3 + 6 * L)


def test_normalise_maps_anchor_range_to_unit_interval(small):
    _, m = small
    Vn = M.normalise(m.V, m.V_lo, m.V_hi)
    assert torch.allclose(Vn.flatten(0, 1).min(0).values, -torch.ones(3), atol=1e-5)
    assert torch.allclose(Vn.flatten(0, 1).max(0).values, torch.ones(3), atol=1e-5)


@pytest.mark.parametrize("mode", ["camera", "bev"])
def test_emplan_output_shapes(mode):
    cfg = M.ModelConfig(input_mode=mode, n_anchors=16)
    m = M.build_model(cfg, M.fan_anchors(16))
    out = m(make_batch(cfg))
    assert out["V_hat"].shape == (B, 16, 8, 3)
    assert out["S_im_logits"].shape == (B, 16)
    assert out["S_sim_logits"].shape == (B, 16, 5)
    assert out["R"].shape == (B, 16)
    assert out["bev_logits"].shape == (B, 7, *cfg.bev_hw)
    assert out["V"].shape == (16, 8, 3)
    assert m.plan(make_batch(cfg)).shape == (B, 8, 3)
    n_par = sum(p.numel() for p in m.parameters())
    assert 2e5 < n_par < 2.5e6, n_par  # the CPU-sized default stays small


def test_refined_equals_anchor_when_offset_is_zero(small):
    cfg, m = small
    batch = make_batch(cfg)
    with torch.no_grad():
        assert torch.equal(m(batch)["V_hat"], m.V.expand(B, -1, -1, -1))     # zero-initialised last layer
        m.offset_head[-1].bias.fill_(0.1)                                    # a non-zero offset moves them
        assert not torch.allclose(m(batch)["V_hat"], m.V.expand(B, -1, -1, -1))
        assert torch.allclose(m(batch)["V_hat"] - m.V, torch.full((B, 32, 8, 3), 0.1), atol=1e-6)  # Eq. (3)
        m.offset_head[-1].bias.zero_()
    m2 = M.build_model(dataclasses.replace(cfg, use_offset=False), M.fan_anchors(32))
    assert m2.offset_head is None
    assert torch.equal(m2(batch)["V_hat"], m2.V.expand(B, -1, -1, -1))


def test_reward_aggregation_value_and_log_space_property():
    w = (0.1, 0.5, 0.5, 1.0)
    S = torch.tensor([[[0.9, 0.8, 0.5, 1.0, 1.0]]], dtype=torch.float64)        # NC, DAC, EP, TTC, C
    R = M.reward_R(torch.log(torch.tensor([[0.2]], dtype=torch.float64)), S.log(), w)
    hand = 0.1 * math.log(0.2) + 0.5 * math.log(0.9) + 0.5 * math.log(0.8) + math.log((2.5 + 5 + 2) / 12)
    assert abs(R.item() - hand) < 1e-12
    # S_NC -> 0: R falls by 0.5 log(S_NC) without bound, and perfect EP/TTC/C cannot compensate
    log_im = torch.zeros(1, 3, dtype=torch.float64)
    S = torch.tensor([[[1.0, 1.0, 0.2, 1e-9, 1.0],      # safe, slow, TTC violated, comfortable
                       [1e-3, 1.0, 1.0, 1.0, 1.0],      # near-certain collision, perfect progress/TTC/comfort
                       [1.0, 1e-3, 1.0, 1.0, 1.0]]],    # near-certain off-road
                     dtype=torch.float64)
    R = M.reward_R(log_im, S.log(), w)[0]
    assert R[1] < R[0] - 2 and R[2] < R[0] - 2
    linear = (torch.tensor([0.5, 0.5, 1.0], dtype=torch.float64) *
              torch.stack([S[0, :, 0], S[0, :, 1], (5 * S[0, :, 2] + 5 * S[0, :, 3] + 2 * S[0, :, 4]) / 12], -1)).sum(-1)
    assert linear[1] > linear[0]          # ... whereas a weighted sum would prefer the colliding trajectory
    nc = torch.tensor([1.0, 1e-2, 1e-4, 1e-8], dtype=torch.float64)
    S = torch.ones(1, 4, 5, dtype=torch.float64)
    S[0, :, 0] = nc
    R = M.reward_R(torch.zeros(1, 4, dtype=torch.float64), S.log(), w)[0]
    assert torch.allclose(R, 0.5 * nc.log(), atol=1e-12)                      # unbounded: no floor in the model's R
    # far in the tail (all of EP, TTC, C ~ e^-200) the logsumexp form stays finite and exact
    tail = M.reward_R(torch.zeros(1, 1, dtype=torch.float64), torch.tensor([[[0.0, 0.0, -200.0, -200.0, -200.0]]],
                                                                           dtype=torch.float64), w)
    assert abs(tail.item() - (-200.0)) < 1e-9
    # the evaluator's clip: log 0 -> log(eps)
    assert M.clip_log(torch.tensor([0.0, 0.5]), 1e-3).tolist() == pytest.approx([math.log(1e-3), math.log(0.5)])


def test_pi_theta_sums_to_one(small):
    cfg, m = small
    pi = M.pi_theta(m(make_batch(cfg))["R"])
    assert torch.allclose(pi.sum(-1), torch.ones(B), atol=1e-6)
    assert (pi > 0).all()


def test_model_reward_matches_formula_on_its_own_heads(small):
    cfg, m = small
    out = m(make_batch(cfg))
    log_im = out["S_im_logits"].log_softmax(-1)
    S = out["S_sim_logits"].sigmoid()
    hand = (0.1 * log_im + 0.5 * S[..., 0].log() + 0.5 * S[..., 1].log()
            + ((5 * S[..., 2] + 5 * S[..., 3] + 2 * S[..., 4]) / 12).log())
    assert torch.allclose(out["R"], hand, atol=1e-5)


def test_plan_returns_refined_trajectory_of_argmax_reward(small):
    cfg, m = small
    batch = make_batch(cfg)
    with torch.no_grad():
        m.offset_head[-1].bias.normal_()   # distinct refined trajectories
        out = m(batch)
        plan = m.plan(batch)
        m.offset_head[-1].bias.zero_()
    for b in range(B):
        assert torch.equal(plan[b], out["V_hat"][b, out["R"][b].argmax()])


@pytest.mark.parametrize("self_attn", [False, True])
def test_anchor_self_attention_flag(self_attn):
    """Without anchor self-attention an anchor's scores do not depend on the other anchors; with it they do."""
    torch.manual_seed(0)
    cfg = M.ModelConfig(input_mode="bev", n_anchors=8, anchor_self_attn=self_attn)
    m = M.build_model(cfg, M.fan_anchors(8)).eval()
    batch = make_batch(cfg, b=1)
    with torch.no_grad():
        a = m(batch)["S_sim_logits"][0, 1:]
        m.V[0] = 0.5 * (m.V[0] + m.V[1])  # move anchor 0 inside the normalisation range
        b = m(batch)["S_sim_logits"][0, 1:]
    assert torch.allclose(a, b, atol=1e-6) != self_attn


def test_dense_scorer_variant():
    cfg = M.ModelConfig(input_mode="bev", n_anchors=8192, use_offset=False, anchor_self_attn=False)
    m = M.build_model(cfg, M.fan_anchors(8192)).eval()
    with torch.no_grad():
        out = m(make_batch(cfg, b=1))
    assert out["R"].shape == (1, 8192) and torch.isfinite(out["R"]).all()
    assert torch.equal(out["V_hat"][0], m.V)  # Hydra-MDP-like: no regression, the vocabulary itself


def test_single_mode_and_ego_mlp_variants():
    cfg = M.ModelConfig(variant="single")
    m = M.build_model(cfg)
    out = m(make_batch(cfg))
    assert out["trajectory"].shape == (B, 8, 3) and out["bev_logits"].shape == (B, 7, *cfg.bev_hw)
    cfg = M.ModelConfig(variant="ego_mlp")
    m = M.build_model(cfg)
    assert m(make_batch(cfg))["trajectory"].shape == (B, 8, 3)
    # NAVSIM EgoStatusMLP: Linear(8,512), 2 x Linear(512,512), Linear(512,24)
    assert sum(p.numel() for p in m.parameters()) == (8 * 512 + 512) + 2 * (512 * 512 + 512) + (512 * 24 + 24)
    batch = make_batch(cfg)
    batch["camera"] = batch["camera"] * 0 + 1  # the ego MLP ignores the sensors
    assert torch.equal(m(batch)["trajectory"], m(make_batch(cfg))["trajectory"])


def test_bad_config_fails_loudly():
    with pytest.raises(AssertionError, match="anchors"):
        M.build_model(M.ModelConfig(n_anchors=64), M.fan_anchors(32))
    with pytest.raises(ValueError, match="variant"):
        M.build_model(M.ModelConfig(variant="vadv2"), M.fan_anchors(256))
    with pytest.raises(ValueError, match="input_mode"):
        M.build_model(M.ModelConfig(input_mode="lidar"), M.fan_anchors(256))


def test_gradients_reach_every_part():
    cfg = M.ModelConfig(n_anchors=16)
    m = M.build_model(cfg, M.fan_anchors(16))
    out = m(make_batch(cfg))
    (out["R"].mean() + out["V_hat"].mean() + out["bev_logits"].mean()).backward()
    for name in ["perception.backbone.0.0.weight", "perception.bev_queries", "perception.env_pos",
                 "anchor_mlp.0.weight", "ego_enc.weight", "decoder.0.cross_attn.q.weight",
                 "offset_head.2.weight", "scorer_head.2.weight"]:
        g = dict(m.named_parameters())[name].grad
        assert g is not None and g.abs().sum() > 0, name


def test_cli_round_trip_and_latency_smoke():
    cfg = M.parse_config(M.Config, ["--model.n_anchors", "128", "--model.use_offset", "false", "--model.image_hw",
                                    "32", "128", "--model.input_mode", "bev", "--latency"]).model
    assert (cfg.n_anchors, cfg.use_offset, cfg.image_hw, cfg.input_mode) == (128, False, (32, 128), "bev")
    table = M.latency_table(M.ModelConfig(), "cpu", repeats=1, warmup=0)
    rows = [line for line in table.splitlines() if line.startswith("| EMPlan") or line.startswith("| Dense")]
    assert len(rows) == 4 and "| 1.00 |" in rows[1]


# ----------------------------------------------------------------------------- the scorer's view of the trajectory

def test_box_points_are_the_scorer_box():
    """Centre 1.461 m ahead of the rear axle, corners +-2.588 m along and +-1.1485 m across the heading (Pacifica)."""
    traj = torch.tensor([[[10.0, 2.0, math.pi / 2]]])                      # (1, 1, 3): heading left
    pts = M.box_points(traj)[0, 0]                                           # (5, 2)
    assert torch.allclose(pts[0], torch.tensor([10.0, 2.0 + 1.461]), atol=1e-6)
    corners = {(round(x, 3), round(y, 3)) for x, y in pts[1:].tolist()}
    want = {(round(10 + a * 1.1485, 3), round(2 + 1.461 + b * 2.588, 3)) for a in (-1, 1) for b in (-1, 1)}
    assert corners == want


def test_sample_bev_reads_the_raster_where_the_world_drew_it():
    """Against world.render_bev: a box rasterised at (x, y) is read back at (x, y) and not at (x, -y) (the left /
    right convention), for off-centre points in both halves; outside the map the sample is zero."""
    import world
    res, hw = 0.5, (64, 128)
    for x, y in ((12.0, 9.0), (20.0, -14.0), (5.5, 3.25)):
        box = np.array([[x, y, 0.3, 4.0, 2.0, 0.0, 0.0]])
        bev = world.render_bev([], [], [], [], box, ["vehicle"], hw, res)    # (64, 128) classes
        onehot = torch.nn.functional.one_hot(torch.from_numpy(bev.astype(np.int64)), 7).permute(2, 0, 1)[None].float()
        got = M.sample_bev(onehot, torch.tensor([[[x, y], [x, -y], [40.0, 0.0]]]), (hw[0] * res, hw[1] * res))[0]
        assert got[0, 5] == 1.0 and got[1, 5] == 0.0 and got[2].sum() == 0.0, (x, y, got)


@pytest.mark.parametrize("flags", [dict(score_refined=True, traj_bev=False), dict(score_refined=False, traj_bev=True),
                                   dict(score_refined=True, traj_bev=True), dict(score_refined=False, traj_bev=False)])
def test_scorer_sees_the_trajectory_it_scores(flags):
    """With score_refined / traj_bev the scores depend on the trajectories passed as `scored` (and by default on this
    pass's refined V_hat); the paper's parallel heads ignore them. The offsets never depend on `scored`."""
    torch.manual_seed(0)
    cfg = M.ModelConfig(n_anchors=16, d_model=32, n_heads=2, n_layers=1, d_ffn=64, cnn_channels=(8, 16, 16, 32),
                        **flags)
    m = M.build_model(cfg, M.fan_anchors(16)).eval()
    batch = make_batch(cfg, 2)
    base = m(batch)
    moved = dict(batch, scored=base["V_hat"] + torch.tensor([0.0, 3.0, 0.2]))
    out = m(moved)
    assert torch.equal(out["V_hat"], base["V_hat"])
    assert torch.equal(m(dict(batch, scored=base["V_hat"]))["S_sim_logits"], base["S_sim_logits"])
    changed = not torch.allclose(out["S_sim_logits"], base["S_sim_logits"])
    assert changed == (flags["score_refined"] or flags["traj_bev"]), flags


@pytest.mark.parametrize("mode", ["camera", "bev"])
def test_past_frame_input_is_read_only_when_asked(mode):
    """--data.past_frame: the frame 0.5 s earlier enters the perception stem beside the current one. With the flag the
    output changes when only the past frame changes; without it the past frame is ignored; a flagged model given no
    past frame stops with a clear error."""
    key = "camera" if mode == "camera" else "bev"
    for past_frame in (True, False):
        torch.manual_seed(0)
        cfg = M.ModelConfig(input_mode=mode, n_anchors=16, past_frame=past_frame)
        m = M.build_model(cfg, M.fan_anchors(16)).eval()
        batch, other = make_batch(cfg, seed=1), make_batch(cfg, seed=2)
        a = m({**batch, "past_" + key: batch[key]})["R"]
        b = m({**batch, "past_" + key: other[key]})["R"]
        assert (not torch.allclose(a, b)) == past_frame, (mode, past_frame)
    with pytest.raises(ValueError, match="past_frame"):
        m_past = M.build_model(M.ModelConfig(input_mode=mode, n_anchors=16, past_frame=True), M.fan_anchors(16))
        m_past(make_batch(cfg))
