"""NAVSIM v1.1 PDM score (PDMS): simulation, metrics, PDM-Closed reference, CSV.

Re-implements NAVSIM v1.1's `pdm_score` (navsim branch v1.1, 3e8291b) vectorised over the K candidates of a scene,
following `shared/spec/navsim_pdm_v1.md` (cited below as "spec §x"). Agreement with NAVSIM's own scorer is checked
on 19 golden scenes in tests/test_scorer.py.

    python scorer.py --benchmark        # trajectories/s on one thread, K=256 and K=8192

Pipeline for one scene (MetricCache) and K candidates (K, 8, 3) of rear-axle poses at 0.5..4.0 s:
  interpolate to 41 states at 10 Hz -> LQR + kinematic bicycle re-simulation -> ego boxes -> NC, DAC, DDC, EP, TTC, C
  -> score = NC * DAC * (5 EP + 5 TTC + 2 C) / 12   (spec §1.12)
"""
import argparse
import csv
import math
import os
import time

if __name__ == "__main__":                      # single-threaded BLAS for the benchmark (must precede numpy)
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")
from dataclasses import dataclass, field, fields
from typing import List, Optional

import numpy as np
from scipy.signal import savgol_filter

# NAVSIM's object type names (navsim_scenario_utils.annotations_to_detection_tracks), minus "ego".
OBJECT_TYPES = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object")
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")
DRIVABLE_TYPES = ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA", "DRIVABLE_AREA")

# Chrysler Pacifica (nuPlan get_pacifica_parameters, spec §1.2); all poses are rear-axle poses.
HALF_LENGTH, HALF_WIDTH, REAR_AXLE_TO_CENTER, WHEEL_BASE = 5.176 / 2, 1.1485, 1.461, 3.089
FRONT_LENGTH = 4.049
DT, N_STATES, N_FRAMES = 0.1, 41, 51          # 10 Hz; 41 simulated states (0..4 s); 51 observation frames (0..5 s)
X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACC = range(11)   # NAVSIM StateIndex


@dataclass
class PDMConfig:
    """Every constant of NAVSIM v1.1's PDMScorerConfig / simulator / comfort metrics (spec §1.3, §1.11, §1.13)."""
    progress_weight: float = 5.0                 # EP weight
    ttc_weight: float = 5.0                      # TTC weight
    comfortable_weight: float = 2.0              # C weight
    driving_direction_weight: float = 0.0        # DDC weight (0 in v1.1: reported only)
    progress_distance_threshold: float = 5.0     # m, EP normaliser threshold (strict >)
    ttc_stopped_speed: float = 5e-3              # m/s, TTC skips steps with ego speed below this
    stopped_speed: float = 5e-2                  # m/s, ego-stopped and track-stopped thresholds of NC
    ddc_horizon: int = 10                        # steps (1.0 s) of the DDC sliding window
    ddc_thresholds: tuple = (2.0, 6.0)           # m, DDC 1 / 0.5 / 0 bounds
    q_lon: float = 10.0                          # LQR longitudinal Q
    r_lon: float = 1.0                           # LQR longitudinal R
    q_lat: tuple = (1.0, 10.0, 0.0)              # LQR lateral Q (lateral error, heading error, steering angle)
    r_lat: float = 1.0                           # LQR lateral R
    horizon: int = 10                            # LQR tracking horizon (steps)
    jerk_penalty: float = 1e-4                   # velocity-profile fit regulariser
    curvature_rate_penalty: float = 1e-2         # curvature-profile fit regulariser
    initial_curvature_penalty: float = 1e-10     # curvature-profile fit regulariser on kappa_0
    stopping_gain: float = 0.5                   # P gain of the stopping controller
    stopping_velocity: float = 0.2               # m/s, stopping controller engages below this
    max_steering: float = math.pi / 3            # rad, bicycle model steering limit
    tau_accel: float = 0.2                       # s, acceleration low-pass time constant
    tau_steer: float = 0.05                      # s, steering low-pass time constant
    chunk: int = 1024                            # candidates per vectorised chunk (memory bound)


CFG = PDMConfig()


@dataclass
class MetricCache:
    """One scene's evaluator inputs, in the scene's current rear-axle frame (x forward, y left, CCW heading).

    Candidate and reference poses are always relative to the ego rear axle (`ego[:3]`); `ego[:3]` is (0, 0, 0) for
    caches in the local frame, but a global pose works too (tests/golden.py keeps NAVSIM's global frame).
    """
    ego: np.ndarray                      # (7,) x, y, heading, vx, vy, ax, ay (rear axle; vel/acc in body frame)
    obj_tokens: List[str]                # (M,) track tokens
    obj_types: List[str]                 # (M,) names from OBJECT_TYPES
    obj_boxes: np.ndarray                # (M, 11, 7) keyframes at 0..5 s, 2 Hz: x, y, heading, length, width, vx, vy
    obj_present: np.ndarray              # (M, 11) bool presence per keyframe
    drivable_polygons: List[np.ndarray]  # each (P, 2) exterior ring
    drivable_types: List[str]            # per polygon, from DRIVABLE_TYPES
    lane_polygons: List[np.ndarray]      # LANE and LANE_CONNECTOR polygons, each (P, 2)
    lane_ids: List[str]                  # per lane polygon
    route_lane_ids: List[str]            # on-route lane ids (subset of lane_ids)
    centerline: np.ndarray               # (C, 3) route centerline x, y, heading (about 1 m spacing)
    reference: Optional[np.ndarray] = None   # (8, 3) PDM-Closed poses at 0.5..4.0 s, same frame as candidates
    speed_limit: float = 15.0            # m/s, for PDM-Closed's IDM (NAVSIM fallback_target_velocity 15)
    red_light_polygons: List[np.ndarray] = field(default_factory=list)  # used by PDM-Closed only (v1.1 scoring ignores lights)
    drivable_holes: List[List[np.ndarray]] = field(default_factory=list)  # optional holes per drivable polygon
    lane_holes: List[List[np.ndarray]] = field(default_factory=list)      # optional holes per lane polygon

    def validate(self) -> "MetricCache":
        """Raise ValueError naming the first malformed field (shape, finiteness, type names, id consistency)."""
        def arr(name, shape):
            a = np.asarray(getattr(self, name))
            if a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
                raise ValueError(f"MetricCache.{name}: expected shape {shape}, got {a.shape}")
            return a
        ego = arr("ego", (7,))
        if not np.all(np.isfinite(ego)):
            raise ValueError("MetricCache.ego: non-finite values")
        m = len(self.obj_tokens)
        boxes, present = arr("obj_boxes", (m, 11, 7)), arr("obj_present", (m, 11))
        if len(self.obj_types) != m:
            raise ValueError(f"MetricCache.obj_types: {len(self.obj_types)} entries for {m} tokens")
        bad = [t for t in self.obj_types if t not in OBJECT_TYPES]
        if bad:
            raise ValueError(f"MetricCache.obj_types: unknown type {bad[0]!r} (expected one of {OBJECT_TYPES})")
        if len(set(self.obj_tokens)) != m:
            raise ValueError("MetricCache.obj_tokens: duplicate tokens")
        if not np.all(np.isfinite(boxes[present.astype(bool)])):
            raise ValueError("MetricCache.obj_boxes: non-finite values in a present keyframe")
        for name, tname in (("drivable_polygons", "drivable_types"), ("lane_polygons", "lane_ids")):
            polys, types = getattr(self, name), getattr(self, tname)
            if len(types) != len(polys):
                raise ValueError(f"MetricCache.{tname}: {len(types)} entries for {len(polys)} {name}")
            for p in polys:
                p = np.asarray(p)
                if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3 or not np.all(np.isfinite(p)):
                    raise ValueError(f"MetricCache.{name}: each polygon must be a finite (P>=3, 2) array, got {p.shape}")
        bad = [t for t in self.drivable_types if t not in DRIVABLE_TYPES]
        if bad:
            raise ValueError(f"MetricCache.drivable_types: unknown type {bad[0]!r} (expected one of {DRIVABLE_TYPES})")
        cl = arr("centerline", (None, 3))
        if len(cl) < 2 or not np.all(np.isfinite(cl)):
            raise ValueError("MetricCache.centerline: needs >= 2 finite points")
        if self.reference is not None:
            ref = arr("reference", (8, 3))
            if not np.all(np.isfinite(ref)):
                raise ValueError("MetricCache.reference: non-finite values")
        if not (np.isfinite(self.speed_limit) and self.speed_limit > 0):
            raise ValueError("MetricCache.speed_limit: must be a positive number")
        return self

    def __getstate__(self):                      # never pickle the per-scene precomputation
        return {k: v for k, v in self.__dict__.items() if k != "_prep"}


@dataclass
class PDMResults:
    """Per-candidate PDM sub-scores, (K,) arrays; NaN where `valid` is False (NAVSIM's PDMResults + valid)."""
    no_at_fault_collisions: np.ndarray
    drivable_area_compliance: np.ndarray
    ego_progress: np.ndarray
    time_to_collision_within_bound: np.ndarray
    comfort: np.ndarray
    driving_direction_compliance: np.ndarray
    score: np.ndarray
    valid: np.ndarray
    progress_raw: Optional[np.ndarray] = None    # m, centre progress along the centerline (before NC*DAC masking)


# ------------------------------------------------------------------------------------------------ per-scene prep
def _ring_edges(rings):
    """Edge array (E, 4) x1, y1, x2, y2 of closed rings (exterior and holes together: crossing parity handles holes)."""
    out = []
    for r in rings:
        r = np.asarray(r, np.float64)
        if np.array_equal(r[0], r[-1]):
            r = r[:-1]
        out.append(np.concatenate([r, np.roll(r, -1, axis=0)], axis=1))
    return np.concatenate(out, axis=0)


def _interpolate_objects(c: MetricCache):
    """Spec §1.4: 11 keyframes -> 51 frames (linear, unwrapped heading); no extrapolation; single-keyframe tracks
    frozen in every frame; size, type and velocity from the first appearance."""
    m = len(c.obj_tokens)
    t_key, t_frame = np.arange(11, dtype=np.float64) * 0.5, np.arange(N_FRAMES, dtype=np.float64) * DT
    xyh = np.zeros((m, N_FRAMES, 3))
    present = np.zeros((m, N_FRAMES), bool)
    size, speed = np.zeros((m, 2)), np.zeros(m)
    boxes, pres = np.asarray(c.obj_boxes, np.float64), np.asarray(c.obj_present, bool)
    for i in range(m):
        k = np.flatnonzero(pres[i])
        if len(k) == 0:
            continue
        first = boxes[i, k[0]]
        size[i] = first[3:5]
        speed[i] = math.hypot(first[5], first[6]) if c.obj_types[i] in AGENT_TYPES else 0.0
        if len(k) == 1:
            present[i], xyh[i] = True, first[:3]
            continue
        present[i] = (t_key[k[0]] <= t_frame) & (t_frame <= t_key[k[-1]])
        f = np.flatnonzero(present[i])
        heading = np.unwrap(boxes[i, k, 2])
        for j, vals in enumerate((boxes[i, k, 0], boxes[i, k, 1], heading)):
            xyh[i, f, j] = np.interp(t_frame[f], t_key[k], vals)
        xyh[i, f, 2] = np.arctan2(np.sin(xyh[i, f, 2]), np.cos(xyh[i, f, 2]))
    return xyh, present, size, speed


class _Scene:
    """Everything of a MetricCache that does not depend on the candidates, computed once per cache."""

    def __init__(self, c: MetricCache):
        c.validate()
        self.ego = np.asarray(c.ego, np.float64)
        xyh, self.present, size, speed = _interpolate_objects(c)
        self.obj_xy, self.obj_h = xyh[..., :2], xyh[..., 2]                      # (M, 51, 2), (M, 51)
        self.obj_cos, self.obj_sin = np.cos(self.obj_h), np.sin(self.obj_h)
        self.obj_hl, self.obj_hw = size[:, 0] / 2, size[:, 1] / 2                 # (M,)
        self.obj_radius = np.hypot(self.obj_hl, self.obj_hw)
        self.obj_x_far = np.where(self.present, self.obj_xy[..., 0], 1e12)       # absent objects never meet
        self.obj_y_far = np.where(self.present, self.obj_xy[..., 1], 1e12)
        agent = np.array([t in AGENT_TYPES for t in c.obj_types], bool)
        self.obj_stopped = ~agent | (speed <= CFG.stopped_speed)                 # nuPlan is_track_stopped
        self.obj_value = np.where(agent, 0.0, 0.5)                               # NC value of an at-fault hit
        holes = list(c.drivable_holes) + [[]] * (len(c.drivable_polygons) - len(c.drivable_holes))
        lholes = list(c.lane_holes) + [[]] * (len(c.lane_polygons) - len(c.lane_holes))
        with_bbox = lambda e: (e, np.array([e[:, [0, 2]].min(), e[:, [1, 3]].min(), e[:, [0, 2]].max(),
                                            e[:, [1, 3]].max()]))
        self.drivable = [with_bbox(_ring_edges([p] + list(h))) for p, h in zip(c.drivable_polygons, holes)]
        self.drivable_types = list(c.drivable_types)
        self.lanes = [with_bbox(_ring_edges([p] + list(h))) for p, h in zip(c.lane_polygons, lholes)]
        self.lane_on_route = [i in set(c.route_lane_ids) for i in c.lane_ids]
        cl = np.asarray(c.centerline, np.float64)[:, :2]
        self.seg_a, self.seg_d = cl[:-1], np.diff(cl, axis=0)                    # (S, 2) centerline segments
        self.seg_len2 = np.einsum("sd,sd->s", self.seg_d, self.seg_d)
        self.seg_len = np.sqrt(self.seg_len2)
        self.seg_inv_len2 = np.where(self.seg_len2 > 0, 1.0 / np.where(self.seg_len2 > 0, self.seg_len2, 1.0), 0.0)
        self.seg_start = np.concatenate([[0.0], np.cumsum(self.seg_len)[:-1]])
        self.ref_key, self.ref_metrics, self.pdm_closed = None, None, None


def _prepare(c: MetricCache) -> _Scene:
    """Per-scene precomputation, memoised on the cache object (invalidated if its arrays change)."""
    key = (hash(np.asarray(c.ego, np.float64).tobytes()), hash(np.asarray(c.obj_boxes).tobytes()),
           len(c.drivable_polygons), len(c.lane_polygons), hash(np.asarray(c.centerline).tobytes()))
    prep = c.__dict__.get("_prep")
    if prep is None or prep[0] != key:
        prep = (key, _Scene(c))
        c.__dict__["_prep"] = prep
    return prep[1]


# ------------------------------------------------------------------------------------------------ geometry
def _crossing_inside(qx, qy, edges):
    """Crossing-number point-in-polygon, strict interior (points on an edge are outside, as shapely `contains`).
    qx, qy: (n,) -> (n,) bool; edges: (E, 4) x1, y1, x2, y2 of all rings (holes flip the parity)."""
    span = (np.minimum(edges[:, 1], edges[:, 3]) <= qy.max()) & (np.maximum(edges[:, 1], edges[:, 3]) >= qy.min())
    x1, y1, x2, y2 = (col[:, None] for col in edges[span].T)                    # (E', 1): edges that can matter
    straddle = (y1 > qy) != (y2 > qy)                                            # (E', n), half-open rule
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x1 + (qy - y1) * (x2 - x1) / (y2 - y1)
    odd = np.count_nonzero(straddle & (qx < x_cross), axis=0) % 2 == 1
    cross = (x2 - x1) * (qy - y1) - (y2 - y1) * (qx - x1)                        # on an edge -> outside
    on_edge = (cross == 0) & (qx >= np.minimum(x1, x2)) & (qx <= np.maximum(x1, x2)) & \
              (qy >= np.minimum(y1, y2)) & (qy <= np.maximum(y1, y2))
    return odd & ~on_edge.any(axis=0)


class _Points:
    """A point set bucketed by x once (radix sort of 1 m bins), so that each polygon visits only the points of its
    x-range."""
    BIN = 1.0

    def __init__(self, pts):
        flat = pts.reshape(-1, 2)
        self.x0 = np.nanmin(flat[:, 0]) if np.isfinite(flat[:, 0]).any() else 0.0
        key = np.nan_to_num((flat[:, 0] - self.x0) / self.BIN, nan=65535.0, posinf=65535.0, neginf=0.0)
        key = np.clip(key, 0, 65535).astype(np.uint16)
        self.order = np.argsort(key, kind="stable")                              # radix sort for uint16
        self.key, self.sx, self.sy = key[self.order], flat[self.order, 0], flat[self.order, 1]

    def inside(self, edges, bbox):
        """(N,) bool in the original order: strictly inside the polygon with these edges and bounding box."""
        out = np.zeros(self.sx.shape, bool)
        k_lo = np.clip((bbox[0] - self.x0) / self.BIN, 0, 65535).astype(np.uint16)
        k_hi = np.clip((bbox[2] - self.x0) / self.BIN, 0, 65535).astype(np.uint16)
        lo, hi = np.searchsorted(self.key, k_lo, "left"), np.searchsorted(self.key, k_hi, "right")
        if hi > lo:
            sx, sy = self.sx[lo:hi], self.sy[lo:hi]
            idx = np.flatnonzero((sx > bbox[0]) & (sx < bbox[2]) & (sy > bbox[1]) & (sy < bbox[3]))
            if len(idx):
                out[self.order[idx + lo]] = _crossing_inside(sx[idx], sy[idx], edges)
        return out


def _boxes_overlap(d, ca, sa, la, wa, cb, sb, lb, wb):
    """Separating-axis test of oriented rectangles A, B (touching counts, as shapely `intersects`).
    d: (n, 2) centre offset B - A; c*, s*: heading cos/sin; l*, w*: half length/width; all (n,)."""
    c = np.abs(ca * cb + sa * sb)                                                # |u_a . u_b|
    s = np.abs(ca * sb - sa * cb)                                                # |u_a . v_b|
    dua, dva = np.abs(d[:, 0] * ca + d[:, 1] * sa), np.abs(-d[:, 0] * sa + d[:, 1] * ca)
    dub, dvb = np.abs(d[:, 0] * cb + d[:, 1] * sb), np.abs(-d[:, 0] * sb + d[:, 1] * cb)
    return ((dua <= la + lb * c + wb * s) & (dva <= wa + lb * s + wb * c) &
            (dub <= lb + la * c + wa * s) & (dvb <= wb + la * s + wa * c))


def _relative_angle(rx, ry, h, ox, oy):
    """nuPlan's relative angle: arccos(ego heading . unit(object - ego rear axle)), NaN at zero distance (no clip)."""
    vx, vy = ox - rx, oy - ry
    with np.errstate(divide="ignore", invalid="ignore"):
        n = np.hypot(vx, vy)
        return np.arccos(np.cos(h) * (vx / n) + np.sin(h) * (vy / n))


def _ego_geometry(states):
    """Spec §1.2: centre = rear axle + 1.461 m along heading; corners FL, RL, RR, FR -> (K, T, 4, 2), centre (K, T, 2)."""
    h = states[..., HEADING]
    cos, sin = np.cos(h), np.sin(h)
    cx, cy = states[..., X] + REAR_AXLE_TO_CENTER * cos, states[..., Y] + REAR_AXLE_TO_CENTER * sin
    corners = np.empty(states.shape[:-1] + (4, 2))
    for i, (lon, lat) in enumerate(((HALF_LENGTH, HALF_WIDTH), (-HALF_LENGTH, HALF_WIDTH),
                                    (-HALF_LENGTH, -HALF_WIDTH), (HALF_LENGTH, -HALF_WIDTH))):
        corners[..., i, 0] = cx + lon * cos - lat * sin
        corners[..., i, 1] = cy + lon * sin + lat * cos
    return corners, np.stack([cx, cy], axis=-1), cos, sin


# ------------------------------------------------------------------------------------------------ simulation
def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))                                     # NAVSIM normalize_angle


def _principal(a):
    return (a + np.pi) % (2 * np.pi) - np.pi                                     # nuPlan principal_value


def interpolate_poses(ego, traj):
    """Spec §1.1 step 3-4: (K, 8, 3) poses relative to the ego rear axle -> (K, 41, 3) in the cache frame.
    The real initial pose is prepended at t=0; x, y linear, heading unwrapped then linear (interp1d in us)."""
    ex, ey, eh = ego[0], ego[1], ego[2]
    ce, se = math.cos(eh), math.sin(eh)
    knots = np.empty((len(traj), 9, 3))
    knots[:, 0] = ego[:3]
    knots[:, 1:, 0] = ex + ce * traj[..., 0] - se * traj[..., 1]                 # relative_to_absolute_poses
    knots[:, 1:, 1] = ey + se * traj[..., 0] + ce * traj[..., 1]
    knots[:, 1:, 2] = _wrap(eh + traj[..., 2])
    knots[..., 2] = np.unwrap(knots[..., 2], axis=1)
    t_knot = np.arange(9) * 500000                                               # us
    t = np.arange(N_STATES) * 100000
    hi = np.clip(np.searchsorted(t_knot, t, side="left"), 1, 8)
    lo = hi - 1
    slope = (knots[:, hi] - knots[:, lo]) / (t_knot[hi] - t_knot[lo])[:, None]
    out = slope * (t - t_knot[lo])[:, None] + knots[:, lo]
    out[..., 2] = _principal(out[..., 2])
    return out


def _velocity_fit_matrix(m=N_STATES - 1, dt=DT):
    """pinv(A^T A + jerk R^T R) of the velocity least squares (batch_lqr_utils). A^T A does not depend on the
    headings (cos^2 + sin^2 = 1): entry (j, k) = c_j c_k (m - max(j, k)), c_0 = dt, c_j = dt^2."""
    c = np.full(m, dt * dt)
    c[0] = dt
    j = np.arange(m)
    ata = c[:, None] * c[None, :] * (m - np.maximum(j[:, None], j[None, :]))
    # nuPlan's banded "difference" matrix: its second assignment overwrites the first, leaving -I plus one +1 in the
    # last column, so the "jerk" penalty is in effect a penalty on the accelerations. Reproduced as is.
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] = np.eye(m - 2)
    band[:, :-1] = -np.eye(m - 2)
    r = np.concatenate([np.zeros((m - 2, 1)), band], axis=1)
    return np.linalg.pinv(ata + CFG.jerk_penalty * r.T @ r), c


_VEL_PINV, _VEL_C = _velocity_fit_matrix()


def _lateral_coefficients(hz=CFG.horizon):
    """Constants of the closed-form lateral LQR over the horizon. With v_k = v + k*alpha (the constant-acceleration
    velocity profile, k = 0..hz-1), every entry of NAVSIM's composed x_N = A x_0 + B u + g is a polynomial in
    (v, alpha) with these integer coefficients; g is also linear in the curvature window kappa_k."""
    k = np.arange(hz, dtype=np.float64)
    rest = hz - 1 - k                                                            # number of later steps
    s_k = np.array([k[i + 1:].sum() for i in range(hz)])                         # sum of later step indices
    c1, c2, c3 = rest, k * rest + s_k, k * s_k
    poly = dict(a02=(c1.sum(), c2.sum(), c3.sum()), b0=((k * c1).sum(), (k * c2).sum(), (k * c3).sum()),
                b1=(rest.sum(), s_k.sum()), a01=(float(hz), k.sum()))
    return poly, np.stack([np.ones(hz), k, c1, c2, c3], axis=1)                  # (hz, 5) kappa weights


_LAT_POLY, _LAT_KAPPA = _lateral_coefficients()


def _fit_profiles(poses):
    """Spec §1.3 reference profiles: regularised least squares of (v0, accelerations) and (kappa0, curvature rates)
    from the reference poses only -> velocity, curvature profiles (K, 40)."""
    dxy = np.diff(poses[..., :2], axis=1)                                        # (K, 40, 2)
    dh = _wrap(np.diff(poses[..., 2], axis=1))                                   # (K, 40)
    h = poses[:, :-1, 2]
    u = np.cos(h) * dxy[..., 0] + np.sin(h) * dxy[..., 1]
    aty = _VEL_C * np.cumsum(u[:, ::-1], axis=1)[:, ::-1]                        # A^T y
    sol = aty @ _VEL_PINV.T                                                      # (K, 40): v0, a_0..a_38
    v = sol[:, :1] + np.pad(np.cumsum(sol[:, 1:] * DT, axis=1), ((0, 0), (1, 0)))
    # Curvature: minimise sum (v_i dt k_i - dh_i)^2 + (lambda/dt^2) sum (k_i - k_{i-1})^2 + eps k_0^2 over the
    # profile k itself (same minimiser as NAVSIM's pinv over (k0, rates)); tridiagonal -> Thomas algorithm.
    w = v * DT
    mu = CFG.curvature_rate_penalty / DT ** 2
    n = w.shape[1]
    diag = w * w + 2 * mu
    diag[:, 0] += CFG.initial_curvature_penalty - mu
    diag[:, -1] -= mu
    rhs = w * dh
    cp, dp = np.empty_like(w), np.empty_like(w)
    cp[:, 0], dp[:, 0] = -mu / diag[:, 0], rhs[:, 0] / diag[:, 0]
    for i in range(1, n):
        den = diag[:, i] + mu * cp[:, i - 1]
        cp[:, i], dp[:, i] = -mu / den, (rhs[:, i] + mu * dp[:, i - 1]) / den
    kappa = np.empty_like(w)
    kappa[:, -1] = dp[:, -1]
    for i in range(n - 2, -1, -1):
        kappa[:, i] = dp[:, i] - cp[:, i] * kappa[:, i + 1]
    return v, kappa


def _simulate_poses(ego, ref):
    """Spec §1.3: batch LQR tracker + kinematic bicycle, 40 steps of 0.1 s from the logged state. ref (K, 41, 3)."""
    k, hz = len(ref), CFG.horizon
    v_prof, kappa = _fit_profiles(ref)
    n = v_prof.shape[1]
    kappa = np.concatenate([kappa, np.repeat(kappa[:, -1:], hz, axis=1)], axis=1)
    s = np.zeros((k, N_STATES, 11))
    s[:, 0, :7] = ego
    x, y, h, v = s[:, 0, X].copy(), s[:, 0, Y].copy(), s[:, 0, HEADING].copy(), s[:, 0, VX].copy()
    a, d, w = s[:, 0, AX].copy(), np.zeros(k), np.zeros(k)
    b_lon = hz * DT
    q0, q1 = CFG.q_lat[0], CFG.q_lat[1]
    for t in range(N_STATES - 1):
        # tracking errors w.r.t. the reference pose at the current index
        hr = ref[:, t, 2]
        e_lat = -(x - ref[:, t, 0]) * np.sin(hr) + (y - ref[:, t, 1]) * np.cos(hr)
        e_head = _wrap(h - hr)
        v_ref = v_prof[:, min(t + hz, n - 1)]
        stop = (v_ref <= CFG.stopping_velocity) & (v <= CFG.stopping_velocity)
        acc_lqr = -1.0 / (b_lon * CFG.q_lon * b_lon + CFG.r_lon) * b_lon * CFG.q_lon * (v - v_ref)
        acc_cmd = np.where(stop, -CFG.stopping_gain * (v - v_ref), acc_lqr)
        # lateral LQR over the horizon (batch_lqr._lateral_lqr_controller): x_N = A x_0 + B u + g with
        # A_k = I + v_k dt E01 + v_k dt / L E12, in closed form (see _lateral_coefficients)
        al = acc_cmd * DT
        ks = kappa[:, t:t + hz] @ _LAT_KAPPA                                     # (K, 5) weighted curvature sums
        vv, va, aa = v * v, v * al, al * al
        a01 = DT * (_LAT_POLY["a01"][0] * v + _LAT_POLY["a01"][1] * al)
        a12 = a01 / WHEEL_BASE
        c = _LAT_POLY["a02"]
        a02 = DT * DT / WHEEL_BASE * (c[0] * vv + c[1] * va + c[2] * aa)
        c = _LAT_POLY["b0"]
        b0 = DT ** 3 / WHEEL_BASE * (c[0] * vv + c[1] * va + c[2] * aa)
        b1 = DT * DT / WHEEL_BASE * (_LAT_POLY["b1"][0] * v + _LAT_POLY["b1"][1] * al)
        g0 = -DT * DT * (vv * ks[:, 2] + va * ks[:, 3] + aa * ks[:, 4])
        g1 = -DT * (v * ks[:, 0] + al * ks[:, 1])
        err0 = e_lat + a01 * e_head + a02 * d + g0
        err1 = _wrap(e_head + a12 * d + g1)
        rate_cmd = np.where(stop, 0.0, -(b0 * q0 * err0 + b1 * q1 * err1) / (b0 * b0 * q0 + b1 * b1 * q1 + CFG.r_lat))
        # kinematic bicycle with first-order command delays; derivatives use the current v and steering
        a_new = DT / (DT + CFG.tau_accel) * (acc_cmd - a) + a
        d_new = DT / (DT + CFG.tau_steer) * ((DT * rate_cmd + d) - d) + d
        rate = (d_new - d) / DT
        x = x + v * np.cos(h) * DT
        y = y + v * np.sin(h) * DT
        h = _principal(h + v * np.tan(d) / WHEEL_BASE * DT)
        v = v + a_new * DT
        d = np.clip(d + rate * DT, -CFG.max_steering, CFG.max_steering)
        w_new = v * np.tan(d) / WHEEL_BASE
        st = s[:, t + 1]
        st[:, X], st[:, Y], st[:, HEADING], st[:, VX], st[:, AX] = x, y, h, v, a_new
        st[:, STEER], st[:, STEER_RATE], st[:, YAW_RATE], st[:, YAW_ACC] = d, rate, w_new, (w_new - w) / DT
        a, w = a_new, w_new
    return s


def simulate(cache: MetricCache, trajectories) -> np.ndarray:
    """(K, 8, 3) rear-axle poses at 0.5..4.0 s relative to the ego -> (K, 41, 11) simulated states (NAVSIM layout,
    cache frame). Rows are independent: a NaN row gives NaN states and leaves the others unchanged."""
    traj = np.asarray(trajectories, np.float64)
    if traj.ndim != 3 or traj.shape[1:] != (8, 3):
        raise ValueError(f"trajectories: expected (K, 8, 3), got {traj.shape}")
    ego = np.asarray(cache.ego, np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        return _simulate_poses(ego, interpolate_poses(ego, traj))


# ------------------------------------------------------------------------------------------------ metrics
def _ego_areas(sc: _Scene, corners, center, rear):
    """Spec §1.5: MULTIPLE_LANES, NON_DRIVABLE_AREA, ONCOMING_TRAFFIC per (K, T) and rear axle in an INTERSECTION."""
    k, t = center.shape[:2]
    n = k * t
    pts = _Points(np.concatenate([corners.reshape(-1, 2), center.reshape(-1, 2), rear.reshape(-1, 2)]))
    all4 = np.frombuffer(np.array([True] * 4).tobytes(), np.uint32)[0]
    # (K*T*4,) corner flags viewed as one uint32 per (k, t): != 0 -> some corner inside, == all4 -> all 4 inside
    n_touched, one_lane, on_route = np.zeros(n, np.int32), np.zeros(n, bool), np.zeros(n, bool)
    for (edges, bbox), routed in zip(sc.lanes, sc.lane_on_route):
        inside = pts.inside(edges, bbox)
        word = inside[:4 * n].view(np.uint32)
        n_touched += word != 0
        one_lane |= word == all4
        if routed:
            on_route |= inside[4 * n:5 * n]
    corner_ok, junction = np.zeros(4 * n, bool), np.zeros(n, bool)
    for (edges, bbox), typ in zip(sc.drivable, sc.drivable_types):
        inside = pts.inside(edges, bbox)
        corner_ok |= inside[:4 * n]                                              # union of drivable polygons
        if typ == "INTERSECTION":
            junction |= inside[5 * n:]
    shape = (k, t)
    return (((n_touched > 1) & ~one_lane).reshape(shape), (corner_ok.view(np.uint32) != all4).reshape(shape),
            ~on_route.reshape(shape), junction.reshape(shape))


def no_at_fault_collisions(sc, states, corners_unused, cos, sin, center, at_risk):
    """NC (spec §1.6): at every step 0..40 the ego box meets the objects of the same 10 Hz frame. Type by precedence:
    stopped ego (<=0.05 m/s), stopped track (static type or first-seen speed <=0.05), rear (centroid >150 deg off the
    heading, seen from the rear axle), front (front edge FL-FR touches), lateral. At fault: front, stopped track, or
    lateral while in multiple lanes / off-road; value 0 for agents, 0.5 for static objects, NC = min. A token whose
    first contact is not at fault is ignored for the rest of that proposal. Returns NC (K,), first step (K,)."""
    k, m = states.shape[0], len(sc.obj_hl)
    nc, first = np.ones(k), np.full(k, -1)
    if m == 0:
        return nc, first
    pairs = _contacts(sc, center, cos, sin, np.zeros((1, 2)), np.array([0]))      # (n,) k, t, f=0, m
    ki, ti, _, mi = pairs
    if len(ki) == 0:
        return nc, first
    st = states[ki, ti]
    ego_stopped = np.hypot(st[:, VX], st[:, VY]) <= CFG.stopped_speed
    obj = sc.obj_xy[mi, ti]
    behind = _relative_angle(st[:, X], st[:, Y], st[:, HEADING], obj[:, 0], obj[:, 1]) > np.deg2rad(150)
    ca, sa = cos[ki, ti], sin[ki, ti]
    front_mid = center[ki, ti] + HALF_LENGTH * np.stack([ca, sa], -1)
    front = _boxes_overlap(obj - front_mid, ca, sa, 0.0, HALF_WIDTH, sc.obj_cos[mi, ti], sc.obj_sin[mi, ti],
                           sc.obj_hl[mi], sc.obj_hw[mi])                         # segment = box of zero length
    stopped_track = sc.obj_stopped[mi]
    lateral = ~stopped_track & ~behind & ~front
    fault = ~ego_stopped & (stopped_track | (~behind & front) | (lateral & at_risk[ki, ti]))
    counted = _first_contact_rule(m, ki, ti, mi, fault)
    np.minimum.at(nc, ki[counted], sc.obj_value[mi[counted]])
    return nc, _first_step(k, ki[counted], ti[counted])


def _first_step(k, ki, ti):
    """(K,) first step index per proposal among the given events, -1 where there is none."""
    first = np.full(k, N_STATES)
    np.minimum.at(first, ki, ti)
    return np.where(first == N_STATES, -1, first)


def _first_contact_rule(m, ki, si, mi, bad):
    """Per proposal k and token m, events ordered by si; an event counts only if no earlier event of the same
    (k, m) was harmless (a harmless event puts the token on that proposal's ignore list)."""
    key = ki * m + mi
    first_harmless = np.full(int(key.max()) + 1 if len(key) else 1, np.iinfo(np.int64).max)
    np.minimum.at(first_harmless, key[~bad], si[~bad])
    return bad & (si < first_harmless[key])


def _contacts(sc, center, cos, sin, shift, f_idx):
    """All (k, t, f, m) with the ego box at step t shifted by shift[..., f, :] overlapping object m at frame
    t + f_idx[f]. Bounding-circle prefilter per object, then the exact separating-axis test on the survivors."""
    k, t_n, f_n = center.shape[0], center.shape[1], len(f_idx)
    centers = center[:, :, None, :] + shift                                       # (K, T, F, 2)
    cx, cy = centers[..., 0].reshape(k, -1), centers[..., 1].reshape(k, -1)       # (K, T*F)
    frame = (np.arange(t_n)[:, None] + f_idx[None, :]).ravel()                    # (T*F,)
    ox, oy = sc.obj_x_far[:, frame], sc.obj_y_far[:, frame]                       # (M, T*F), absent = far away
    rad2 = (math.hypot(HALF_LENGTH, HALF_WIDTH) + sc.obj_radius + 1e-6) ** 2
    hits = []
    for mm in range(len(rad2)):
        dx, dy = cx - ox[mm], cy - oy[mm]
        ki, ji = np.nonzero(dx * dx + dy * dy <= rad2[mm])
        if len(ki):
            hits.append((ki, ji, np.full(len(ki), mm)))
    if not hits:
        e = np.zeros(0, int)
        return e, e, e, e
    ki, ji, mi = (np.concatenate(z) for z in zip(*hits))
    ti, fi, fr = ji // f_n, ji % f_n, frame[ji]
    d = np.stack([sc.obj_xy[mi, fr, 0] - cx[ki, ji], sc.obj_xy[mi, fr, 1] - cy[ki, ji]], -1)
    ok = _boxes_overlap(d, cos[ki, ti], sin[ki, ti], HALF_LENGTH, HALF_WIDTH, sc.obj_cos[mi, fr], sc.obj_sin[mi, fr],
                        sc.obj_hl[mi], sc.obj_hw[mi])
    return ki[ok], ti[ok], fi[ok], mi[ok]


def time_to_collision(sc, states, cos, sin, center, at_risk_or_junction):
    """TTC (spec §1.9): for t = 0..40 and f = 0, 3, 6, 9 the ego box, moved by speed*(cos h, sin h)*0.1 f, meets the
    objects of frame t + f. Steps with ego speed < 5e-3 are skipped. Violation if the object's centroid is ahead
    (< 30 deg from the unshifted rear axle) or, while in multiple lanes / off-road / rear axle in an intersection, not
    behind (<= 150 deg); otherwise the token is ignored for the rest of that proposal. Returns TTC (K,), step (K,)."""
    k, m = states.shape[0], len(sc.obj_hl)
    ttc, first = np.ones(k), np.full(k, -1)
    if m == 0:
        return ttc, first
    f_idx = np.arange(0, 10, 3)
    speed = np.hypot(states[..., VX], states[..., VY])                            # (K, T)
    dxy = np.stack([cos * speed, sin * speed], -1)                                # (K, T, 2)
    shift = dxy[:, :, None, :] * (f_idx * DT)[None, None, :, None]                # (K, T, F, 2)
    ki, ti, fi, mi = _contacts(sc, center, cos, sin, shift, f_idx)
    keep = speed[ki, ti] >= CFG.ttc_stopped_speed
    ki, ti, fi, mi = ki[keep], ti[keep], fi[keep], mi[keep]
    if len(ki) == 0:
        return ttc, first
    st = states[ki, ti]
    obj = sc.obj_xy[mi, ti + f_idx[fi]]
    ang = _relative_angle(st[:, X], st[:, Y], st[:, HEADING], obj[:, 0], obj[:, 1])
    bad = (ang < np.deg2rad(30)) | (at_risk_or_junction[ki, ti] & ~(ang > np.deg2rad(150)))
    counted = _first_contact_rule(m, ki, ti * len(f_idx) + fi, mi, bad)
    ttc[ki[counted]] = 0.0
    return ttc, _first_step(k, ki[counted], ti[counted])


def drivable_area_compliance(non_drivable):
    """DAC (spec §1.7): 0 if at any step 0..40 a corner of the ego box lies in no ROADBLOCK / INTERSECTION /
    CARPARK_AREA / DRIVABLE_AREA polygon (strict interior; lanes do not count, the centre is not checked), else 1."""
    return np.where(non_drivable.any(axis=1), 0.0, 1.0)


def driving_direction_compliance(center, oncoming):
    """DDC (spec §1.8): centre displacement summed over oncoming steps (centre in no on-route lane) in every
    11-sample window; max < 2 m -> 1, < 6 m -> 0.5, else 0. Weight 0 in v1.1 (reported only)."""
    step = np.zeros(oncoming.shape)
    step[:, 1:] = np.linalg.norm(center[:, 1:] - center[:, :-1], axis=-1)
    step[~oncoming] = 0.0
    padded = np.pad(step, ((0, 0), (CFG.ddc_horizon, 0)))
    window = np.lib.stride_tricks.sliding_window_view(padded, CFG.ddc_horizon + 1, axis=1).sum(-1)
    worst = window.max(axis=1)
    lo, hi = CFG.ddc_thresholds
    return np.where(worst < lo, 1.0, np.where(worst < hi, 0.5, 0.0))


def progress_raw(sc, center):
    """EP raw progress (spec §1.10): arc length of the box centre at t=40 minus t=0, projected on the centerline
    polyline (shapely LineString.project: nearest point, first segment on ties), clipped at 0."""
    pts = center[:, [0, -1]].reshape(-1, 2)                                       # (2K, 2)
    rx, ry = pts[:, :1] - sc.seg_a[:, 0], pts[:, 1:] - sc.seg_a[:, 1]             # (2K, S)
    frac = np.clip((rx * sc.seg_d[:, 0] + ry * sc.seg_d[:, 1]) * sc.seg_inv_len2, 0.0, 1.0)
    ex, ey = rx - frac * sc.seg_d[:, 0], ry - frac * sc.seg_d[:, 1]
    dist2 = ex * ex + ey * ey
    seg = np.argmin(np.where(np.isnan(dist2), np.inf, dist2), axis=1)
    arc = (sc.seg_start[seg] + frac[np.arange(len(seg)), seg] * sc.seg_len[seg]).reshape(-1, 2)
    return np.clip(arc[:, 1] - arc[:, 0], 0.0, None)


_T41 = np.arange(N_STATES).astype(np.float64) * DT
_DX = np.diff(_T41).mean()


def comfort(states):
    """C (spec §1.11): all 41 simulated states, scipy savgol_filter exactly as NAVSIM (mode 'interp', values rounded
    to 8 decimals after each stage), strict bounds: lon. acc (window 41, poly 2) in (-4.05, 2.40); |lat. acc| < 4.89;
    |jerk| of |a| and |lon. jerk| (acc window 8 poly 2, then derivative window 41 poly 2) < 8.37 and < 4.13;
    heading phase-unwrapped, |yaw rate| (window 5, poly 2) < 0.95 and |yaw acc| (window 5, poly 3, 2nd deriv) < 1.93.
    Signals that share filter parameters are stacked into one savgol_filter call (rows are filtered independently)."""
    ax, ay, hd = states[..., AX], states[..., AY], states[..., HEADING]
    k, n = ax.shape
    lon, lat = np.split(np.round(savgol_filter(np.concatenate([ax, ay]), window_length=min(n, n), polyorder=2,
                                               axis=-1), 8), 2)
    acc = np.round(savgol_filter(np.concatenate([np.hypot(ax, ay), ax]), window_length=min(8, n), polyorder=2,
                                 axis=-1), 8)
    jerk, lon_jerk = np.split(np.round(savgol_filter(acc, window_length=min(n, n), polyorder=2, deriv=1, delta=_DX,
                                                     axis=-1), 8), 2)
    adj = np.zeros_like(hd)                                                       # NAVSIM _phase_unwrap
    adj[..., 1:] = np.cumsum(np.round(np.diff(hd, axis=-1) / (2 * np.pi)), axis=-1)
    unwrapped = hd - 2 * np.pi * adj
    yaw_rate = np.round(savgol_filter(unwrapped, window_length=min(5, n), polyorder=2, deriv=1, delta=_DX, axis=-1), 8)
    yaw_acc = np.round(savgol_filter(unwrapped, window_length=min(5, n), polyorder=3, deriv=2, delta=_DX, axis=-1), 8)
    ok = (((lon > -4.05) & (lon < 2.40)).all(-1) & (np.abs(lat) < 4.89).all(-1) & (np.abs(jerk) < 8.37).all(-1) &
          (np.abs(lon_jerk) < 4.13).all(-1) & (np.abs(yaw_rate) < 0.95).all(-1) & (np.abs(yaw_acc) < 1.93).all(-1))
    return ok.astype(np.float64)


def _score_states(sc: _Scene, states):
    """All per-proposal metrics of simulated states (K, 41, 11); EP normalisation is left to the caller."""
    corners, center, cos, sin = _ego_geometry(states)
    multiple, non_drivable, oncoming, junction = _ego_areas(sc, corners, center, states[..., :2])
    at_risk = multiple | non_drivable
    nc, nc_t = no_at_fault_collisions(sc, states, corners, cos, sin, center, at_risk)
    ttc, ttc_t = time_to_collision(sc, states, cos, sin, center, at_risk | junction)
    return dict(nc=nc, dac=drivable_area_compliance(non_drivable), ddc=driving_direction_compliance(center, oncoming),
                progress=progress_raw(sc, center), ttc=ttc, c=comfort(states), nc_t=nc_t, ttc_t=ttc_t)


def _aggregate(met, norm_raw):
    """Spec §1.10 EP and §1.12 score. norm_raw: (K,) max of progress*NC*DAC over the proposals of each candidate's
    scorer call. EP = raw/max if max > 5 m, else 1 (0 where NC*DAC = 0)."""
    multi = met["nc"] * met["dac"]
    raw = met["progress"] * multi
    with np.errstate(divide="ignore", invalid="ignore"):
        ep = np.where(norm_raw > CFG.progress_distance_threshold, raw / norm_raw, np.where(multi == 0.0, 0.0, 1.0))
    w = np.array([CFG.progress_weight, CFG.ttc_weight, CFG.comfortable_weight, CFG.driving_direction_weight])
    weighted = (w[0] * ep + w[1] * met["ttc"] + w[2] * met["c"] + w[3] * met["ddc"]) / w.sum()
    return ep, multi * weighted


def _check_rows(trajectories):
    """(K, 8, 3) float array with invalid rows zeroed, and the (K,) validity mask (wrong shape or non-finite)."""
    try:
        arr = np.asarray(trajectories, np.float64)
        rows = list(arr) if arr.ndim == 3 else None
    except (ValueError, TypeError):
        rows = None
    if rows is None:
        rows = list(trajectories)
    valid = np.zeros(len(rows), bool)
    out = np.zeros((len(rows), 8, 3))
    for i, r in enumerate(rows):
        try:
            r = np.asarray(r, np.float64)
        except (ValueError, TypeError):
            continue
        if r.shape == (8, 3) and np.all(np.isfinite(r)):
            out[i], valid[i] = r, True
    return out, valid


def score(cache: MetricCache, trajectories, ep_mode: str = "pairwise") -> PDMResults:
    """PDM sub-scores of K candidates (K, 8, 3) (rear-axle poses at 0.5..4.0 s relative to the ego).

    ep_mode="pairwise": each candidate's EP is normalised against the PDM-Closed reference alone, exactly as
        NAVSIM's evaluation `pdm_score` (one scorer call per candidate). Every benchmark number uses this.
    ep_mode="batch": normalised against the best of the reference and all K candidates, as one `score_proposals`
        call (what anchor-label scripts such as WoTE's effectively do).
    Training targets (S*_sim, Stage II rewards) use "pairwise": it is the quantity the planner is evaluated on, and a
    candidate's label then does not depend on which other anchors happen to be scored with it.
    The reference is `cache.reference`, or `pdm_closed(cache)` (memoised) when it is None.
    Invalid rows (wrong shape, NaN/inf) get NaN scores and valid=False; they never affect the other rows.
    """
    if ep_mode not in ("pairwise", "batch"):
        raise ValueError(f"ep_mode must be 'pairwise' or 'batch', got {ep_mode!r}")
    sc = _prepare(cache)
    traj, valid = _check_rows(trajectories)
    ref = cache.reference if cache.reference is not None else pdm_closed(cache)
    ref = np.asarray(ref, np.float64)
    if sc.ref_key != ref.tobytes():
        sc.ref_metrics = _score_states(sc, simulate(cache, ref[None]))
        sc.ref_key = ref.tobytes()
    ref_raw = float(sc.ref_metrics["progress"][0] * sc.ref_metrics["nc"][0] * sc.ref_metrics["dac"][0])
    parts = []
    for i in range(0, len(traj), CFG.chunk):
        parts.append(_score_states(sc, simulate(cache, traj[i:i + CFG.chunk])))
    keys = ("nc", "dac", "ddc", "progress", "ttc", "c")
    met = {key: np.concatenate([p[key] for p in parts]) if parts else np.zeros(0) for key in keys}
    with np.errstate(invalid="ignore"):
        valid &= np.all([np.isfinite(met[key]) for key in keys], axis=0) if len(traj) else valid
    raw = met["progress"] * met["nc"] * met["dac"]
    if ep_mode == "pairwise":
        norm = np.maximum(raw, ref_raw)
    else:
        norm = np.full(len(raw), max([ref_raw] + list(raw[valid])))
    ep, total = _aggregate(met, norm)
    nan = np.where(valid, 1.0, np.nan)
    return PDMResults(met["nc"] * nan, met["dac"] * nan, ep * nan, met["ttc"] * nan, met["c"] * nan,
                      met["ddc"] * nan, total * nan, valid, met["progress"] * nan)


# ------------------------------------------------------------------------------------------------ PDM-Closed
def pdm_closed(cache: MetricCache) -> np.ndarray:
    """PDM-Closed reference (spec §1.10): 3 paths (centerline, +-1 m) x IDM at 0.2..1.0 of the speed limit = 15
    proposals; lead agents from a constant-velocity forecast of the objects present at t=0 and red-light polygons
    as stopped obstacles on the path; proposals simulated and scored (batch EP) against that forecast, best kept.
    Returns (8, 3) poses at 0.5..4.0 s relative to the ego rear axle. Memoised on the cache."""
    sc = _prepare(cache)
    if sc.pdm_closed is not None:
        return sc.pdm_closed.copy()
    ego = np.asarray(cache.ego, np.float64)
    cl = np.asarray(cache.centerline, np.float64)
    # obstacles at t=0: centre, half length/width, velocity (cache frame); red lights are stopped obstacles
    obs = [(b[0], b[1], b[3] / 2, b[4] / 2, b[5], b[6]) if t in AGENT_TYPES else (b[0], b[1], b[3] / 2, b[4] / 2, 0, 0)
           for b, p, t in zip(np.asarray(cache.obj_boxes), np.asarray(cache.obj_present), cache.obj_types)
           for b in [b[0]] if p[0]]
    for poly in cache.red_light_polygons:
        poly = np.asarray(poly, np.float64)
        lo, hi = poly.min(0), poly.max(0)
        obs.append(((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, *((hi - lo) / 2), 0.0, 0.0))
    obs = np.array(obs, np.float64).reshape(-1, 6)
    t = np.arange(1, 41) * DT                                                    # IDM steps (0.1 s)
    proposals = []
    for offset in (0.0, -1.0, 1.0):
        path = cl[:, :2] + offset * np.stack([-np.sin(cl[:, 2]), np.cos(cl[:, 2])], -1)
        seg = np.diff(path, axis=0)
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        s_ego = _project(path, arc, ego[None, :2])[0]
        s_obs, l_obs, tangent = _project(path, arc, obs[:, :2], lateral=True) if len(obs) else (np.zeros(0),) * 3
        v_along = (obs[:, 4:6] * tangent).sum(-1) if len(obs) else np.zeros(0)
        blocking = np.abs(l_obs) < HALF_WIDTH + np.maximum(obs[:, 3], obs[:, 2]) if len(obs) else np.zeros(0, bool)
        for frac in (0.2, 0.4, 0.6, 0.8, 1.0):
            v0, s, v, traj_s = max(float(np.hypot(ego[3], ego[4])), 0.0), s_ego, None, []
            v = v0
            for step_t in t:
                # lead: nearest blocking obstacle ahead, moved at constant velocity along the path
                pos = s_obs + v_along * (step_t - DT) - np.maximum(obs[:, 2], obs[:, 3]) if len(obs) else s_obs
                ahead = blocking & (pos > s)
                gap, v_lead = np.inf, v
                if ahead.any():
                    j = np.argmin(np.where(ahead, pos, np.inf))
                    gap, v_lead = pos[j] - s - FRONT_LENGTH, max(v_along[j], 0.0)
                v_target = frac * cache.speed_limit
                s_star = 1.0 + v * 1.5 + v * (v - v_lead) / (2 * math.sqrt(1.5 * 3.0))
                acc = 1.5 * (1 - (v / v_target) ** 4 - (s_star / max(gap, 1e-3)) ** 2 if gap < np.inf else
                             1 - (v / v_target) ** 4)
                acc = min(max(acc, -3.0), 1.5)
                v_next = max(v + acc * DT, 0.0)
                s += (v + v_next) / 2 * DT
                v = v_next
                traj_s.append(s)
            poses = _path_poses(path, arc, np.array(traj_s)[4::5])             # (8, 3) at 0.5..4.0 s
            proposals.append(_to_relative(ego, poses))
    proposals = np.array(proposals)
    forecast = _forecast_cache(cache)
    fsc = _prepare(forecast)
    met = _score_states(fsc, simulate(forecast, proposals))
    raw = met["progress"] * met["nc"] * met["dac"]
    ep, total = _aggregate(met, np.full(len(raw), raw.max()))
    sc.pdm_closed = proposals[int(np.argmax(total))]
    return sc.pdm_closed.copy()


def _project(path, arc, pts, lateral=False):
    """Arc length (and signed lateral offset, unit tangent) of points on a polyline."""
    a, d = path[:-1], np.diff(path, axis=0)
    l2 = np.maximum((d * d).sum(-1), 1e-12)
    rel = pts[:, None] - a
    f = np.clip((rel * d).sum(-1) / l2, 0, 1)
    dist = ((rel - f[..., None] * d) ** 2).sum(-1)
    j = dist.argmin(1)
    s = arc[j] + f[np.arange(len(pts)), j] * np.sqrt(l2[j])
    if not lateral:
        return s
    tan = d[j] / np.sqrt(l2[j])[:, None]
    r = rel[np.arange(len(pts)), j]
    return s, tan[:, 0] * r[:, 1] - tan[:, 1] * r[:, 0], tan


def _path_poses(path, arc, s):
    """Poses (x, y, heading) at arc lengths s along a polyline (clamped to its ends)."""
    s = np.clip(s, 0, arc[-1])
    j = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(path) - 2)
    f = (s - arc[j]) / np.maximum(arc[j + 1] - arc[j], 1e-12)
    xy = path[j] + f[:, None] * (path[j + 1] - path[j])
    d = path[j + 1] - path[j]
    return np.concatenate([xy, np.arctan2(d[:, 1], d[:, 0])[:, None]], axis=1)


def _to_relative(ego, poses):
    """Cache-frame poses -> poses relative to the ego rear axle."""
    c, s = math.cos(ego[2]), math.sin(ego[2])
    dx, dy = poses[:, 0] - ego[0], poses[:, 1] - ego[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(poses[:, 2] - ego[2])], -1)


def _forecast_cache(cache: MetricCache) -> MetricCache:
    """Copy of the cache whose objects are those present at t=0, moved at constant velocity (PDM-Closed's view)."""
    keep = np.asarray(cache.obj_present, bool)[:, 0]
    b0 = np.asarray(cache.obj_boxes, np.float64)[keep, 0]
    agent = np.array([t in AGENT_TYPES for t, k in zip(cache.obj_types, keep) if k], bool)
    vel = b0[:, 5:7] * agent[:, None]
    boxes = np.repeat(b0[:, None], 11, axis=1)
    boxes[..., :2] += vel[:, None] * (np.arange(11) * 0.5)[None, :, None]
    return MetricCache(cache.ego, [t for t, k in zip(cache.obj_tokens, keep) if k],
                       [t for t, k in zip(cache.obj_types, keep) if k], boxes, np.ones(boxes.shape[:2], bool),
                       cache.drivable_polygons, cache.drivable_types, cache.lane_polygons, cache.lane_ids,
                       cache.route_lane_ids, cache.centerline, np.zeros((8, 3)), cache.speed_limit,
                       drivable_holes=cache.drivable_holes, lane_holes=cache.lane_holes)


# ------------------------------------------------------------------------------------------------ CSV
CSV_COLUMNS = ("token", "valid", "no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
               "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score")


def write_csv(path, tokens, results) -> float:
    """NAVSIM's CSV (spec §4): an unnamed index column, one row per scene, then the `average` row = mean over valid
    rows of each column (per-scene scores averaged, never recombined). `results`: one PDMResults with (N,) arrays
    (one row per scene) or a list of per-scene PDMResults of length 1. Returns the average score."""
    if isinstance(results, PDMResults):
        results = [results]
    cols = {f.name: np.concatenate([np.atleast_1d(getattr(r, f.name)) for r in results]) for f in fields(PDMResults)}
    if len(cols["score"]) != len(tokens):
        raise ValueError(f"write_csv: {len(tokens)} tokens for {len(cols['score'])} result rows")
    metrics = CSV_COLUMNS[2:]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([""] + list(CSV_COLUMNS))
        for i, tok in enumerate(tokens):
            w.writerow([i, tok, bool(cols["valid"][i])] + ["" if np.isnan(cols[m][i]) else repr(float(cols[m][i]))
                                                           for m in metrics])
        avg = [float(np.nanmean(cols[m])) if np.any(~np.isnan(cols[m])) else float("nan") for m in metrics]
        w.writerow([len(tokens), "average", bool(np.all(cols["valid"]))] + [repr(a) for a in avg])
    return avg[-1]


# ------------------------------------------------------------------------------------------------ benchmark
def benchmark_scene(n_objects=24, seed=0) -> MetricCache:
    """Synthetic 2-lane road with a 0.5 m shoulder: 10 sections x (1 roadblock + 2 lanes) = 30 map polygons, and
    `n_objects` objects (moving vehicles in both lanes, pedestrians and cyclists near the edges, cones and barriers
    on the shoulder); ego at 10 m/s in the right lane."""
    rng = np.random.default_rng(seed)
    polys, types, lanes, ids = [], [], [], []
    for i in range(10):
        x0, x1 = -50.0 + 30 * i, -20.0 + 30 * i
        polys.append(np.array([[x0, -2.25], [x1, -2.25], [x1, 5.75], [x0, 5.75]]))
        types.append("ROADBLOCK")
        for j, (y0, y1) in enumerate(((-1.75, 1.75), (1.75, 5.25))):
            lanes.append(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
            ids.append(f"lane_{i}_{j}")
    kinds = ["vehicle"] * 12 + ["pedestrian"] * 4 + ["bicycle"] * 3 + ["traffic_cone"] * 3 + ["barrier"] * 2
    kinds = [kinds[m % len(kinds)] for m in range(n_objects)]
    boxes, tk = np.zeros((n_objects, 11, 7)), np.arange(11) * 0.5
    for m, typ in enumerate(kinds):
        if typ == "vehicle":      # in a lane, >= 12 m away from the ego, 4..14 m/s
            size, y, v = (4.8, 2.0), rng.choice([0.0, 3.5]), rng.uniform(4, 14)
            x = rng.choice([-1, 1]) * rng.uniform(12, 60) + (20 if m % 3 else 0)
        elif typ in ("pedestrian", "bicycle"):
            size, y, v, x = ((0.6, 0.6) if typ == "pedestrian" else (1.8, 0.7)), rng.choice([-3.0, 7.0]), \
                rng.uniform(0.5, 2), rng.uniform(0, 100)
        else:
            size, y, v, x = (0.5, 0.5), rng.choice([-2.0, 5.5]), 0.0, rng.uniform(10, 100)
        boxes[m, :, 0], boxes[m, :, 1], boxes[m, :, 3], boxes[m, :, 4], boxes[m, :, 5] = x + v * tk, y, *size, v
    cl = np.stack([np.arange(-50, 250.0), np.zeros(300), np.zeros(300)], 1)
    return MetricCache(np.array([0, 0, 0, 10.0, 0, 0, 0]), [f"obj_{m}" for m in range(n_objects)], kinds, boxes,
                       np.ones((n_objects, 11), bool), polys, types, lanes, ids, ids[::2], cl)


def benchmark_candidates(k, seed=1):
    """k random smooth candidates: speeds 2..14 m/s, lateral moves of -0.5..4 m (lane changes), mild curvature."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, 9) * 0.5
    v, lat, yaw = rng.uniform(2, 14, (k, 1)), rng.uniform(-0.5, 4.0, (k, 1)), rng.uniform(-0.02, 0.02, (k, 1))
    x = v * t
    y = lat * (1 - np.cos(np.pi * t / 4)) / 2 + yaw * x ** 2 / 20
    h = np.arctan2(np.gradient(y, axis=1), np.gradient(x, axis=1) + 1e-6)
    return np.stack([x, y, h], -1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmark", action="store_true", help="print trajectories/s for K=256 and K=8192")
    ap.add_argument("--repeats", type=int, default=5, help="timed repetitions per K (best and median reported)")
    args = ap.parse_args()
    if not args.benchmark:
        ap.print_help()
        return
    cache = benchmark_scene()
    t0 = time.perf_counter()
    cache.reference = pdm_closed(cache)
    score(cache, benchmark_candidates(1))
    print(f"scene: {len(cache.obj_tokens)} objects, {len(cache.drivable_polygons) + len(cache.lane_polygons)} map "
          f"polygons; per-scene preparation + PDM-Closed {1e3 * (time.perf_counter() - t0):.1f} ms (once per scene)")
    for k in (256, 8192):
        cand = benchmark_candidates(k)
        times = []
        for _ in range(args.repeats if k == 256 else max(1, args.repeats // 2)):
            t0 = time.perf_counter()
            res = score(cache, cand)
            times.append(time.perf_counter() - t0)
        best, med = min(times), float(np.median(times))
        print(f"K={k:5d}: {k / best:8.0f} traj/s best, {k / med:8.0f} traj/s median ({1e3 * med:.1f} ms per call; "
              f"mean PDMS {np.nanmean(res.score):.3f}, valid {res.valid.sum()}/{k})")


if __name__ == "__main__":
    main()
