"""NAVSIM v1.1 PDM score (PDMS): simulation, metrics, PDM-Closed reference, CSV.

Re-implements NAVSIM v1.1's `pdm_score` (navsim branch v1.1, 3e8291b) vectorised over the K candidates of a scene,
following `shared/spec/navsim_pdm_v1.md` (cited as "spec §x"); tests/test_scorer.py checks it against 19 golden
scenes scored by NAVSIM itself.

    python scorer.py --benchmark        # trajectories/s on one thread, K=256 and K=8192

One scene (MetricCache), K candidates (K, 8, 3) of rear-axle poses at 0.5..4.0 s -> 41 states at 10 Hz -> LQR +
kinematic bicycle re-simulation -> ego boxes -> NC, DAC, DDC, EP, TTC, C -> NC * DAC * (5 EP + 5 TTC + 2 C) / 12.
"""
import argparse
import csv
import math
import os
import pickle
import time

if __name__ == "__main__":                      # single-threaded BLAS for the benchmark (must precede numpy)
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")
from dataclasses import dataclass, field, replace
from typing import List, Optional

import numpy as np
from scipy.signal import savgol_filter

# NAVSIM's object type names (navsim_scenario_utils.annotations_to_detection_tracks), minus "ego".
OBJECT_TYPES = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object")
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")
DRIVABLE_TYPES = ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA", "DRIVABLE_AREA")
# Chrysler Pacifica (nuPlan get_pacifica_parameters, spec §1.2): MetricCache's default ego; poses are rear-axle poses.
EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER, WHEEL_BASE = 5.176, 2.297, 1.461, 3.089
DT, N_STATES, N_FRAMES = 0.1, 41, 51          # 10 Hz; 41 simulated states (0..4 s); 51 observation frames (0..5 s)
X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACC = range(11)   # NAVSIM StateIndex

@dataclass
class PDMConfig:
    """The constants of NAVSIM v1.1's PDMScorerConfig, LQR tracker and bicycle model (spec §1.3, §1.13)."""
    weights: tuple = (5.0, 5.0, 2.0, 0.0)        # EP, TTC, C, DDC weights (DDC reported only in v1.1)
    progress_distance_threshold: float = 5.0     # m, EP normaliser threshold (strict >)
    ttc_stopped_speed: float = 5e-3              # m/s, TTC skips steps with ego speed below this
    stopped_speed: float = 5e-2                  # m/s, ego-stopped and track-stopped thresholds of NC
    ddc: tuple = (10, 2.0, 6.0)                  # DDC window (steps = 1.0 s), 1 / 0.5 / 0 bounds (m)
    lqr_lon: tuple = (10.0, 1.0)                 # longitudinal LQR Q, R
    lqr_lat: tuple = (1.0, 10.0, 0.0, 1.0)       # lateral LQR Q (lateral error, heading error, steering), R
    horizon: int = 10                            # LQR tracking horizon (steps)
    fit_penalties: tuple = (1e-4, 1e-2, 1e-10)   # profile fits: jerk, curvature rate, initial curvature
    stopping: tuple = (0.5, 0.2)                 # stopping controller: P gain, engage below this speed (m/s)
    max_steering: float = math.pi / 3            # rad, bicycle model steering limit
    tau: tuple = (0.2, 0.05)                     # s, low-pass time constants of acceleration and steering
    chunk: int = 1024                            # candidates per vectorised chunk (bounds memory at large K)

CFG = PDMConfig()

@dataclass
class MetricCache:
    """One scene's evaluator inputs, in the scene's current rear-axle frame (x forward, y left, CCW heading).
    Candidate and reference poses are relative to the ego rear axle `ego[:3]`: (0, 0, 0) for caches in the local
    frame; a global ego pose works too (tests/golden.py keeps NAVSIM's global frame)."""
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
    red_light_polygons: List[np.ndarray] = field(default_factory=list)  # PDM-Closed only (v1.1 scoring ignores them)
    drivable_holes: List[List[np.ndarray]] = field(default_factory=list)  # optional holes per drivable polygon
    lane_holes: List[List[np.ndarray]] = field(default_factory=list)      # optional holes per lane polygon
    # the ego car (nuPlan VehicleParameters): NAVSIM's Pacifica by default; real.py sets the car that recorded a log
    ego_length: float = EGO_LENGTH       # m, box length (NC, DAC, TTC, DDC, EP and PDM-Closed use the ego box)
    ego_width: float = EGO_WIDTH         # m, box width
    ego_rear_axle_to_center: float = REAR_AXLE_TO_CENTER   # m, box centre ahead of the rear axle
    ego_wheel_base: float = WHEEL_BASE   # m, of the LQR tracker and the kinematic bicycle model

    def validate(self) -> "MetricCache":
        """Raise ValueError naming the first malformed field (shape, finiteness, type names, id consistency)."""
        def check(ok, name, what):
            if not ok:
                raise ValueError(f"MetricCache.{name}: {what}")

        def arr(name, shape, finite=True):
            a = np.asarray(getattr(self, name))
            check(a.ndim == len(shape) and all(s is None or a.shape[i] == s for i, s in enumerate(shape)), name,
                  f"expected shape {shape}, got {a.shape}")
            check(not finite or np.all(np.isfinite(a)), name, "non-finite values")
            return a
        arr("ego", (7,))
        m = len(self.obj_tokens)
        check(len(set(self.obj_tokens)) == m, "obj_tokens", "duplicate tokens")
        boxes, present = arr("obj_boxes", (m, 11, 7), False), arr("obj_present", (m, 11), False)
        check(np.all(np.isfinite(boxes[present.astype(bool)])), "obj_boxes", "non-finite values in a present keyframe")
        check(len(self.obj_types) == m, "obj_types", f"{len(self.obj_types)} entries for {m} tokens")
        for name, allowed in (("obj_types", OBJECT_TYPES), ("drivable_types", DRIVABLE_TYPES)):
            bad = [t for t in getattr(self, name) if t not in allowed]
            check(not bad, name, f"unknown type {bad[:1]}, not in {allowed}")
        for name, tname in (("drivable_polygons", "drivable_types"), ("lane_polygons", "lane_ids")):
            polys, types = getattr(self, name), getattr(self, tname)
            check(len(types) == len(polys), tname, f"{len(types)} entries for {len(polys)} {name}")
            for p in map(np.asarray, polys):
                check(p.ndim == 2 and p.shape[1] == 2 and len(p) >= 3 and np.all(np.isfinite(p)), name,
                      f"each polygon must be a finite (P>=3, 2) array, got {p.shape}")
        check(len(arr("centerline", (None, 3))) >= 2, "centerline", "needs >= 2 points")
        if self.reference is not None:
            arr("reference", (8, 3))
        for name in ("speed_limit", "ego_length", "ego_width", "ego_rear_axle_to_center", "ego_wheel_base"):
            check(np.isfinite(getattr(self, name)) and getattr(self, name) > 0, name, "must be a positive number")
        return self

    def __getstate__(self):                      # never pickle the per-scene precomputation
        return {k: v for k, v in self.__dict__.items() if k != "_prep"}

# The paper's five sub-scores (Eq. 6, Table I) in the project's one order, and the PDMResults field of each. Every
# (K, 5) array of sub-scores (S*_sim, S_sim, S_eval) has its columns in this order; PDMResults.subscores() builds one.
METRICS = ("NC", "DAC", "EP", "TTC", "C")
METRIC_FIELDS = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
                 "comfort")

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

    def subscores(self) -> np.ndarray:
        """(K, 5) float array of NC, DAC, EP, TTC, C (METRICS order)."""
        return np.stack([getattr(self, k) for k in METRIC_FIELDS], -1)


# ------------------------------------------------------------------------------------------------ per-scene prep
def _ring_edges(rings):
    """Edges (E, 4) x1, y1, x2, y2 of closed rings (exterior and holes together: the crossing parity handles holes)."""
    rings = [np.asarray(r, np.float64)[:-1 if np.array_equal(r[0], r[-1]) else None] for r in rings]
    return np.concatenate([np.concatenate([r, np.roll(r, -1, axis=0)], axis=1) for r in rings])

def _interpolate_objects(c: MetricCache):
    """Spec §1.4: 11 keyframes -> 51 frames (linear, unwrapped heading); no extrapolation; single-keyframe tracks
    frozen in every frame; size and velocity (hence 'stopped') from the first appearance."""
    m, boxes = len(c.obj_tokens), np.asarray(c.obj_boxes, np.float64)
    t_key, t_frame = np.arange(11, dtype=np.float64) * 0.5, np.arange(N_FRAMES, dtype=np.float64) * DT
    xyh, present, size, speed = np.zeros((m, N_FRAMES, 3)), np.zeros((m, N_FRAMES), bool), np.zeros((m, 2)), np.zeros(m)
    for i, k in enumerate(map(np.flatnonzero, np.asarray(c.obj_present, bool))):
        if len(k) == 0:
            continue
        first = boxes[i, k[0]]
        size[i], speed[i] = first[3:5], math.hypot(first[5], first[6]) if c.obj_types[i] in AGENT_TYPES else 0.0
        # present only within [first, last] keyframe, except a single-keyframe track: there in all 51 frames (quirk)
        present[i] = True if len(k) == 1 else (t_key[k[0]] <= t_frame) & (t_frame <= t_key[k[-1]])
        f = np.flatnonzero(present[i])
        for j, vals in enumerate((boxes[i, k, 0], boxes[i, k, 1], np.unwrap(boxes[i, k, 2]))):
            xyh[i, f, j] = np.interp(t_frame[f], t_key[k], vals)
        xyh[i, f, 2] = _wrap(xyh[i, f, 2])
    return xyh, present, size, speed

class _Scene:
    """Everything of a MetricCache that does not depend on the candidates, computed once per cache."""
    def __init__(self, c: MetricCache):
        xyh, self.present, size, speed = _interpolate_objects(c)
        self.obj_xy, self.obj_cos, self.obj_sin = xyh[..., :2], np.cos(xyh[..., 2]), np.sin(xyh[..., 2])
        self.obj_hl, self.obj_hw = size[:, 0] / 2, size[:, 1] / 2                 # (M,) half length / width
        self.obj_radius = np.hypot(self.obj_hl, self.obj_hw)
        self.obj_xy_far = np.where(self.present[..., None], self.obj_xy, 1e12)   # absent objects never meet
        agent = np.array([t in AGENT_TYPES for t in c.obj_types], bool)
        self.obj_stopped = ~agent | (speed <= CFG.stopped_speed)                 # nuPlan is_track_stopped
        self.obj_value = np.where(agent, 0.0, 0.5)                               # NC value of an at-fault hit
        edges = lambda polys, holes: [_ring_edges([p, *h]) for p, h in zip(polys, [*holes] + [[]] * len(polys))]
        bbox = lambda e: np.r_[e[:, [0, 2]].min(), e[:, [1, 3]].min(), e[:, [0, 2]].max(), e[:, [1, 3]].max()]
        self.drivable = [(e, bbox(e)) for e in edges(c.drivable_polygons, c.drivable_holes)]   # (edges, bbox) pairs
        self.lanes = [(e, bbox(e)) for e in edges(c.lane_polygons, c.lane_holes)]
        self.drivable_types, self.lane_on_route = list(c.drivable_types), [i in c.route_lane_ids for i in c.lane_ids]
        cl = np.asarray(c.centerline, np.float64)[:, :2]
        self.seg_a, self.seg_d = cl[:-1], np.diff(cl, axis=0)                    # (S, 2) centerline segments
        len2 = (self.seg_d ** 2).sum(-1)
        self.seg_len, self.seg_inv_len2 = np.sqrt(len2), np.divide(1.0, len2, out=np.zeros_like(len2), where=len2 > 0)
        self.seg_start = np.concatenate([[0.0], np.cumsum(self.seg_len)[:-1]])
        self.ref_key, self.ref_metrics, self.pdm_closed = None, None, None
        self.ego_hl, self.ego_hw, self.ego_c = c.ego_length / 2, c.ego_width / 2, c.ego_rear_axle_to_center

def _prepare(c: MetricCache) -> _Scene:
    """Validate, then return the per-scene precomputation memoised on the cache (rebuilt if any input changed)."""
    key = hash(pickle.dumps({k: v for k, v in c.validate().__dict__.items() if k not in ("_prep", "reference")}))
    if c.__dict__.get("_prep", (None,))[0] != key:
        c.__dict__["_prep"] = (key, _Scene(c))
    return c.__dict__["_prep"][1]


# ------------------------------------------------------------------------------------------------ geometry
def _crossing_inside(qx, qy, edges):
    """Crossing-number point-in-polygon, strict interior (points on an edge are outside, as shapely `contains`).
    qx, qy: (n,) -> (n,) bool; edges: (E, 4) x1, y1, x2, y2 of all rings (holes flip the parity)."""
    span = (np.minimum(edges[:, 1], edges[:, 3]) <= qy.max()) & (np.maximum(edges[:, 1], edges[:, 3]) >= qy.min())
    odd, on_edge = np.zeros(qx.shape, bool), np.zeros(qx.shape, bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for x1, y1, x2, y2 in edges[span]:                                       # edges that can matter
            dy = qy - y1
            odd ^= ((y1 > qy) != (y2 > qy)) & (qx < x1 + dy * (x2 - x1) / (y2 - y1))   # half-open rule
            on_edge |= ((x2 - x1) * dy == (y2 - y1) * (qx - x1)) & (qx >= min(x1, x2)) & (qx <= max(x1, x2)) & \
                       (qy >= min(y1, y2)) & (qy <= max(y1, y2))                 # on an edge -> outside
    return odd & ~on_edge

class _Points:
    """Points (N, 2) bucketed once by x (radix sort of 1 m bins): each polygon visits only those of its x-range."""
    def __init__(self, flat):
        self.x0 = np.nanmin(flat[:, 0]) if np.isfinite(flat[:, 0]).any() else 0.0
        key = self._bin(np.nan_to_num(flat[:, 0], nan=np.inf))
        self.order = np.argsort(key, kind="stable")                              # radix sort for uint16
        self.key, self.sx, self.sy = key[self.order], flat[self.order, 0], flat[self.order, 1]

    def _bin(self, x):
        return np.clip(np.nan_to_num(x - self.x0, posinf=65535.0, neginf=0.0), 0, 65535).astype(np.uint16)

    def inside(self, edges, bbox):
        """(N,) bool in the original order: strictly inside the polygon with these edges and bounding box."""
        out = np.zeros(self.sx.shape, bool)
        lo, hi = (np.searchsorted(self.key, self._bin(b), side) for b, side in ((bbox[0], "left"), (bbox[2], "right")))
        sx, sy = self.sx[lo:hi], self.sy[lo:hi]
        idx = np.flatnonzero((sx > bbox[0]) & (sx < bbox[2]) & (sy > bbox[1]) & (sy < bbox[3]))
        if len(idx):
            out[self.order[idx + lo]] = _crossing_inside(sx[idx], sy[idx], edges)
        return out

def _boxes_overlap(d, ca, sa, la, wa, cb, sb, lb, wb):
    """Separating-axis test of oriented rectangles A, B (touching counts, as shapely `intersects`).
    d: (n, 2) centre offset B - A; c*, s*: heading cos/sin; l*, w*: half length/width; all (n,)."""
    c, s = np.abs(ca * cb + sa * sb), np.abs(ca * sb - sa * cb)                  # |u_a . u_b|, |u_a . v_b|
    dua, dva = np.abs(d[:, 0] * ca + d[:, 1] * sa), np.abs(-d[:, 0] * sa + d[:, 1] * ca)
    dub, dvb = np.abs(d[:, 0] * cb + d[:, 1] * sb), np.abs(-d[:, 0] * sb + d[:, 1] * cb)
    return ((dua <= la + lb * c + wb * s) & (dva <= wa + lb * s + wb * c) &
            (dub <= lb + la * c + wa * s) & (dvb <= wb + la * s + wa * c))

def _relative_angle(rx, ry, h, ox, oy):
    """nuPlan's relative angle: arccos(ego heading . unit(object - ego rear axle)), NaN at zero distance (no clip)."""
    vx, vy, n = ox - rx, oy - ry, np.hypot(ox - rx, oy - ry)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.arccos(np.cos(h) * (vx / n) + np.sin(h) * (vy / n))

def _ego_geometry(states, hl=EGO_LENGTH / 2, hw=EGO_WIDTH / 2, c=REAR_AXLE_TO_CENTER):
    """Spec §1.2: centre (K, T, 2) = rear axle + c along heading; corners FL, RL, RR, FR (K, T, 4, 2) at +-hl, +-hw."""
    cos, sin = np.cos(states[..., HEADING]), np.sin(states[..., HEADING])
    cx, cy = states[..., X] + c * cos, states[..., Y] + c * sin
    corners = np.empty(states.shape[:-1] + (4, 2))
    for i, (lon, lat) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        lon, lat = lon * hl, lat * hw
        corners[..., i, 0], corners[..., i, 1] = cx + lon * cos - lat * sin, cy + lon * sin + lat * cos
    return corners, np.stack([cx, cy], axis=-1), cos, sin


# ------------------------------------------------------------------------------------------------ simulation
_wrap = lambda a: np.arctan2(np.sin(a), np.cos(a))                             # NAVSIM normalize_angle
_principal = lambda a: (a + np.pi) % (2 * np.pi) - np.pi                        # nuPlan principal_value

def interpolate_poses(ego, traj):
    """Spec §1.1 steps 3-4: (K, 8, 3) poses relative to the ego rear axle -> (K, 41, 3) in the cache frame.
    The real initial pose is prepended at t=0; x, y linear, heading unwrapped then linear (interp1d in us)."""
    c, s = math.cos(ego[2]), math.sin(ego[2])                                    # relative_to_absolute_poses:
    glob = np.stack([ego[0] + c * traj[..., 0] - s * traj[..., 1], ego[1] + s * traj[..., 0] + c * traj[..., 1],
                     _wrap(ego[2] + traj[..., 2])], -1)
    knots = np.concatenate([np.broadcast_to(ego[:3], (len(traj), 1, 3)), glob], axis=1)
    knots[..., 2] = np.unwrap(knots[..., 2], axis=1)
    t_knot, t = np.arange(9) * 500000, np.arange(N_STATES) * 100000              # us
    hi = np.clip(np.searchsorted(t_knot, t, side="left"), 1, 8)
    lo = hi - 1
    out = (knots[:, hi] - knots[:, lo]) / (t_knot[hi] - t_knot[lo])[:, None] * (t - t_knot[lo])[:, None] + knots[:, lo]
    out[..., 2] = _principal(out[..., 2])
    return out

def _velocity_fit_matrix(m=N_STATES - 1, dt=DT):
    """pinv(A^T A + jerk R^T R) of the velocity least squares (batch_lqr_utils). A^T A does not depend on the
    headings (cos^2 + sin^2 = 1): entry (j, k) = c_j c_k (m - max(j, k)), c_0 = dt, c_j = dt^2."""
    c, j = np.r_[dt, np.full(m - 1, dt * dt)], np.arange(m)
    ata = c[:, None] * c[None, :] * (m - np.maximum(j[:, None], j[None, :]))
    # nuPlan's banded "difference" matrix: its second assignment overwrites the first, leaving -I plus one +1 in the
    # last column, so the "jerk" penalty is in effect a penalty on the accelerations. Reproduced as is.
    r = np.zeros((m - 2, m))                                                    # columns: v0, a_0..a_{m-2}
    r[:, 1:m - 1], r[-1, -1] = -np.eye(m - 2), 1.0
    return np.linalg.pinv(ata + CFG.fit_penalties[0] * r.T @ r), c

def _lateral_coefficients(hz=CFG.horizon):
    """With v_k = v + k*alpha (constant acceleration, k = 0..hz-1), every entry of NAVSIM's composed lateral system
    x_N = A x_0 + B u + g is a polynomial in (v, alpha) with these coefficients; g is linear in kappa_k as well."""
    k = np.arange(hz, dtype=np.float64)
    rest, later = hz - 1 - k, np.array([k[i + 1:].sum() for i in range(hz)])     # count / index sum of later steps
    c1, c2, c3 = rest, k * rest + later, k * later                               # kappa_k weights of g
    poly = dict(a01=(hz, k.sum()), a02=(c1.sum(), c2.sum(), c3.sum()), b1=(rest.sum(), later.sum()),
                b0=((k * c1).sum(), (k * c2).sum(), (k * c3).sum()))
    return poly, np.stack([np.ones(hz), k, c1, c2, c3], axis=1)                  # (hz, 5) kappa weights

_VEL_PINV, _VEL_C = _velocity_fit_matrix()
_LAT, _LAT_KAPPA = _lateral_coefficients()

def _fit_profiles(poses):
    """Spec §1.3 reference profiles: regularised least squares of (v0, accelerations) and (kappa0, curvature rates)
    from the reference poses only -> velocity, curvature profiles (K, 40)."""
    dxy, h = np.diff(poses[..., :2], axis=1), poses[:, :-1, 2]                   # (K, 40, 2), (K, 40)
    u = np.cos(h) * dxy[..., 0] + np.sin(h) * dxy[..., 1]
    sol = (_VEL_C * np.cumsum(u[:, ::-1], axis=1)[:, ::-1]) @ _VEL_PINV.T        # A^T y -> (v0, a_0..a_38)
    v = sol[:, :1] + np.pad(np.cumsum(sol[:, 1:] * DT, axis=1), ((0, 0), (1, 0)))
    # Curvature: minimise sum (v_i dt k_i - dh_i)^2 + (lambda/dt^2) sum (k_i - k_{i-1})^2 + eps k_0^2 over the
    # profile k itself (same minimiser as NAVSIM's pinv over (k0, rates)); tridiagonal -> Thomas algorithm.
    w, mu, n = v * DT, CFG.fit_penalties[1] / DT ** 2, v.shape[1]
    diag, rhs = w * w + 2 * mu, w * _wrap(np.diff(poses[..., 2], axis=1))
    diag[:, 0] += CFG.fit_penalties[2] - mu
    diag[:, -1] -= mu
    cp, dp, kappa = np.empty_like(w), np.empty_like(w), np.empty_like(w)
    cp[:, 0], dp[:, 0] = -mu / diag[:, 0], rhs[:, 0] / diag[:, 0]
    for i in range(1, n):
        den = diag[:, i] + mu * cp[:, i - 1]
        cp[:, i], dp[:, i] = -mu / den, (rhs[:, i] + mu * dp[:, i - 1]) / den
    kappa[:, -1] = dp[:, -1]
    for i in range(n - 2, -1, -1):
        kappa[:, i] = dp[:, i] - cp[:, i] * kappa[:, i + 1]
    return v, kappa

def _simulate_poses(ego, ref, L=WHEEL_BASE):
    """Spec §1.3: batch LQR tracker + kinematic bicycle (wheel base L), 40 steps of 0.1 s from the logged state."""
    k, hz, (q0, q1, _, r_lat), (q_lon, r_lon) = len(ref), CFG.horizon, CFG.lqr_lat, CFG.lqr_lon
    v_prof, kappa = _fit_profiles(ref)
    kappa = np.concatenate([kappa, np.repeat(kappa[:, -1:], hz, axis=1)], axis=1)
    s = np.zeros((k, N_STATES, 11))
    s[:, 0, :7] = ego
    x, y, h, v, a = (s[:, 0, i].copy() for i in (X, Y, HEADING, VX, AX))
    d, w, b_lon = np.zeros(k), np.zeros(k), hz * DT
    for t in range(N_STATES - 1):
        hr = ref[:, t, 2]                                                        # errors w.r.t. the pose at index t
        e_lat, e_head = -(x - ref[:, t, 0]) * np.sin(hr) + (y - ref[:, t, 1]) * np.cos(hr), _wrap(h - hr)
        v_ref = v_prof[:, min(t + hz, v_prof.shape[1] - 1)]
        stop = (v_ref <= CFG.stopping[1]) & (v <= CFG.stopping[1])
        acc_cmd = np.where(stop, -CFG.stopping[0] * (v - v_ref),
                           -1.0 / (b_lon * q_lon * b_lon + r_lon) * b_lon * q_lon * (v - v_ref))
        # lateral LQR (batch_lqr._lateral_lqr_controller) over the horizon, x_N = A x_0 + B u + g with
        # A_k = I + v_k dt E01 + v_k dt / L E12, in closed form (see _lateral_coefficients)
        al = acc_cmd * DT
        ks = kappa[:, t:t + hz] @ _LAT_KAPPA                                     # (K, 5) weighted curvature sums
        vv, va, aa = v * v, v * al, al * al
        a01 = DT * (_LAT["a01"][0] * v + _LAT["a01"][1] * al)
        a02 = DT * DT / L * (_LAT["a02"][0] * vv + _LAT["a02"][1] * va + _LAT["a02"][2] * aa)
        b0 = DT ** 3 / L * (_LAT["b0"][0] * vv + _LAT["b0"][1] * va + _LAT["b0"][2] * aa)
        b1 = DT * DT / L * (_LAT["b1"][0] * v + _LAT["b1"][1] * al)
        err0 = e_lat + a01 * e_head + a02 * d - DT * DT * (vv * ks[:, 2] + va * ks[:, 3] + aa * ks[:, 4])
        err1 = _wrap(e_head + a01 / L * d - DT * (v * ks[:, 0] + al * ks[:, 1]))
        rate_cmd = np.where(stop, 0.0, -(b0 * q0 * err0 + b1 * q1 * err1) / (b0 * b0 * q0 + b1 * b1 * q1 + r_lat))
        # kinematic bicycle with first-order command delays; derivatives use the current v and steering
        a_new = DT / (DT + CFG.tau[0]) * (acc_cmd - a) + a
        rate = (DT / (DT + CFG.tau[1]) * ((DT * rate_cmd + d) - d) + d - d) / DT
        x, y = x + v * np.cos(h) * DT, y + v * np.sin(h) * DT
        h = _principal(h + v * np.tan(d) / L * DT)
        v = v + a_new * DT
        d = np.clip(d + rate * DT, -CFG.max_steering, CFG.max_steering)
        w_new = v * np.tan(d) / L
        st = s[:, t + 1]
        st[:, X], st[:, Y], st[:, HEADING], st[:, VX], st[:, AX] = x, y, h, v, a_new
        st[:, STEER], st[:, STEER_RATE], st[:, YAW_RATE], st[:, YAW_ACC] = d, rate, w_new, (w_new - w) / DT
        a, w = a_new, w_new
    return s

def simulate(cache: MetricCache, trajectories) -> np.ndarray:
    """(K, 8, 3) rear-axle poses at 0.5..4.0 s relative to the ego -> (K, 41, 11) simulated states (NAVSIM layout,
    cache frame). Rows are independent: a NaN row gives NaN states and leaves the others unchanged."""
    traj, ego = np.asarray(trajectories, np.float64), np.asarray(cache.ego, np.float64)
    if traj.ndim != 3 or traj.shape[1:] != (8, 3):
        raise ValueError(f"trajectories: expected (K, 8, 3), got {traj.shape}")
    with np.errstate(all="ignore"):
        return _simulate_poses(ego, interpolate_poses(ego, traj), float(cache.ego_wheel_base))


# ------------------------------------------------------------------------------------------------ metrics
def _ego_areas(sc: _Scene, corners, center, rear):
    """Spec §1.5: MULTIPLE_LANES (> 1 lane holds a corner, none holds all 4), NON_DRIVABLE_AREA (a corner in no
    ROADBLOCK/INTERSECTION/CARPARK/DRIVABLE polygon), ONCOMING_TRAFFIC (centre in no on-route lane) per (K, T), and
    rear axle inside an INTERSECTION (for TTC). All strict interior, as shapely `contains`."""
    (k, t), n = center.shape[:2], center.shape[0] * center.shape[1]                # n = K * T ego states
    pts = _Points(np.concatenate([corners.reshape(-1, 2), center.reshape(-1, 2), rear.reshape(-1, 2)]))
    all4 = np.frombuffer(np.ones(4, bool).tobytes(), np.uint32)[0]
    # the (K*T*4,) corner flags viewed as one uint32 per (k, t): != 0 -> some corner inside, == all4 -> all four
    n_touched, one_lane, on_route = np.zeros(n, np.int32), np.zeros(n, bool), np.zeros(n, bool)
    for (edges, bbox), routed in zip(sc.lanes, sc.lane_on_route):
        inside = pts.inside(edges, bbox)
        word = inside[:4 * n].view(np.uint32)
        n_touched, one_lane = n_touched + (word != 0), one_lane | (word == all4)
        on_route |= inside[4 * n:5 * n] if routed else False
    corner_ok, junction = np.zeros(4 * n, bool), np.zeros(n, bool)
    for (edges, bbox), typ in zip(sc.drivable, sc.drivable_types):
        inside = pts.inside(edges, bbox)
        corner_ok |= inside[:4 * n]                                              # union of drivable polygons
        junction |= inside[5 * n:] if typ == "INTERSECTION" else False
    return (((n_touched > 1) & ~one_lane).reshape(k, t), (corner_ok.view(np.uint32) != all4).reshape(k, t),
            ~on_route.reshape(k, t), junction.reshape(k, t))

def _contacts(sc, center, cos, sin, shift, f_idx):
    """All (k, t, f, m) with the ego box at step t shifted by shift[..., f, :] overlapping object m at frame
    t + f_idx[f]. Prefilters: the envelope of all K ego centres per (t, f), then bounding circles; exact test: SAT."""
    (k, t_n), f_n, centers = center.shape[:2], len(f_idx), center[:, :, None, :] + shift   # (K, T, F, 2)
    cx, cy = centers[..., 0].reshape(k, -1), centers[..., 1].reshape(k, -1)       # (K, T*F)
    frame = (np.arange(t_n)[:, None] + f_idx[None, :]).ravel()                    # (T*F,)
    ox, oy = sc.obj_xy_far[:, frame, 0], sc.obj_xy_far[:, frame, 1]               # (M, T*F), absent = far away
    rad, hits = math.hypot(sc.ego_hl, sc.ego_hw) + sc.obj_radius + 1e-6, []
    x_lo, x_hi, y_lo, y_hi = np.fmin.reduce(cx), np.fmax.reduce(cx), np.fmin.reduce(cy), np.fmax.reduce(cy)  # NaN-safe
    for mm, r in enumerate(rad):
        cols = np.flatnonzero((ox[mm] >= x_lo - r) & (ox[mm] <= x_hi + r) & (oy[mm] >= y_lo - r) & (oy[mm] <= y_hi + r))
        dx, dy = cx[:, cols] - ox[mm, cols], cy[:, cols] - oy[mm, cols]
        ki, jj = np.nonzero(dx * dx + dy * dy <= r * r)
        hits.append((ki, cols[jj], np.full(len(ki), mm)))
    ki, ji, mi = (np.concatenate(z) for z in zip(*hits)) if hits else (np.zeros(0, int),) * 3
    ti, fi, fr = ji // f_n, ji % f_n, frame[ji]                                  # step, projection, frame
    d = np.stack([sc.obj_xy[mi, fr, 0] - cx[ki, ji], sc.obj_xy[mi, fr, 1] - cy[ki, ji]], -1)
    ok = _boxes_overlap(d, cos[ki, ti], sin[ki, ti], sc.ego_hl, sc.ego_hw, sc.obj_cos[mi, fr], sc.obj_sin[mi, fr],
                        sc.obj_hl[mi], sc.obj_hw[mi])
    return ki[ok], ti[ok], fi[ok], mi[ok]

def _first_contact_rule(k, m, ki, si, mi, bad):
    """Events (k, si, m): counts only if no earlier event of the same (k, m) was harmless (-> ignore list)."""
    first_harmless = np.full(k * m, np.iinfo(np.int64).max)
    np.minimum.at(first_harmless, (ki * m + mi)[~bad], si[~bad])
    return bad & (si < first_harmless[ki * m + mi])

def no_at_fault_collisions(sc, states, cos, sin, center, at_risk):
    """NC (spec §1.6): at every step 0..40 the ego box meets the objects of the same 10 Hz frame. Type by precedence:
    stopped ego (<=0.05 m/s), stopped track (static type or first-seen speed <=0.05), rear (centroid >150 deg off the
    heading, seen from the rear axle), front (front edge FL-FR touches), lateral. At fault: front, stopped track, or
    lateral while in multiple lanes / off-road; value 0 for agents, 0.5 for static objects, NC = min. A token whose
    first contact is not at fault is ignored for the rest of that proposal. Returns NC (K,)."""
    k, m, nc = states.shape[0], len(sc.obj_hl), np.ones(states.shape[0])
    ki, ti, _, mi = _contacts(sc, center, cos, sin, np.zeros((1, 2)), np.array([0]))  # contacts at f = 0
    st, obj = states[ki, ti], sc.obj_xy[mi, ti]
    ego_stopped = np.hypot(st[:, VX], st[:, VY]) <= CFG.stopped_speed
    behind = _relative_angle(st[:, X], st[:, Y], st[:, HEADING], obj[:, 0], obj[:, 1]) > np.deg2rad(150)
    ca, sa = cos[ki, ti], sin[ki, ti]
    front_mid = center[ki, ti] + sc.ego_hl * np.stack([ca, sa], -1)              # front edge = zero-length box
    front = _boxes_overlap(obj - front_mid, ca, sa, 0.0, sc.ego_hw, sc.obj_cos[mi, ti], sc.obj_sin[mi, ti],
                           sc.obj_hl[mi], sc.obj_hw[mi])
    stopped_track = sc.obj_stopped[mi]                                           # lateral = none of the others
    fault = ~ego_stopped & (stopped_track | (~behind & front) | (~stopped_track & ~behind & ~front & at_risk[ki, ti]))
    counted = _first_contact_rule(k, m, ki, ti, mi, fault)
    np.minimum.at(nc, ki[counted], sc.obj_value[mi[counted]])
    return nc

def time_to_collision(sc, states, cos, sin, center, at_risk_or_junction):
    """TTC (spec §1.9): for t = 0..40 and f = 0, 3, 6, 9 the ego box, moved by speed*(cos h, sin h)*0.1 f, meets the
    objects of frame t + f. Steps with ego speed < 5e-3 are skipped. Violation if the object's centroid is ahead
    (< 30 deg from the unshifted rear axle) or, while in multiple lanes / off-road / rear axle in an intersection, not
    behind (<= 150 deg); otherwise the token is ignored for the rest of that proposal. Returns TTC (K,)."""
    k, m, f_idx = states.shape[0], len(sc.obj_hl), np.arange(0, 10, 3)
    ttc, speed = np.ones(k), np.hypot(states[..., VX], states[..., VY])           # (K, T)
    shift = np.stack([cos * speed, sin * speed], -1)[:, :, None, :] * (f_idx * DT)[:, None]   # (K, T, F, 2)
    ki, ti, fi, mi = _contacts(sc, center, cos, sin, shift, f_idx)
    keep = speed[ki, ti] >= CFG.ttc_stopped_speed
    ki, ti, fi, mi = ki[keep], ti[keep], fi[keep], mi[keep]
    st, obj = states[ki, ti], sc.obj_xy[mi, ti + f_idx[fi]]
    ang = _relative_angle(st[:, X], st[:, Y], st[:, HEADING], obj[:, 0], obj[:, 1])
    bad = (ang < np.deg2rad(30)) | (at_risk_or_junction[ki, ti] & ~(ang > np.deg2rad(150)))
    ttc[ki[_first_contact_rule(k, m, ki, ti * len(f_idx) + fi, mi, bad)]] = 0.0
    return ttc

def drivable_area_compliance(non_drivable):
    """DAC (spec §1.7): 0 if at any step 0..40 a corner of the ego box lies in no ROADBLOCK / INTERSECTION /
    CARPARK_AREA / DRIVABLE_AREA polygon (strict interior; lanes do not count, the centre is not checked), else 1."""
    return np.where(non_drivable.any(axis=1), 0.0, 1.0)

def driving_direction_compliance(center, oncoming):
    """DDC (spec §1.8): centre displacement summed over oncoming steps (centre in no on-route lane) in every
    11-sample window; max < 2 m -> 1, < 6 m -> 0.5, else 0. Weight 0 in v1.1 (reported only)."""
    step = np.where(oncoming, np.pad(np.linalg.norm(np.diff(center, axis=1), axis=-1), ((0, 0), (1, 0))), 0.0)
    win, lo, hi = CFG.ddc
    worst = np.lib.stride_tricks.sliding_window_view(np.pad(step, ((0, 0), (win, 0))), win + 1, axis=1).sum(-1).max(1)
    return np.where(worst < lo, 1.0, np.where(worst < hi, 0.5, 0.0))

def progress_raw(sc, center):
    """EP raw progress (spec §1.10): arc length of the box centre at t=40 minus t=0 (the shared logged start, projected
    once) along the centerline (shapely LineString.project: nearest point, first segment on ties), clipped at 0."""
    pts = np.concatenate([center[:1, 0], center[:, -1]])                          # (1 + K, 2)
    rx, ry = pts[:, :1] - sc.seg_a[:, 0], pts[:, 1:] - sc.seg_a[:, 1]             # (2K, S)
    frac = np.clip((rx * sc.seg_d[:, 0] + ry * sc.seg_d[:, 1]) * sc.seg_inv_len2, 0.0, 1.0)
    ex, ey = rx - frac * sc.seg_d[:, 0], ry - frac * sc.seg_d[:, 1]
    seg = np.argmin(np.nan_to_num(ex * ex + ey * ey, nan=np.inf), axis=1)
    arc = sc.seg_start[seg] + frac[np.arange(len(seg)), seg] * sc.seg_len[seg]
    return np.clip(arc[1:] - arc[0], 0.0, None)

_DX = np.diff(np.arange(N_STATES).astype(np.float64) * DT).mean()            # NAVSIM's savgol delta

def comfort(states):
    """C (spec §1.11): all 41 simulated states, scipy savgol_filter exactly as NAVSIM (mode 'interp', values rounded
    to 8 decimals after each stage), strict bounds: lon. acc (window 41, poly 2) in (-4.05, 2.40); |lat. acc| < 4.89;
    |jerk| of |a| and |lon. jerk| (acc window 8 poly 2, then derivative window 41 poly 2) < 8.37 and < 4.13;
    heading phase-unwrapped, |yaw rate| (window 5, poly 2) < 0.95 and |yaw acc| (window 5, poly 3, 2nd deriv) < 1.93.
    Signals that share filter parameters are stacked into one savgol_filter call (rows are filtered independently)."""
    ax, ay, hd, n = states[..., AX], states[..., AY], states[..., HEADING], states.shape[1]
    sg = lambda sig, win, poly, **kw: np.round(savgol_filter(sig, min(win, n), poly, axis=-1, **kw), 8)
    lon, lat = np.split(sg(np.concatenate([ax, ay]), n, 2), 2)
    acc = sg(np.concatenate([np.hypot(ax, ay), ax]), 8, 2)
    jerk, lon_jerk = np.split(sg(acc, n, 2, deriv=1, delta=_DX), 2)
    unwrapped = hd - 2 * np.pi * np.pad(np.cumsum(np.round(np.diff(hd, axis=-1) / (2 * np.pi)), axis=-1),
                                        ((0, 0), (1, 0)))                         # NAVSIM _phase_unwrap
    yaw_rate, yaw_acc = sg(unwrapped, 5, 2, deriv=1, delta=_DX), sg(unwrapped, 5, 3, deriv=2, delta=_DX)
    ok = (((lon > -4.05) & (lon < 2.40)).all(-1) & (np.abs(lat) < 4.89).all(-1) & (np.abs(jerk) < 8.37).all(-1) &
          (np.abs(lon_jerk) < 4.13).all(-1) & (np.abs(yaw_rate) < 0.95).all(-1) & (np.abs(yaw_acc) < 1.93).all(-1))
    return ok.astype(np.float64)

def _score_states(sc: _Scene, states):
    """All per-proposal metrics of simulated states (K, 41, 11); EP normalisation is left to the caller."""
    corners, center, cos, sin = _ego_geometry(states, sc.ego_hl, sc.ego_hw, sc.ego_c)
    multiple, non_drivable, oncoming, junction = _ego_areas(sc, corners, center, states[..., :2])
    at_risk = multiple | non_drivable
    return dict(nc=no_at_fault_collisions(sc, states, cos, sin, center, at_risk), c=comfort(states),
                ttc=time_to_collision(sc, states, cos, sin, center, at_risk | junction),
                dac=drivable_area_compliance(non_drivable), ddc=driving_direction_compliance(center, oncoming),
                progress=progress_raw(sc, center))

def _aggregate(met, norm_raw):
    """Spec §1.10 EP and §1.12 score. norm_raw: (K,) max of progress*NC*DAC over the proposals of each candidate's
    scorer call. EP = raw/max if max > 5 m, else 1 (0 where NC*DAC = 0). Returns EP, score."""
    multi = met["nc"] * met["dac"]
    with np.errstate(divide="ignore", invalid="ignore"):
        ep = np.where(norm_raw > CFG.progress_distance_threshold, met["progress"] * multi / norm_raw,
                      np.where(multi == 0.0, 0.0, 1.0))
    return ep, multi * np.dot(CFG.weights, [ep, met["ttc"], met["c"], met["ddc"]]) / sum(CFG.weights)

def _row(r):
    """One candidate (or a whole batch) as a float array; an all-NaN (8, 3) row for anything that is not numeric."""
    try:
        return np.asarray(r, np.float64)
    except (TypeError, ValueError):
        return np.full((8, 3), np.nan)

def _check_rows(trajectories):
    """(K, 8, 3) float array with invalid rows zeroed, and the (K,) validity mask (wrong shape or non-finite)."""
    arr = _row(trajectories)                                                     # fast path: a (K, 8, 3) array
    if arr.ndim != 3 or arr.shape[1:] != (8, 3):                                 # else row by row
        arr = np.array([r if r.shape == (8, 3) else np.full((8, 3), np.nan) for r in map(_row, trajectories)])
    valid = np.isfinite(arr.reshape(-1, 24)).all(axis=1)
    return np.where(valid[:, None, None], arr.reshape(-1, 8, 3), 0.0), valid

def score(cache: MetricCache, trajectories, ep_mode: str = "pairwise") -> PDMResults:
    """PDM sub-scores of K candidates (K, 8, 3) (rear-axle poses at 0.5..4.0 s relative to the ego). ep_mode="pairwise"
    (every benchmark number and training target: S*_sim, Stage II rewards): each candidate's EP is normalised against
    the PDM-Closed reference alone, exactly as NAVSIM's `pdm_score`, so a label does not depend on the other candidates
    scored with it; "batch": against the best of the reference and all K candidates, as one `score_proposals` call (what
    WoTE-style anchor labels do). The reference is `cache.reference`, or `pdm_closed(cache)` (memoised) when it is None.
    Invalid rows (wrong shape, NaN/inf) get NaN scores and valid=False; they never affect the other rows."""
    if ep_mode not in ("pairwise", "batch"):
        raise ValueError(f"ep_mode must be 'pairwise' or 'batch', got {ep_mode!r}")
    sc, (traj, valid) = _prepare(cache), _check_rows(trajectories)
    ref = np.asarray(cache.reference if cache.reference is not None else pdm_closed(cache), np.float64)
    if sc.ref_key != ref.tobytes():
        sc.ref_metrics, sc.ref_key = _score_states(sc, simulate(cache, ref[None])), ref.tobytes()
    ref_raw = float(sc.ref_metrics["progress"][0] * sc.ref_metrics["nc"][0] * sc.ref_metrics["dac"][0])
    parts = [_score_states(sc, simulate(cache, traj[i:i + CFG.chunk])) for i in range(0, len(traj), CFG.chunk)]
    met = {key: np.concatenate([p[key] for p in parts]) if parts else np.zeros(0) for key in sc.ref_metrics}
    valid &= np.all([np.isfinite(v) for v in met.values()], axis=0) if len(traj) else valid
    raw = met["progress"] * met["nc"] * met["dac"]
    norm = np.maximum(raw, ref_raw) if ep_mode == "pairwise" else np.full(len(raw), max([ref_raw, *raw[valid]]))
    ep, total = _aggregate(met, norm)
    nan = np.where(valid, 1.0, np.nan)
    return PDMResults(met["nc"] * nan, met["dac"] * nan, ep * nan, met["ttc"] * nan, met["c"] * nan,
                      met["ddc"] * nan, total * nan, valid, met["progress"] * nan)


# ------------------------------------------------------------------------------------------------ PDM-Closed
def pdm_closed(cache: MetricCache) -> np.ndarray:
    """PDM-Closed reference (spec §1.10): 3 paths (centerline, +-1 m) x IDM at 0.2..1.0 of the speed limit = 15
    proposals (IDM: min gap 1 m, headway 1.5 s, a_max 1.5, b 3.0 as NAVSIM's BatchIDMPolicy); the lead is the nearest
    object present at t=0 on the path, moved at constant velocity, or a red-light polygon (stopped). The proposals
    are simulated and scored (batch EP) against that constant-velocity forecast, and the best is kept.
    Returns (8, 3) poses at 0.5..4.0 s relative to the ego rear axle. Memoised on the cache."""
    sc = _prepare(cache)
    if sc.pdm_closed is None:
        ego, cl = np.asarray(cache.ego, np.float64), np.asarray(cache.centerline, np.float64)
        front_length = cache.ego_rear_axle_to_center + cache.ego_length / 2      # rear axle -> front bumper
        b0 = _forecast_cache(cache).obj_boxes[:, 0]                          # (N, 7) objects at t=0
        obs = np.concatenate([np.c_[b0[:, :2], np.maximum(b0[:, 3], b0[:, 4]) / 2, b0[:, 5:7]],  # x, y, r, vx, vy
                              [[1e9, 1e9, 0.0, 0.0, 0.0]]] +                  # sentinel: never on the path
                             [np.r_[p.mean(0), np.ptp(p, 0).max() / 2, 0, 0][None] for p in map(np.asarray,
                                                                                             cache.red_light_polygons)])
        frac, proposals, heading = np.array([0.2, 0.4, 0.6, 0.8, 1.0])[:, None], [], np.unwrap(cl[:, 2])
        for offset in (0.0, -1.0, 1.0):
            path = cl[:, :2] + offset * np.stack([-np.sin(cl[:, 2]), np.cos(cl[:, 2])], -1)
            arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
            s_ego = _project(path, arc, ego[None, :2])[0][0]
            s_obs, lat, tangent = _project(path, arc, obs[:, :2])
            v_obs, on_path = (obs[:, 3:5] * tangent).sum(-1), np.abs(lat) < cache.ego_width / 2 + obs[:, 2]
            s, v, traj_s = np.full((5, 1), s_ego), np.full((5, 1), math.hypot(ego[3], ego[4])), []
            for step in range(40):                                           # IDM at 10 Hz, vectorised over speeds
                rear = s_obs + v_obs * step * DT - obs[:, 2]                 # obstacle rear along the path
                ahead = on_path & (rear > s)                                 # (5, N)
                j = np.argmin(np.where(ahead, rear, np.inf), axis=1)
                has = ahead[np.arange(5), j][:, None]                        # a lead exists
                gap = np.where(has, rear[j][:, None] - s - front_length, np.inf)
                v_lead = np.where(has, np.maximum(v_obs[j][:, None], 0.0), v)
                s_star = 1.0 + v * 1.5 + v * (v - v_lead) / (2 * math.sqrt(1.5 * 3.0))
                acc = 1.5 * (1 - (v / (frac * cache.speed_limit)) ** 4 - (s_star / np.maximum(gap, 1e-3)) ** 2)
                v_next = np.maximum(v + np.clip(acc, -3.0, 1.5) * DT, 0.0)
                s, v = s + (v + v_next) / 2 * DT, v_next
                traj_s.append(s[:, 0])
            proposals += [_to_relative(ego, np.stack([np.interp(sk, arc, p) for p in (path[:, 0], path[:, 1], heading)],
                                                     -1)) for sk in np.array(traj_s)[4::5].T]   # at 0.5..4.0 s
        proposals, forecast = np.array(proposals), _forecast_cache(cache)   # (15, 8, 3)
        met = _score_states(_prepare(forecast), simulate(forecast, proposals))
        raw = met["progress"] * met["nc"] * met["dac"]
        sc.pdm_closed = proposals[int(np.argmax(_aggregate(met, np.full(len(raw), raw.max()))[1]))]
    return sc.pdm_closed.copy()

def _project(path, arc, pts):
    """Arc length, signed lateral offset and unit tangent of points (N, 2) on a polyline."""
    a, d = path[:-1], np.diff(path, axis=0)
    l2 = np.maximum((d * d).sum(-1), 1e-12)
    rel = pts[:, None] - a                                                   # (N, S, 2)
    f = np.clip((rel * d).sum(-1) / l2, 0, 1)
    j, n = ((rel - f[..., None] * d) ** 2).sum(-1).argmin(1), np.arange(len(pts))
    tan, r = d[j] / np.sqrt(l2[j])[:, None], rel[n, j]
    return arc[j] + f[n, j] * np.sqrt(l2[j]), tan[:, 0] * r[:, 1] - tan[:, 1] * r[:, 0], tan

def _to_relative(ego, poses):
    """Cache-frame poses -> poses relative to the ego rear axle (inverse of relative_to_absolute_poses)."""
    c, s, dx, dy = math.cos(ego[2]), math.sin(ego[2]), poses[:, 0] - ego[0], poses[:, 1] - ego[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(poses[:, 2] - ego[2])], -1)

def _forecast_cache(cache: MetricCache) -> MetricCache:
    """Copy of the cache whose objects are those present at t=0, moved at constant velocity (PDM-Closed's view)."""
    keep = np.asarray(cache.obj_present, bool)[:, 0]
    agent = np.array([t in AGENT_TYPES for t in cache.obj_types], bool)[keep]
    boxes = np.repeat(np.asarray(cache.obj_boxes, np.float64)[keep, :1], 11, axis=1)
    boxes[..., 5:7] *= agent[:, None, None]                                  # static objects do not move
    boxes[..., :2] += boxes[..., 5:7] * (np.arange(11) * 0.5)[None, :, None]
    pick = lambda xs: [x for x, k in zip(xs, keep) if k]
    return replace(cache, obj_tokens=pick(cache.obj_tokens), obj_types=pick(cache.obj_types), obj_boxes=boxes,
                   obj_present=np.ones(boxes.shape[:2], bool), reference=np.zeros((8, 3)))


# ------------------------------------------------------------------------------------------------ CSV
CSV_COLUMNS = ("token", "valid", "no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
               "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score")

def _columns(results):
    """{CSV column: (N,) array} of one PDMResults with (N,) arrays or a list of per-scene PDMResults of length 1."""
    results = [results] if isinstance(results, PDMResults) else results
    return {c: np.concatenate([np.atleast_1d(getattr(r, c)) for r in results]) for c in CSV_COLUMNS[1:]}

def average(results) -> dict:
    """NAVSIM's `average` row: {metric column: mean over the valid rows} (per-scene scores averaged, never
    recombined; NaN if no row is valid), plus "n_invalid". `results` as for write_csv."""
    cols = _columns(results)
    avg = {m: float(np.nanmean(cols[m])) if np.any(~np.isnan(cols[m])) else float("nan") for m in CSV_COLUMNS[2:]}
    return {**avg, "n_invalid": int((~cols["valid"].astype(bool)).sum())}

def write_csv(path, tokens, results) -> float:
    """NAVSIM's CSV (spec §4): an unnamed index column, one row per scene, then the `average` row (see `average`).
    `results`: one PDMResults with (N,) arrays (one row per scene) or a list of per-scene PDMResults of length 1.
    Returns the average score."""
    cols = _columns(results)
    if len(cols["score"]) != len(tokens):
        raise ValueError(f"write_csv: {len(tokens)} tokens for {len(cols['score'])} result rows")
    metrics, fmt = CSV_COLUMNS[2:], lambda x: "" if np.isnan(x) else repr(float(x))
    avg = [average(results)[m] for m in metrics]
    with open(path, "w", newline="") as fh:
        rows = [[i, tok, bool(cols["valid"][i])] + [fmt(cols[m][i]) for m in metrics] for i, tok in enumerate(tokens)]
        csv.writer(fh).writerows([[""] + list(CSV_COLUMNS)] + rows +
                                 [[len(tokens), "average", bool(np.all(cols["valid"]))] + [fmt(a) for a in avg]])
    return avg[-1]


# ------------------------------------------------------------------------------------------------ benchmark
def benchmark_scene(seed=0) -> MetricCache:
    """Synthetic 2-lane road with a 0.5 m shoulder: 10 sections x (1 roadblock + 2 lanes) = 30 map polygons, and 24
    objects: 12 vehicles in both lanes (4..14 m/s, >= 12 m from the ego), 4 pedestrians and 4 cyclists beside the
    road, 2 cones and 2 barriers on the shoulders; ego at 10 m/s in the right lane."""
    rng, x0s = np.random.default_rng(seed), -50.0 + 30 * np.arange(10)
    box = lambda x, y0, y1: np.array([[x, y0], [x + 30, y0], [x + 30, y1], [x, y1]], np.float64)
    lanes, ids = [box(x, y, y + 3.5) for x in x0s for y in (-1.75, 1.75)], [f"lane_{i}" for i in range(20)]
    spec = ([("vehicle", 4.8, 2.0, (0.0, 3.5), (4, 14), (-60, 80))] * 12 +      # type, size, y, speed, x ranges
            [("pedestrian", 0.6, 0.6, (-3.0, 7.0), (0.5, 2), (0, 100)), ("bicycle", 1.8, 0.7, (-3.0, 7.0), (1, 5),
             (0, 100))] * 4 + [(typ, 0.5, 0.5, (-2.0, 5.5), (0, 0), (10, 100)) for typ in ("traffic_cone", "barrier")]
            * 2)
    boxes, tk = np.zeros((len(spec), 11, 7)), np.arange(11) * 0.5
    for m, (typ, length, width, ys, vs, xs) in enumerate(spec):
        v, x = rng.uniform(*vs), rng.uniform(*xs)
        x += 24 * (typ == "vehicle" and abs(x) < 12)                             # clear of the ego at t = 0
        boxes[m, :, 0], boxes[m, :, 1], boxes[m, :, 3:6] = x + v * tk, rng.choice(ys), (length, width, v)
    cl = np.stack([np.arange(-50, 250.0), np.zeros(300), np.zeros(300)], 1)
    return MetricCache(np.array([0, 0, 0, 10.0, 0, 0, 0]), [f"obj_{m}" for m in range(len(spec))], [t[0] for t in spec],
                       boxes, np.ones(boxes.shape[:2], bool), [box(x, -2.25, 5.75) for x in x0s], ["ROADBLOCK"] * 10,
                       lanes, ids, ids[::2], cl)

def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmark", action="store_true", help="print trajectories/s for K=256 and K=8192")
    ap.add_argument("--repeats", type=int, default=5, help="timed repetitions per K (best and median reported)")
    if not (args := ap.parse_args()).benchmark:
        return ap.print_help()
    rng, t = np.random.default_rng(1), np.arange(1, 9) * 0.5     # candidates: 2..14 m/s, lateral -0.5..4 m, curving
    v, lat, yaw = rng.uniform(2, 14, (8192, 1)), rng.uniform(-0.5, 4.0, (8192, 1)), rng.uniform(-0.02, 0.02, (8192, 1))
    x, y = v * t, lat * (1 - np.cos(np.pi * t / 4)) / 2 + yaw * (v * t) ** 2 / 20
    cands = np.stack([x, y, np.arctan2(np.gradient(y, axis=1), np.gradient(x, axis=1) + 1e-6)], -1)
    cache, t0 = benchmark_scene(), time.perf_counter()
    cache.reference = pdm_closed(cache)
    score(cache, cands[:1])
    print(f"scene: {len(cache.obj_tokens)} objects, {len(cache.drivable_polygons) + len(cache.lane_polygons)} map "
          f"polygons; per-scene preparation + PDM-Closed {1e3 * (time.perf_counter() - t0):.1f} ms (once per scene)")
    for k in (256, 8192):
        runs = [(time.perf_counter(), time.process_time(), score(cache, cands[:k]), time.perf_counter(),
                 time.process_time()) for _ in range(args.repeats)]    # wall and CPU time (the CPU is shared)
        res, wall, cpu = runs[-1][2], [r[3] - r[0] for r in runs], min(r[4] - r[1] for r in runs)
        print(f"K={k:5d}: {k / min(wall):6.0f} traj/s best, {k / np.median(wall):6.0f} median wall clock "
              f"({1e3 * np.median(wall):.1f} ms per call); {k / cpu:6.0f} traj/s per CPU-second; "
              f"mean PDMS {np.nanmean(res.score):.3f}, valid {res.valid.sum()}/{k}")


if __name__ == "__main__":
    main()
