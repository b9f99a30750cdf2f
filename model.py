"""EMPlan network (paper Sec. III-A, Fig. 2): perception -> scene tokens E_env; trajectory decoder -> V_hat, S_im, S_sim, R.

    python model.py --latency                   # latency / parameter table (paper Tables II and V) on this machine
    python model.py --latency --preset paper    # the same with the paper's sizes (d_model 256, 256 x 1024 images)
    python model.py --model.d_model 64          # parameters of one configuration

Perception: a small ResNet-style CNN on the stitched camera strip (the paper's V2-99 is out of reach offline), then a
view transform in which one learnable query per coarse BEV cell cross-attends to all image tokens (a BEVFormer-style
transform without deformable sampling or camera geometry). The coarse BEV grid plus learnable positional embeddings
gives the scene tokens E_env; a transposed-conv upsampling of it (TransFuser's top-down path) gives the fine BEV grid
that feeds the 7-class segmentation head. input_mode="bev" encodes the one-hot ground-truth BEV raster instead.
Variants: "emplan" (the paper), "single" (TransFuser-like: same perception, one trajectory), "ego_mlp" (NAVSIM's
EgoStatusMLP). The Hydra-MDP-like dense scorer is "emplan" with n_anchors=8192, use_offset=False,
anchor_self_attn=False (cross-attention only, linear in N: self-attention over 8,192 tokens is quadratic) and the
scorer head on the planning token alone (score_refined=False, traj_bev=False), as Hydra-MDP's.
"""
import dataclasses
import math
import statistics
import time
from dataclasses import dataclass
from typing import Dict, List, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from config import arg, nested, parse_config


@dataclass
class ModelConfig:
    input_mode: str = arg("camera", "camera: stitched camera strip | bev: encode the ground-truth BEV raster "
                                    "(perception GT)", choices=("camera", "bev"))
    variant: str = arg("emplan", "emplan (paper) | single (TransFuser-like, one trajectory) | ego_mlp (NAVSIM "
                                 "EgoStatusMLP)", choices=("emplan", "single", "ego_mlp"))
    n_anchors: int = arg(256, "number of anchors N (paper 256; Table V 128/256/512; Hydra-MDP 8192)", lo=1)
    use_offset: bool = arg(True, "offset head of Eq. (3) (paper: on; Table IV 'offset off' row)")
    anchor_self_attn: bool = arg(True, "self-attention among planning tokens in the decoder (paper silent; WoTE on)")
    score_refined: bool = arg(False, "ours (--recipe ours): the scorer head also reads the Fourier encoding of the "
                                     "trajectory it scores, added to the planning token; false = the paper's scorer "
                                     "head, in parallel with the offset head on E_plan_hat alone (Sec. III-A)")
    traj_bev: bool = arg(False, "ours (--recipe ours): the scorer head also reads the BEV along the trajectory it "
                                "scores (fine BEV features and segmentation probabilities at the ego box centre and "
                                "corners of its 8 poses); false = the paper's scorer head on E_plan_hat alone")
    d_model: int = arg(128, "token width (paper silent; TransFuser/WoTE 256; 128 keeps CPU training cheap)", lo=1)
    n_heads: int = arg(4, "attention heads (paper silent; TransFuser 8)", lo=1)
    n_layers: int = arg(2, "Planning Transformer decoder layers of Eq. (2) (paper silent; TransFuser/WoTE 3)", lo=1)
    d_ffn: int = arg(256, "decoder feed-forward width (paper silent; TransFuser 1024)", lo=1)
    L: int = arg(6, "Fourier bands of Eq. (1): Gamma in R^(3+6L) per pose (paper silent; Hydra-MDP nerf.py 6)", lo=0)
    T: int = arg(8, "poses per trajectory (paper: 8 at 2 Hz, 4 s; the data and the scorer fix it)", lo=8, hi=8)
    image_hw: Tuple[int, int] = arg((64, 256), "camera strip height, width (paper 256 x 1024; must match the data)",
                                    lo=1)
    bev_hw: Tuple[int, int] = arg((64, 128), "BEV raster rows (forward) x cols (lateral) (NAVSIM 128 x 256; must "
                                             "match the data)", lo=1)
    bev_res: float = arg(0.5, "m per BEV pixel (TransFuser 0.25; must match the data)", positive=True)
    past_frame: bool = arg(False, "also read the camera strip / BEV 0.5 s earlier, stacked on the input channels "
                                  "(early fusion; ours, the paper's input is one frame; follows --data.past_frame)")
    n_bev_classes: int = arg(7, "BEV semantic classes (TransFuser's 7, what the data's raster holds)", choices=(7,))
    cnn_channels: Tuple[int, ...] = arg((24, 48, 96, 128), "ResNet-style stem + 3 stride-2 stages (paper: V2-99)",
                                        lo=1, length=4)
    img_tokens_hw: Tuple[int, int] = arg((4, 16), "image token grid the backbone is pooled to (TransFuser 8 x 32)",
                                         lo=1)
    env_hw: Tuple[int, int] = arg((8, 16), "coarse BEV grid -> scene tokens E_env (TransFuser 8 x 8 = 64 tokens)",
                                  lo=1)
    bev_fine_up: int = arg(1, "fine BEV grid = env_hw x 2^bev_fine_up, feeds the segmentation head", lo=0)
    view_layers: int = arg(1, "cross-attention layers of the BEV queries over the image tokens", lo=1)
    w: Tuple[float, ...] = arg((0.1, 0.5, 0.5, 1.0), "reward weights w1..w4 of Eq. (6), for the model's R and the "
                                                     "evaluator's R* (paper Sec. IV-A)", lo=0.0, length=4)
    ego_hidden: int = arg(512, "ego_mlp hidden width (NAVSIM hidden_layer_dim 512)", lo=1)

    def check(self) -> List[str]:
        return [f"d_model {self.d_model} must be divisible by n_heads {self.n_heads}"] \
            if self.d_model % self.n_heads else []


# "paper": the paper's image size; the widths it does not state follow TransFuser / WoTE (d 256, 8 heads, 3 layers)
PRESETS = {
    "cpu": {},
    "paper": dict(d_model=256, n_heads=8, n_layers=3, d_ffn=1024, image_hw=(256, 1024), bev_hw=(128, 256),
                  cnn_channels=(64, 128, 256, 512), img_tokens_hw=(8, 32), env_hw=(8, 16), bev_fine_up=2),
}


# ----------------------------------------------------------------------------- perception

class BasicBlock(nn.Module):
    """ResNet basic block: conv3x3-BN-ReLU-conv3x3-BN + (projected) shortcut, ReLU."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.short = nn.Identity() if (cin == cout and stride == 1) else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + self.short(x))


def conv_bn_relu(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class Attention(nn.Module):
    """Multi-head scaled dot-product attention with separate q, k, v projections (cheaper backward than
    nn.MultiheadAttention's packed projection on CPU)."""

    def __init__(self, d: int, n_heads: int):
        super().__init__()
        assert d % n_heads == 0, "d_model must be divisible by n_heads"
        self.h = n_heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def forward(self, x: Tensor, mem: Tensor) -> Tensor:  # x (B, Nq, d), mem (B, Nk, d)
        B, Nq, d = x.shape
        q = self.q(x).view(B, Nq, self.h, -1).transpose(1, 2)                 # (B, h, Nq, d/h)
        k = self.k(mem).view(B, mem.shape[1], self.h, -1).transpose(1, 2)     # (B, h, Nk, d/h)
        v = self.v(mem).view(B, mem.shape[1], self.h, -1).transpose(1, 2)     # (B, h, Nk, d/h)
        y = F.scaled_dot_product_attention(q, k, v)                          # (B, h, Nq, d/h)
        return self.o(y.transpose(1, 2).reshape(B, Nq, d))                   # (B, Nq, d)


class DecoderLayer(nn.Module):
    """Post-norm transformer decoder layer (as nn.TransformerDecoderLayer, dropout 0), self-attention optional."""

    def __init__(self, d: int, n_heads: int, d_ffn: int, self_attn: bool = True):
        super().__init__()
        self.self_attn = Attention(d, n_heads) if self_attn else None
        self.cross_attn = Attention(d, n_heads)
        self.ffn = nn.Sequential(nn.Linear(d, d_ffn), nn.ReLU(), nn.Linear(d_ffn, d))
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(self, q: Tensor, kv: Tensor) -> Tensor:  # q (B, Nq, d), kv (B, Nk, d)
        if self.self_attn is not None:
            q = self.norm1(q + self.self_attn(q, q))
        q = self.norm2(q + self.cross_attn(q, kv))
        return self.norm3(q + self.ffn(q))


def mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(), nn.Linear(hidden, cout))


class Perception(nn.Module):
    """Observation -> (E_env (B, n_env, d) scene tokens, bev_logits (B, 7, Hb, Wb)).
    Coarse BEV grid (env_hw): learnable BEV queries cross-attend to the image tokens (camera) or a strided CNN encodes
    the one-hot GT raster (bev); + learnable positional embeddings -> E_env. Fine BEV grid: transposed-conv upsampling
    of the coarse grid (x 2^bev_fine_up, a TransFuser-style top-down path) -> segmentation head."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d, c = cfg.d_model, cfg.cnn_channels
        self.cfg, n_env = cfg, cfg.env_hw[0] * cfg.env_hw[1]
        if cfg.input_mode == "camera":
            # image backbone: stem (stride 2) + stride-2 basic blocks, pooled to a fixed token grid
            frames = 2 if cfg.past_frame else 1                             # stacked on the channels: 3 per frame
            blocks = [conv_bn_relu(3 * frames, c[0], 2)] + [BasicBlock(c[i], c[i + 1], 2) for i in range(len(c) - 1)]
            self.backbone = nn.Sequential(*blocks, nn.AdaptiveAvgPool2d(cfg.img_tokens_hw), nn.Conv2d(c[-1], d, 1))
            n_img = cfg.img_tokens_hw[0] * cfg.img_tokens_hw[1]
            self.img_pos = nn.Parameter(0.02 * torch.randn(1, n_img, d))
            # view transform: one learnable query per coarse BEV cell cross-attends to all image tokens
            self.bev_queries = nn.Parameter(0.02 * torch.randn(1, n_env, d))
            self.view = nn.ModuleList(DecoderLayer(d, cfg.n_heads, cfg.d_ffn, self_attn=False)
                                      for _ in range(cfg.view_layers))
        elif cfg.input_mode == "bev":
            # one-hot GT raster -> stride-2 CNN -> coarse grid
            frames = 2 if cfg.past_frame else 1                             # one-hot per frame
            self.bev_encoder = nn.Sequential(conv_bn_relu(cfg.n_bev_classes * frames, c[0], 2), BasicBlock(c[0], c[1], 2),
                                             BasicBlock(c[1], d, 2), nn.AdaptiveAvgPool2d(cfg.env_hw))
        else:
            raise ValueError(f"input_mode must be 'camera' or 'bev', got {cfg.input_mode!r}")
        self.env_pos = nn.Parameter(0.02 * torch.randn(1, n_env, d))  # learnable positional embeddings of E_env
        # fine scale: upsample the coarse grid, then the TransFuser segmentation head (conv3x3-ReLU-conv1x1-upsample)
        ups, ch = [], d
        for _ in range(cfg.bev_fine_up):
            ups += [nn.ConvTranspose2d(ch, 64, 2, 2, bias=False), nn.BatchNorm2d(64), nn.ReLU()]
            ch = 64
        self.fine = nn.Sequential(*ups)
        self.seg_head = nn.Sequential(nn.Conv2d(ch, 32, 3, 1, 1), nn.ReLU(), nn.Conv2d(32, cfg.n_bev_classes, 1))

    def forward(self, batch: Dict[str, Tensor]) -> Tuple[Tensor, Tensor]:
        cfg = self.cfg
        key = "camera" if cfg.input_mode == "camera" else "bev"
        if cfg.past_frame and "past_" + key not in batch:
            raise ValueError(f"this model reads the {key} 0.5 s earlier too (--data.past_frame), and the data has "
                             "none: build a cache with --data.past_frame true")
        if cfg.input_mode == "camera":
            img = batch["camera"]                                           # (B, 3, H, W) in [0, 1]
            if cfg.past_frame:
                img = torch.cat([img, batch["past_camera"]], 1)             # (B, 6, H, W)
            B = img.shape[0]
            tok = self.backbone(img).flatten(2).transpose(1, 2) + self.img_pos   # (B, n_img, d)
            q = self.bev_queries.expand(B, -1, -1)                          # (B, n_env, d)
            for layer in self.view:
                q = layer(q, tok)
            coarse = q.transpose(1, 2).reshape(B, -1, *cfg.env_hw)         # (B, d, Hc, Wc)
        else:
            onehot = F.one_hot(batch["bev"].long(), cfg.n_bev_classes)      # (B, Hb, Wb, 7)
            if cfg.past_frame:
                past = F.one_hot(batch["past_bev"].long(), cfg.n_bev_classes)
                onehot = torch.cat([onehot, past], -1)                      # (B, Hb, Wb, 14)
            coarse = self.bev_encoder(onehot.permute(0, 3, 1, 2).float())   # (B, d, Hc, Wc)
        fine = self.fine(coarse)                                            # (B, 64, Hf, Wf)
        bev_logits = F.interpolate(self.seg_head(fine), size=tuple(cfg.bev_hw), mode="bilinear",
                                   align_corners=False)                    # (B, 7, Hb, Wb)
        E_env = coarse.flatten(2).transpose(1, 2) + self.env_pos            # (B, n_env, d)
        return E_env, bev_logits, fine


# ----------------------------------------------------------------------------- trajectory decoder

# Eq. (1a)-(1b): Gamma(V) = [V, phi_0(V), ..., phi_{L-1}(V)],  phi_k(V) = [sin(2^k pi V), cos(2^k pi V)]
def fourier_encode(V: Tensor, L: int) -> Tensor:
    """(..., 3) -> (..., 3 + 6L); V already normalised to about [-1, 1]."""
    feats = [V]
    for k in range(L):
        feats += [torch.sin(2 ** k * math.pi * V), torch.cos(2 ** k * math.pi * V)]
    return torch.cat(feats, dim=-1)


def normalise(V: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Map each coordinate (x, y, heading) from the anchor set's range [lo, hi] to [-1, 1]. V (..., 3)."""
    return 2 * (V - lo) / (hi - lo) - 1


# The ego box in the rear-axle frame, as scorer.py scores it (nuPlan's Pacifica): box centre ahead of the rear axle,
# half length, half width (m).
EGO_BOX = (1.461, 2.588, 1.1485)


def box_points(traj: Tensor) -> Tensor:
    """Box centre and the four corners of every pose: traj (..., T, 3) rear-axle poses -> (..., T, 5, 2) (x, y)."""
    c, hl, hw = EGO_BOX
    cos, sin = traj[..., 2].cos(), traj[..., 2].sin()                          # (..., T)
    fwd, left = torch.stack([cos, sin], -1), torch.stack([-sin, cos], -1)       # (..., T, 2)
    centre = traj[..., :2] + c * fwd
    corners = [centre + a * hl * fwd + b * hw * left for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return torch.stack([centre] + corners, -2)                                 # (..., T, 5, 2)


def sample_bev(fmap: Tensor, pts: Tensor, extent: Tuple[float, float]) -> Tensor:
    """Bilinear samples of a BEV map at metric points of the rear-axle frame (zero outside the map). fmap (B, C, H, W)
    with rows = forward from x = 0 and columns = lateral, left of the centre column positive (world.render_bev);
    pts (B, M, 2) x, y in m; extent = (forward, lateral) size of the map in m -> (B, M, C)."""
    gx = pts[..., 1] / (extent[1] / 2)                                         # lateral -> [-1, 1] over the columns
    gy = 2 * pts[..., 0] / extent[0] - 1                                       # forward -> [-1, 1] over the rows
    grid = torch.stack([gx, gy], -1)[:, :, None]                               # (B, M, 1, 2)
    return F.grid_sample(fmap, grid, align_corners=False)[..., 0].transpose(1, 2)   # (B, M, C)


# Eq. (6): R(x,y) = w1 log S_im + w2 log S_NC + w3 log S_DAC + w4 log((5 S_EP + 5 S_TTC + 2 S_C) / 12)
def reward_R(log_S_im: Tensor, log_S_sim: Tensor, w=(0.1, 0.5, 0.5, 1.0)) -> Tensor:
    """Eq. (6) in log space. log_S_im (B, N); log_S_sim (B, N, 5) = log of S_NC, S_DAC, S_EP, S_TTC, S_C -> R (B, N).
    The PDMS-shaped sum is a logsumexp, so nothing underflows. The model passes exact log-softmax / log-sigmoid
    values (no clip, no dead gradients); the evaluator's scores are exactly 0 on failures, so Stage II passes
    clip_log(S, eps) for them."""
    lNC, lDAC, lEP, lTTC, lC = log_S_sim.unbind(-1)                            # each (B, N)
    log_pdm = torch.logsumexp(torch.stack([lEP + math.log(5), lTTC + math.log(5), lC + math.log(2)], -1), -1) \
        - math.log(12)                                                         # log((5 EP + 5 TTC + 2 C) / 12)
    return w[0] * log_S_im + w[1] * lNC + w[2] * lDAC + w[3] * log_pdm


def reward_from_logits(S_im_logits: Tensor, S_sim_logits: Tensor, w=(0.1, 0.5, 0.5, 1.0)) -> Tensor:
    """Eq. (6) on the scorer head's logits: log S_im = log-softmax over the N candidates (B, N), log S_sim =
    log-sigmoid (B, N, 5) -> R (B, N). The policy's R (EMPlan.decode) and the R that reward supervision trains
    (losses.R_supervised, which may pass one group of logits detached)."""
    return reward_R(S_im_logits.log_softmax(-1), F.logsigmoid(S_sim_logits), w)


def clip_log(S: Tensor, eps: float) -> Tensor:
    """log(max(S, eps)): every log 0 of a failed sub-score becomes log(eps)."""
    return torch.log(S.clamp_min(eps))


# Eq. (7): pi_theta(y|x) = exp R(x,y) / sum_{y' in V} exp R(x,y')
def pi_theta(R: Tensor) -> Tensor:
    """R (B, N) -> pi_theta (B, N), a distribution over the N candidates of each scene."""
    return R.softmax(dim=-1)


def log_pi_theta(R: Tensor) -> Tensor:
    """log pi_theta of Eq. (7), computed as log-sum-exp (exact where softmax would underflow). R (B, N) -> (B, N)."""
    return R.log_softmax(dim=-1)


class EMPlan(nn.Module):
    """Hybrid anchor planner: Fourier anchor tokens + ego state -> E_plan -> TransformerDecoder over E_env
    -> offset head (V_hat) and scorer head (S_im, S_sim) -> reward R."""

    def __init__(self, cfg: ModelConfig, anchors: Tensor):
        super().__init__()
        d, T = cfg.d_model, cfg.T
        self.cfg = cfg
        self.perception = Perception(cfg)
        self.register_buffer("V", anchors.float().clone())                  # (N, T, 3) anchors
        lo, hi = self.V.flatten(0, 1).min(0).values, self.V.flatten(0, 1).max(0).values
        hi = torch.maximum(hi, lo + 1e-2)                                    # degenerate range (e.g. all-zero heading)
        self.register_buffer("V_lo", lo)
        self.register_buffer("V_hi", hi)
        self.anchor_mlp = mlp(T * (3 + 6 * cfg.L), d, d)                     # Gamma(V) per anchor -> d
        self.ego_enc = nn.Linear(8, d)                                       # command(4), velocity(2), acceleration(2)
        # E_plan = MLP([a, e]) (WoTE-style concat + MLP); the first layer W [a; e] = W_a a + W_e e is computed
        # without materialising the (B, N, 2d) concatenation, as a is shared by the batch
        self.fuse_a, self.fuse_e = nn.Linear(d, d), nn.Linear(d, d, bias=False)
        self.fuse_out = nn.Linear(d, d)
        self.decoder = nn.ModuleList(DecoderLayer(d, cfg.n_heads, cfg.d_ffn, cfg.anchor_self_attn)
                                     for _ in range(cfg.n_layers))
        self.offset_head = mlp(d, d, T * 3) if cfg.use_offset else None
        if self.offset_head is not None:  # start from the anchors: V_hat = V at initialisation
            nn.init.zeros_(self.offset_head[-1].weight)
            nn.init.zeros_(self.offset_head[-1].bias)
        self.scorer_head = mlp(d, d, 1 + 5)                                  # S_im logit, S_sim logits NC..C
        # ours: what the scorer head sees of the trajectory it scores (created last, so that the paper's form, without
        # these layers, draws the same initial weights for everything above)
        if cfg.score_refined:
            self.refined_mlp = mlp(T * (3 + 6 * cfg.L), d, d)                # Gamma(scored trajectory) -> d
        if cfg.traj_bev:
            ch = 64 if cfg.bev_fine_up else d
            self.bev_proj = nn.Conv2d(ch, 16, 1)                              # fine BEV features -> 16 channels
            self.traj_mlp = mlp(T * 5 * (16 + cfg.n_bev_classes), d, d)      # BEV along the trajectory -> d

    def scorer_input(self, E_plan_hat: Tensor, scored: Tensor, bev: Tuple[Tensor, Tensor]) -> Tensor:
        """The scorer head's input for the trajectories it scores: the planning token, plus (score_refined) their
        Fourier encoding and (traj_bev) the BEV at their ego boxes. scored (B, N, T, 3); bev = (fine features,
        segmentation logits) of the perception -> (B, N, d)."""
        cfg, h = self.cfg, E_plan_hat
        B, N, T, _ = scored.shape
        if cfg.score_refined:
            h = h + self.refined_mlp(fourier_encode(normalise(scored, self.V_lo, self.V_hi), cfg.L).flatten(2))
        if cfg.traj_bev:
            fine, bev_logits = bev
            pts = box_points(scored).reshape(B, N * T * 5, 2)                  # (B, M, 2) every box point
            extent = (cfg.bev_hw[0] * cfg.bev_res, cfg.bev_hw[1] * cfg.bev_res)
            feats = torch.cat([sample_bev(self.bev_proj(fine), pts, extent),
                               sample_bev(bev_logits.softmax(1), pts, extent)], -1)   # (B, M, 16 + 7)
            h = h + self.traj_mlp(feats.reshape(B, N, -1))                     # (B, N, d)
        return h

    def decode(self, E_env: Tensor, status: Tensor, anchor_idx: Tensor = None, scored: Tensor = None,
               bev: Tuple[Tensor, Tensor] = None) -> Dict[str, Tensor]:
        """anchor_idx (n,): decode only these anchors (the dense baseline trains on blocks of its 8,192; without
        anchor self-attention each anchor's outputs do not depend on the others, so a block is exact). scored
        (B, N, T, 3): the trajectories the scorer head scores when it looks at them (score_refined / traj_bev);
        default this pass's refined V_hat (detached: the scorer does not move the offsets), training passes the
        candidates whose evaluator scores are its targets. bev: (fine features, segmentation logits) for traj_bev."""
        cfg = self.cfg
        V = self.V if anchor_idx is None else self.V[anchor_idx]           # (N, T, 3)
        B, (N, T, _) = E_env.shape[0], V.shape
        gamma = fourier_encode(normalise(V, self.V_lo, self.V_hi), cfg.L)   # (N, T, 3+6L)   Eq. (1)
        a = self.anchor_mlp(gamma.flatten(1))                                # (N, d)
        e = self.ego_enc(status)                                             # (B, d)
        E_plan = self.fuse_out(F.relu(self.fuse_a(a)[None] + self.fuse_e(e)[:, None]))  # (B, N, d)
        # Eq. (2): E_plan_hat = TransformerDecoder(Q=E_plan, K,V=E_env)
        E_plan_hat = E_plan
        for layer in self.decoder:
            E_plan_hat = layer(E_plan_hat, E_env)                            # (B, N, d)
        # Eq. (3): V_hat = V + OffsetHead(E_plan_hat)
        if self.offset_head is not None:
            V_hat = V + self.offset_head(E_plan_hat).view(B, N, T, 3)        # (B, N, T, 3)
        else:
            V_hat = V.expand(B, N, T, 3)
        if cfg.score_refined or cfg.traj_bev:
            h = self.scorer_input(E_plan_hat, V_hat.detach() if scored is None else scored, bev)
        else:
            h = E_plan_hat                                                   # the paper's parallel heads
        scores = self.scorer_head(h)                                         # (B, N, 6)
        S_im_logits, S_sim_logits = scores[..., 0], scores[..., 1:]          # (B, N), (B, N, 5)
        R = reward_from_logits(S_im_logits, S_sim_logits, cfg.w)                # (B, N)  Eq. (6)
        return {"V_hat": V_hat, "S_im_logits": S_im_logits, "S_sim_logits": S_sim_logits, "R": R, "V": V}

    def forward(self, batch: Dict[str, Tensor], anchor_idx: Tensor = None) -> Dict[str, Tensor]:
        """batch["scored"] (B, N, T, 3), if present: the trajectories the scorer head scores (see decode)."""
        E_env, bev_logits, fine = self.perception(batch)
        out = self.decode(E_env, batch["status"], anchor_idx, batch.get("scored"), (fine, bev_logits))
        out["bev_logits"] = bev_logits
        return out

    @torch.no_grad()
    def plan(self, batch: Dict[str, Tensor]) -> Tensor:
        """The refined trajectory with the highest aggregated reward: (B, T, 3)."""
        out = self(batch)
        best = out["R"].argmax(-1)                                           # (B,)
        return out["V_hat"][torch.arange(len(best), device=best.device), best]


class SingleMode(nn.Module):
    """TransFuser-like single-mode regression: same perception, one learned query + ego token -> one trajectory."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.perception = Perception(cfg)
        self.query = nn.Parameter(0.02 * torch.randn(1, 1, d))
        self.ego_enc = nn.Linear(8, d)
        self.decoder = nn.ModuleList(DecoderLayer(d, cfg.n_heads, cfg.d_ffn, self_attn=False)
                                     for _ in range(cfg.n_layers))
        self.traj_head = mlp(d, cfg.d_ffn, cfg.T * 3)

    def decode(self, E_env: Tensor, status: Tensor) -> Dict[str, Tensor]:
        q = self.query + self.ego_enc(status)[:, None]                       # (B, 1, d)
        for layer in self.decoder:
            q = layer(q, E_env)
        return {"trajectory": self.traj_head(q[:, 0]).view(-1, self.cfg.T, 3)}  # (B, T, 3)

    def forward(self, batch):
        E_env, bev_logits, _ = self.perception(batch)
        out = self.decode(E_env, batch["status"])
        out["bev_logits"] = bev_logits
        return out

    @torch.no_grad()
    def plan(self, batch):
        return self(batch)["trajectory"]


class EgoMLP(nn.Module):
    """NAVSIM EgoStatusMLPAgent: status (8) -> 512 -> 512 -> 512 -> 8 x 3, ReLU. (NAVSIM orders the input velocity,
    acceleration, command; ours is command, velocity, acceleration: a permutation of the first layer's columns.)"""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        h = cfg.ego_hidden
        self.cfg = cfg
        self.net = nn.Sequential(nn.Linear(8, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(),
                                 nn.Linear(h, cfg.T * 3))

    def forward(self, batch):
        return {"trajectory": self.net(batch["status"]).view(-1, self.cfg.T, 3)}  # (B, T, 3)

    @torch.no_grad()
    def plan(self, batch):
        return self(batch)["trajectory"]


def build_model(cfg: ModelConfig, anchors: Tensor = None) -> nn.Module:
    """anchors (N, T, 3) from data.load_anchors (needed for variant 'emplan' only)."""
    if cfg.variant == "emplan":
        anchors = torch.as_tensor(anchors)
        assert anchors.shape == (cfg.n_anchors, cfg.T, 3), \
            f"anchors {tuple(anchors.shape)} do not match n_anchors={cfg.n_anchors}, T={cfg.T}"
        return EMPlan(cfg, anchors)
    if cfg.variant == "single":
        return SingleMode(cfg)
    if cfg.variant == "ego_mlp":
        return EgoMLP(cfg)
    raise ValueError(f"variant must be 'emplan', 'single' or 'ego_mlp', got {cfg.variant!r}")


# ----------------------------------------------------------------------------- latency (Tables II and V)

def fan_anchors(N: int, T: int = 8) -> Tensor:
    """Placeholder anchors for timing (a fan of constant-speed, constant-curvature arcs); values do not affect latency."""
    g = torch.Generator().manual_seed(0)
    v = 1 + 14 * torch.rand(N, 1, generator=g)                              # m/s
    k = 0.15 * (2 * torch.rand(N, 1, generator=g) - 1)                       # 1/m
    s = v * 0.5 * torch.arange(1, T + 1).float()                             # (N, T) arc length
    h = k * s
    x = torch.where(k.abs() > 1e-6, torch.sin(h) / k, s)
    y = torch.where(k.abs() > 1e-6, (1 - torch.cos(h)) / k, torch.zeros_like(s))
    return torch.stack([x, y, h], -1)                                        # (N, T, 3)


def latency_table(base: ModelConfig, device: str, repeats: int = 30, warmup: int = 3) -> str:
    """Median batch-1 latency of the full model and of the trajectory decoder only (perception features precomputed),
    for EMPlan N = 128 / 256 / 512 and the dense 8,192-anchor scorer. Models are timed round-robin, so load changes
    on a shared machine hit all of them alike; ratios are to EMPlan-256 from the same run."""
    rows = [("EMPlan N=128", dict(n_anchors=128), 17.5),
            ("EMPlan N=256", dict(n_anchors=256), 21.4),
            ("EMPlan N=512", dict(n_anchors=512), 24.8),
            ("Dense N=8192 (Hydra-MDP-like)", dict(n_anchors=8192, use_offset=False, anchor_self_attn=False,
                                                   score_refined=False, traj_bev=False), 104.7)]
    torch.manual_seed(0)
    H, W = base.image_hw
    batch = {"camera": torch.rand(1, 3, H, W, device=device),
             "bev": torch.randint(0, base.n_bev_classes, (1, *base.bev_hw), device=device),
             "status": torch.randn(1, 8, device=device)}
    batch.update(past_camera=batch["camera"], past_bev=batch["bev"])          # read only by --data.past_frame models
    models = []
    for name, kw, paper_ms in rows:
        cfg = dataclasses.replace(base, variant="emplan", **kw)
        m = build_model(cfg, fan_anchors(cfg.n_anchors, cfg.T)).to(device).eval()
        models.append((name, cfg, m, paper_ms))
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    times = {name: ([], []) for name, *_ in models}
    with torch.inference_mode():
        envs = {name: m.perception(batch) for name, _, m, _ in models}   # (E_env, BEV logits, fine BEV) of each model
        for it in range(warmup + repeats):
            for name, cfg, m, _ in models:
                sync()
                t0 = time.perf_counter()
                m(batch)
                sync()
                t1 = time.perf_counter()
                E_env, bev_logits, fine = envs[name]
                m.decode(E_env, batch["status"], bev=(fine, bev_logits))
                sync()
                t2 = time.perf_counter()
                if it >= warmup:
                    times[name][0].append(1e3 * (t1 - t0))
                    times[name][1].append(1e3 * (t2 - t1))
    med = {n: (statistics.median(a), statistics.median(b)) for n, (a, b) in times.items()}
    ref_full, ref_dec = med["EMPlan N=256"]
    lines = [f"device: {device} ({torch.get_num_threads()} threads), batch 1, median of {repeats} runs, "
             f"d_model {base.d_model}, image {H}x{W}, input {base.input_mode}",
             "| model | offset | anchor self-attn | params | full ms | x N=256 | decoder ms | x N=256 | paper ms | paper x |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, cfg, m, paper_ms in models:
        full, dec = med[name]
        n_par = sum(p.numel() for p in m.parameters())
        lines.append(f"| {name} | {'on' if cfg.use_offset else 'off'} | {'on' if cfg.anchor_self_attn else 'off'} | "
                     f"{n_par / 1e6:.2f} M | {full:.2f} | {full / ref_full:.2f} | {dec:.2f} | {dec / ref_dec:.2f} | "
                     f"{paper_ms} | {paper_ms / 21.4:.2f} |")
    r_dense = med["Dense N=8192 (Hydra-MDP-like)"][0] / ref_full
    r_grow = med["EMPlan N=512"][0] / med["EMPlan N=128"][0]
    lines.append(f"dense-8192 / EMPlan-256 full latency: {r_dense:.2f}x (paper 104.7 / 21.4 = 4.89x)")
    lines.append(f"EMPlan 512 / 128 full latency: {r_grow:.2f}x (paper 24.8 / 17.5 = 1.42x)")
    lines.append("paper: NVIDIA RTX A6000, V2-99 backbone, 113 M parameters at N=256 (Tables II and V)")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- main

@dataclass
class Config:
    latency: bool = arg(False, "print the latency table (paper Tables II and V)")
    repeats: int = arg(30, "timed runs per model (median reported)", lo=1)
    device: str = arg("auto", "auto (CUDA when present, else CPU) | cpu | cuda", choices=("auto", "cpu", "cuda"))
    model: ModelConfig = nested(ModelConfig)


def main(argv=None):
    cfg = parse_config(Config, argv, __doc__, {k: {"model." + f: v for f, v in p.items()} for k, p in PRESETS.items()})
    device = ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
    if cfg.latency:
        print(latency_table(cfg.model, device, cfg.repeats))
    else:
        m = build_model(cfg.model, fan_anchors(cfg.model.n_anchors, cfg.model.T))
        print(cfg.model)
        print(f"{cfg.model.variant}: {sum(p.numel() for p in m.parameters()) / 1e6:.2f} M parameters")


if __name__ == "__main__":
    main()
