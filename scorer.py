"""NAVSIM's PDM scores of K candidate trajectories in one scene: v1.1 PDMS (the paper's metric) and v2 EPDMS.

    python scorer.py --benchmark        # v1.1 and v2 trajectories/s on one thread, K=256 and K=8192

One scene (MetricCache), K candidates (K, 8, 3) of rear-axle poses at 0.5..4.0 s -> 41 states at 10 Hz, re-simulated
by NAVSIM's LQR tracker and kinematic bicycle model (pdm/simulation.py) -> ego boxes -> sub-scores, vectorised over K,
with shapely's predicates done by pdm/geometry.py and the comfort filters by pdm/comfort.py.
  version="v1.1": NAVSIM v1.1 (branch v1.1, 3e8291b) `navsim/evaluate/pdm_score.py::pdm_score`
      PDMS  = NC * DAC * (5 EP + 5 TTC + 2 C) / 12                           (DDC reported with weight 0)
  version="v2":   NAVSIM v2 (main, 0a380a9) `pdm_score` with the human-penalty filter, then the one-stage script's
      two-frame extended comfort and final score (navsim/planning/script/run_pdm_score_one_stage.py)
      EPDMS = NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16   (/ 14 without a previous frame)
The metrics re-implement navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py (PDMScorer, cited
below by method name), pdm_scorer_utils.py (collision types) and pdm_comfort_metrics.py (comfort); the observation
follows navsim/planning/metric_caching/metric_cache_processor.py. tests/test_scorer.py (v1.1) and
tests/test_scorer_v2.py (v2) check them against golden scenes scored by NAVSIM's own code (tests/fixtures/).
"""
import csv
import math
import os
import pickle
import time

if __name__ == "__main__":                      # single-threaded BLAS for the benchmark (must precede numpy)
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import List, Optional

import numpy as np

from config import arg, parse_config
from pdm import comfort, simulation
from pdm.geometry import Points, Polygon, Polyline, bbox, box_meets_polygon, boxes_overlap, ring_edges
from pdm.simulation import DT, HEADING, N_STATES, VX, VY, X, Y, principal, wrap

# NAVSIM's object type names (navsim_scenario_utils.annotations_to_detection_tracks), minus "ego".
OBJECT_TYPES = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object")
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")
DRIVABLE_TYPES = ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA", "DRIVABLE_AREA")
# Chrysler Pacifica (nuPlan get_pacifica_parameters): MetricCache's default ego; poses are rear-axle poses.
EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER, WHEEL_BASE = 5.176, 2.297, 1.461, 3.089
VERSIONS = ("v1.1", "v2")
# object keyframes (2 Hz) and 10 Hz observation frames: v1.1 reads 0..5 s (11 / 51), v2 reads 0..4 s (9 / 41)
N_KEYFRAMES = {"v1.1": 11, "v2": 9}


@dataclass(frozen=True)
class PDMConfig:
    """The constants of NAVSIM's PDMScorerConfig (pdm_scorer.py); pdm/comfort.py has pdm_comfort_metrics.py's."""
    weights: tuple = (5.0, 5.0, 2.0, 0.0)        # v1.1 EP, TTC, C, DDC weights (DDC reported only)
    weights_v2: tuple = (5.0, 5.0, 2.0, 2.0, 2.0)  # v2 EP, TTC, LK, HC, EC weights
    progress_distance_threshold: float = 5.0     # m, EP normaliser threshold (strict >)
    ttc_stopped_speed: float = 5e-3              # m/s, TTC skips steps with ego speed below this
    stopped_speed: float = 5e-2                  # m/s, ego-stopped and track-stopped thresholds of NC
    ddc: tuple = (10, 2.0, 6.0)                  # DDC window (steps = 1.0 s), 1 / 0.5 / 0 bounds (m)
    lane_keeping: tuple = (0.5, 20)              # LK: deviation limit (m), steps (ceil(2.0 s / 0.1 s))
    ttc_steps_v2: int = 32                       # v2 TTC ego steps 0..31 (frame t + 9 must exist among 41)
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
    red_light_polygons: List[np.ndarray] = field(default_factory=list)  # PDM-Closed only (scoring uses light_*)
    drivable_holes: List[List[np.ndarray]] = field(default_factory=list)  # optional holes per drivable polygon
    lane_holes: List[List[np.ndarray]] = field(default_factory=list)      # optional holes per lane polygon
    # the ego car (nuPlan VehicleParameters): NAVSIM's Pacifica by default; real/logs.py sets the car that recorded a log
    ego_length: float = EGO_LENGTH       # m, box length (NC, DAC, TTC, DDC, EP and PDM-Closed use the ego box)
    ego_width: float = EGO_WIDTH         # m, box width
    ego_rear_axle_to_center: float = REAR_AXLE_TO_CENTER   # m, box centre ahead of the rear axle
    ego_wheel_base: float = WHEEL_BASE   # m, of the LQR tracker and the kinematic bicycle model
    # v2 only (v1.1 ignores them). Traffic lights, one per lane connector (NAVSIM TrafficLightStatusData): a light
    # that is red in a keyframe and whose connector is on the route puts the connector's polygon into that keyframe's
    # 5 frames as a red-light pseudo-object (TLC).
    light_lane_ids: List[str] = field(default_factory=list)          # (L,) lane connector id of each light
    light_polygons: List[np.ndarray] = field(default_factory=list)   # (L,) that connector's polygon, each (P, 2)
    light_red: np.ndarray = field(default_factory=lambda: np.zeros((0, 11), bool))  # (L, 11) red per keyframe 0..5 s
    # The logged ego states before t = 0 (NAVSIM's past_human_trajectory without its last state, which is `ego`):
    # (H, 7) like `ego`, at t = -1.5 + 1.5 i / H s (H = 3: NAVSIM's 2 Hz logs; H = 15: 10 Hz). HC input; None: HC = 1.
    past_ego_states: Optional[np.ndarray] = None

    def validate(self) -> "MetricCache":
        """Raise ValueError naming the first malformed field (shape, finiteness, type names, id consistency)."""
        def check(ok, name, what):
            if not ok:
                raise ValueError(f"MetricCache.{name}: {what}")

        def arr(name, shape, finite=True):
            a = np.asarray(getattr(self, name))
            ok = a.ndim == len(shape) and all(s is None or a.shape[i] == s for i, s in enumerate(shape))
            check(ok, name, f"expected shape {shape}, got {a.shape}")
            check(not finite or np.all(np.isfinite(a)), name, "non-finite values")
            return a

        def polygons(name, polys):
            for p in map(np.asarray, polys):
                check(p.ndim == 2 and p.shape[1] == 2 and len(p) >= 3 and np.all(np.isfinite(p)), name,
                      f"each polygon must be a finite (P>=3, 2) array, got {p.shape}")

        arr("ego", (7,))
        m = len(self.obj_tokens)
        check(len(set(self.obj_tokens)) == m, "obj_tokens", "duplicate tokens")
        boxes, present = arr("obj_boxes", (m, 11, 7), False), arr("obj_present", (m, 11), False)
        check(np.all(np.isfinite(boxes[present.astype(bool)])), "obj_boxes", "non-finite values in a present keyframe")
        check(len(self.obj_types) == m, "obj_types", f"{len(self.obj_types)} entries for {m} tokens")
        for name, allowed in (("obj_types", OBJECT_TYPES), ("drivable_types", DRIVABLE_TYPES)):
            bad = [t for t in getattr(self, name) if t not in allowed]
            check(not bad, name, f"unknown type {bad[:1]}, not in {allowed}")
        for name, tname in (("drivable_polygons", "drivable_types"), ("lane_polygons", "lane_ids"),
                            ("light_polygons", "light_lane_ids")):
            polys, types = getattr(self, name), getattr(self, tname)
            check(len(types) == len(polys), tname, f"{len(types)} entries for {len(polys)} {name}")
            polygons(name, polys)
        check(len(arr("centerline", (None, 3))) >= 2, "centerline", "needs >= 2 points")
        if self.reference is not None:
            arr("reference", (8, 3))
        for name in ("speed_limit", "ego_length", "ego_width", "ego_rear_axle_to_center", "ego_wheel_base"):
            check(np.isfinite(getattr(self, name)) and getattr(self, name) > 0, name, "must be a positive number")
        red = arr("light_red", (len(self.light_lane_ids), 11))
        check(np.isin(red, (0, 1)).all(), "light_red", "must be boolean")
        if self.past_ego_states is not None:
            check(len(arr("past_ego_states", (None, 7))) >= 1, "past_ego_states", "needs >= 1 state")
        return self

    def __getstate__(self):                      # never pickle the per-scene precomputation
        return {k: v for k, v in self.__dict__.items() if k != "_prep"}

    def __setstate__(self, state):
        """A cache pickled before a field was added gets that field's default (e.g. the v2 light fields)."""
        for f in fields(self):
            if f.name not in state:
                state[f.name] = f.default_factory() if f.default_factory is not MISSING else f.default
        self.__dict__.update(state)


# The paper's five sub-scores (Eq. 6, Table I) in the project's one order, and the PDMResults field of each. Every
# (K, 5) array of sub-scores (S*_sim, S_sim, S_eval) has its columns in this order; PDMResults.subscores() builds one.
METRICS = ("NC", "DAC", "EP", "TTC", "C")
METRIC_FIELDS = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
                 "comfort")
# NAVSIM v2's nine sub-scores, in the order of its CSV columns; EPDMResults.subscores() -> (K, 9).
METRICS_V2 = ("NC", "DAC", "DDC", "TLC", "EP", "TTC", "LK", "HC", "EC")
METRIC_FIELDS_V2 = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                    "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
                    "history_comfort", "two_frame_extended_comfort")


@dataclass
class PDMResults:
    """v1.1 per-candidate PDM sub-scores, (K,) arrays; NaN where `valid` is False (NAVSIM's PDMResults + valid)."""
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


@dataclass
class EPDMResults:
    """v2 per-candidate sub-scores, (K,) arrays named as NAVSIM v2's PDMResults / CSV columns; NaN where `valid` is
    False. The sub-scores are the human-filtered ones when a human plan was given (NAVSIM's official values), `score`
    is the final EPDMS (filtered sub-scores + EC), `unfiltered` holds the same fields before the filter."""
    no_at_fault_collisions: np.ndarray
    drivable_area_compliance: np.ndarray
    driving_direction_compliance: np.ndarray
    traffic_light_compliance: np.ndarray
    ego_progress: np.ndarray
    time_to_collision_within_bound: np.ndarray
    lane_keeping: np.ndarray
    history_comfort: np.ndarray
    two_frame_extended_comfort: np.ndarray       # NaN where not computed (no previous frame): its weight is dropped
    score: np.ndarray                            # EPDMS
    valid: np.ndarray
    multiplicative_metrics_prod: np.ndarray      # NC * DAC * DDC * TLC
    pdm_score: np.ndarray                        # the scorer's own aggregate: raw sub-scores, EC excluded (/ 14)
    progress_raw: np.ndarray                     # m, centre progress along the centerline
    unfiltered: Optional["EPDMResults"] = None   # before the human filter (equal to these values without a filter)
    human: Optional[dict] = None                 # the human plan's own sub-scores {field: float}, or None

    def subscores(self) -> np.ndarray:
        """(K, 9) float array of NC, DAC, DDC, TLC, EP, TTC, LK, HC, EC (METRICS_V2 order)."""
        return np.stack([getattr(self, k) for k in METRIC_FIELDS_V2], -1)


# ------------------------------------------------------------------------------------------------ per-scene prep
def _interpolate_objects(c: MetricCache, n_key: int):
    """The first n_key keyframes -> 5 (n_key - 1) + 1 frames at 10 Hz (MetricCacheProcessor._interpolate_gt_observation:
    linear, unwrapped heading, no extrapolation; a single-keyframe track is frozen in every frame; size and velocity,
    hence 'stopped', from the first appearance). Returns xyh (M, F, 3), present (M, F), size (M, 2), speed (M,)."""
    m, n_frames = len(c.obj_tokens), 5 * (n_key - 1) + 1
    boxes = np.asarray(c.obj_boxes, np.float64)[:, :n_key]
    t_key, t_frame = np.arange(n_key, dtype=np.float64) * 0.5, np.arange(n_frames, dtype=np.float64) * DT
    xyh, present = np.zeros((m, n_frames, 3)), np.zeros((m, n_frames), bool)
    size, speed = np.zeros((m, 2)), np.zeros(m)
    for i, k in enumerate(map(np.flatnonzero, np.asarray(c.obj_present, bool)[:, :n_key])):
        if len(k) == 0:
            continue
        first = boxes[i, k[0]]
        size[i] = first[3:5]
        speed[i] = math.hypot(first[5], first[6]) if c.obj_types[i] in AGENT_TYPES else 0.0
        if len(k) == 1:                                  # seen once: present at that pose in all frames (quirk)
            present[i] = True
        else:                                            # else only within [first, last] keyframe
            present[i] = (t_key[k[0]] <= t_frame) & (t_frame <= t_key[k[-1]])
        f = np.flatnonzero(present[i])
        for j, vals in enumerate((boxes[i, k, 0], boxes[i, k, 1], np.unwrap(boxes[i, k, 2]))):
            xyh[i, f, j] = np.interp(t_frame[f], t_key[k], vals)
        xyh[i, f, 2] = wrap(xyh[i, f, 2])
    return xyh, present, size, speed


class _Scene:
    """Everything of a MetricCache that does not depend on the candidates, for one version, computed once."""

    def __init__(self, c: MetricCache, version: str, same_map=None):
        """same_map: a _Scene of a cache with the same map, whose prepared polygons and centerline are reused."""
        self.version = version
        self.ego_hl, self.ego_hw, self.ego_c = c.ego_length / 2, c.ego_width / 2, c.ego_rear_axle_to_center
        xyh, present, size, speed = _interpolate_objects(c, N_KEYFRAMES[version])
        agent = np.array([t in AGENT_TYPES for t in c.obj_types], bool).reshape(-1)
        if version == "v2":
            # the log-replay traffic policy deletes every object whose box meets the ego's initial box in frame 0
            # (navsim/traffic_agents_policies/log_replay_traffic_agents.py; touching counts)
            keep = ~(present[:, 0] & _meets_ego_at_t0(c, xyh[:, 0], size))
            xyh, present, size, speed, agent = xyh[keep], present[keep], size[keep], speed[keep], agent[keep]
        self.present = present
        self.obj_xy, self.obj_cos, self.obj_sin = xyh[..., :2], np.cos(xyh[..., 2]), np.sin(xyh[..., 2])
        self.obj_hl, self.obj_hw = size[:, 0] / 2, size[:, 1] / 2                 # (M,) half length / width
        self.obj_radius = np.hypot(self.obj_hl, self.obj_hw)
        self.obj_xy_far = np.where(present[..., None], self.obj_xy, 1e12)        # absent objects never meet
        self.obj_stopped = ~agent | (speed <= CFG.stopped_speed)                 # nuPlan is_track_stopped
        self.obj_value = np.where(agent, 0.0, 0.5)                               # NC value of an at-fault hit
        if same_map is not None:
            self.drivable, self.lanes, self.centerline = same_map.drivable, same_map.lanes, same_map.centerline
        else:
            drivable_holes = list(c.drivable_holes) + [[]] * (len(c.drivable_polygons) - len(c.drivable_holes))
            lane_holes = list(c.lane_holes) + [[]] * (len(c.lane_polygons) - len(c.lane_holes))
            self.drivable = [Polygon([p, *h]) for p, h in zip(c.drivable_polygons, drivable_holes)]
            self.lanes = [Polygon([p, *h]) for p, h in zip(c.lane_polygons, lane_holes)]
            self.centerline = Polyline(np.asarray(c.centerline, np.float64)[:, :2], CFG.lane_keeping[0])
        self.drivable_types = list(c.drivable_types)
        self.lane_on_route = [i in c.route_lane_ids for i in c.lane_ids]
        self.ref_key, self.ref_metrics, self.pdm_closed = None, None, None
        if version == "v2":
            # red-light pseudo-objects: on-route connectors, frame i showing the lights of keyframe i // 5
            on_route = [i for i, lane in enumerate(c.light_lane_ids) if lane in c.route_lane_ids]
            red = np.asarray(c.light_red, bool).reshape(-1, 11)[on_route][:, np.arange(N_STATES) // 5]   # (L, 41)
            self.lights = [(ring_edges([c.light_polygons[i]]), r) for i, r in zip(on_route, red) if r.any()]
            self.history = None if c.past_ego_states is None else _history_states(c)
            self.human_key, self.human_metrics = None, None


def _meets_ego_at_t0(c: MetricCache, xyh0, size):
    """(M,) bool: object box at frame 0 meets the ego box at its logged pose (touching counts)."""
    e = np.asarray(c.ego, np.float64)
    ce, se = math.cos(e[2]), math.sin(e[2])
    centre = e[:2] + c.ego_rear_axle_to_center * np.array([ce, se])
    return boxes_overlap(xyh0[:, :2] - centre, ce, se, c.ego_length / 2, c.ego_width / 2,
                         np.cos(xyh0[:, 2]), np.sin(xyh0[:, 2]), size[:, 0] / 2, size[:, 1] / 2)


def _history_states(c: MetricCache):
    """PDMScorer._calculate_history_comfort's past: nuPlan's InterpolatedTrajectory over the logged states at
    -1.5..0 s (linear in x, y, velocities and accelerations over microseconds; heading unwrapped, then linear, then
    principal_value) sampled at -1.5, -1.4, ..., -0.2 s (its arange up to 0 s, last sample dropped): (14, 11) states
    with yaw rate and yaw acceleration 0 (EgoState.from_split_state)."""
    past = np.asarray(c.past_ego_states, np.float64)
    knots = np.concatenate([past, np.asarray(c.ego, np.float64)[None]])          # (H + 1, 7)
    h = len(past)
    t_knot = np.round(-1.5e6 + 1.5e6 * np.arange(h + 1) / h).astype(np.int64)     # microseconds, last = 0
    t = np.arange(-1500000, 0, 100000)[:-1]                                       # (14,)
    knots[:, HEADING] = np.unwrap(knots[:, HEADING])
    hi = np.clip(np.searchsorted(t_knot, t, side="left"), 1, h)
    lo = hi - 1
    slope = (knots[hi] - knots[lo]) / (t_knot[hi] - t_knot[lo])[:, None]
    out = np.zeros((len(t), 11))
    out[:, :7] = slope * (t - t_knot[lo])[:, None] + knots[lo]
    out[:, HEADING] = principal(out[:, HEADING])
    return out


def _prepare(c: MetricCache, version: str = "v1.1") -> _Scene:
    """The per-scene precomputation memoised on the cache, rebuilt (after validation) if any input changed."""
    key = hash(pickle.dumps({k: v for k, v in c.__dict__.items() if k not in ("_prep", "reference")}))
    if c.__dict__.get("_prep", (None,))[0] != key:
        c.validate()
        c.__dict__["_prep"] = (key, {})
    scenes = c.__dict__["_prep"][1]
    if version not in scenes:
        scenes[version] = _Scene(c, version)
    return scenes[version]


# ------------------------------------------------------------------------------------------------ ego boxes
def _relative_angle(rx, ry, h, ox, oy):
    """nuPlan's relative angle: arccos(ego heading . unit(object - ego rear axle)), NaN at zero distance (no clip)."""
    vx, vy, n = ox - rx, oy - ry, np.hypot(ox - rx, oy - ry)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.arccos(np.cos(h) * (vx / n) + np.sin(h) * (vy / n))


def _ego_geometry(states, hl=EGO_LENGTH / 2, hw=EGO_WIDTH / 2, c=REAR_AXLE_TO_CENTER):
    """pdm_array_representation.state_array_to_coords_array: centre (K, T, 2) = rear axle + c along the heading;
    corners FL, RL, RR, FR (K, T, 4, 2) at +-hl, +-hw. Returns corners, centre, cos, sin of the heading."""
    cos, sin = np.cos(states[..., HEADING]), np.sin(states[..., HEADING])
    cx, cy = states[..., X] + c * cos, states[..., Y] + c * sin
    corners = np.empty(states.shape[:-1] + (4, 2))
    for i, (lon, lat) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        lon, lat = lon * hl, lat * hw
        corners[..., i, 0] = cx + lon * cos - lat * sin
        corners[..., i, 1] = cy + lon * sin + lat * cos
    return corners, np.stack([cx, cy], axis=-1), cos, sin


def simulate(cache: MetricCache, trajectories) -> np.ndarray:
    """(K, 8, 3) rear-axle poses at 0.5..4.0 s relative to the ego -> (K, 41, 11) simulated states (NAVSIM layout,
    cache frame); see pdm/simulation.py. Rows are independent: a NaN row gives NaN states."""
    return simulation.simulate(cache.ego, trajectories, cache.ego_wheel_base)


# ------------------------------------------------------------------------------------------------ metrics
def _ego_areas(sc: _Scene, corners, center, rear):
    """PDMScorer._calculate_ego_area, per (K, T): MULTIPLE_LANES (> 1 lane holds a corner, none holds all 4),
    NON_DRIVABLE_AREA (a corner in no ROADBLOCK/INTERSECTION/CARPARK/DRIVABLE polygon), ONCOMING_TRAFFIC (centre in
    no on-route lane); plus the rear axle (TTC) and the centre (v2 DDC and LK) inside an INTERSECTION. All strict
    interior, as shapely `contains` / `within`."""
    (k, t), n = center.shape[:2], center.shape[0] * center.shape[1]              # n = K * T ego states
    corner_pts, centre_pts = Points(corners.reshape(-1, 2)), Points(center.reshape(-1, 2))
    all4 = np.frombuffer(np.ones(4, bool).tobytes(), np.uint32)[0]
    # the (K*T*4,) corner flags viewed as one uint32 per (k, t): != 0 -> some corner inside, == all4 -> all four
    n_touched, one_lane, on_route = np.zeros(n, np.int32), np.zeros(n, bool), np.zeros(n, bool)
    for lane, routed in zip(sc.lanes, sc.lane_on_route):
        word = corner_pts.inside(lane).view(np.uint32)
        n_touched += word != 0
        one_lane |= word == all4
        if routed:
            on_route |= centre_pts.inside(lane)
    corner_ok, rear_junction, centre_junction = np.zeros(4 * n, bool), np.zeros(n, bool), np.zeros(n, bool)
    rear_pts = Points(rear.reshape(-1, 2)) if "INTERSECTION" in sc.drivable_types else None
    for poly, typ in zip(sc.drivable, sc.drivable_types):
        corner_ok |= corner_pts.inside(poly)                                     # union of drivable polygons
        if typ == "INTERSECTION":
            centre_junction |= centre_pts.inside(poly)
            rear_junction |= rear_pts.inside(poly)
    return dict(multiple=((n_touched > 1) & ~one_lane).reshape(k, t),
                non_drivable=(corner_ok.view(np.uint32) != all4).reshape(k, t),
                oncoming=~on_route.reshape(k, t), rear_junction=rear_junction.reshape(k, t),
                centre_junction=centre_junction.reshape(k, t))


def _contacts(sc, cx, cy, cos, sin, f_idx, first_frame=0):
    """All (k, t, f, m) with the ego box of step t, its centre moved to (cx, cy)[t, f, k] (T, F, K), overlapping
    object m at frame first_frame + t + f_idx[f]. Prefilters: the envelope of all K ego centres per (t, f), then
    bounding circles; exact test: SAT (with the unmoved heading cos, sin (K, T))."""
    t_n, f_n, k = cx.shape
    cx, cy = cx.reshape(-1, k), cy.reshape(-1, k)                                # (T*F, K): row j = (t, f)
    frame = (first_frame + np.arange(t_n)[:, None] + f_idx[None, :]).ravel()     # (T*F,)
    ox, oy = sc.obj_xy_far[:, frame, 0], sc.obj_xy_far[:, frame, 1]              # (M, T*F), absent = far away
    rad, hits = math.hypot(sc.ego_hl, sc.ego_hw) + sc.obj_radius + 1e-6, []
    x_lo, x_hi = np.fmin.reduce(cx, axis=1), np.fmax.reduce(cx, axis=1)           # NaN-safe envelopes (T*F,)
    y_lo, y_hi = np.fmin.reduce(cy, axis=1), np.fmax.reduce(cy, axis=1)
    for mm, r in enumerate(rad):
        rows = np.flatnonzero((ox[mm] >= x_lo - r) & (ox[mm] <= x_hi + r) & (oy[mm] >= y_lo - r) & (oy[mm] <= y_hi + r))
        if len(rows) == 0:                                                       # never near any ego box
            continue
        dx, dy = cx[rows] - ox[mm, rows, None], cy[rows] - oy[mm, rows, None]    # (rows, K)
        jj, ki = np.divmod(np.flatnonzero(dx * dx + dy * dy <= r * r), k)
        hits.append((ki, rows[jj], np.full(len(ki), mm)))
    ki, ji, mi = (np.concatenate(z) for z in zip(*hits)) if hits else (np.zeros(0, int),) * 3
    ti, fi, fr = ji // f_n, ji % f_n, frame[ji]                                  # step, projection, frame
    d = np.stack([sc.obj_xy[mi, fr, 0] - cx[ji, ki], sc.obj_xy[mi, fr, 1] - cy[ji, ki]], -1)
    ok = boxes_overlap(d, cos[ki, ti], sin[ki, ti], sc.ego_hl, sc.ego_hw, sc.obj_cos[mi, fr], sc.obj_sin[mi, fr],
                       sc.obj_hl[mi], sc.obj_hw[mi])
    return ki[ok], ti[ok], fi[ok], mi[ok]


def _first_contact_rule(k, m, ki, si, mi, bad):
    """Events (k, si, m): counts only if no earlier event of the same (k, m) was harmless (-> ignore list)."""
    first_harmless = np.full(k * m, np.iinfo(np.int64).max)
    np.minimum.at(first_harmless, (ki * m + mi)[~bad], si[~bad])
    return bad & (si < first_harmless[ki * m + mi])


TTC_PROJECTIONS = np.arange(0, 10, 3)                                           # f = 0, 3, 6, 9 steps ahead


def _all_contacts(sc, states, center, cos, sin, n_ttc):
    """The box-object contacts both NC and TTC need, found once: TTC's (k, t, f, m) for steps t < n_ttc, each box
    moved by speed * (cos h, sin h) * 0.1 f against frame t + f; NC's (k, t, m) are the unmoved boxes (f = 0) at
    all steps. Returns (ttc contacts, nc contacts)."""
    speed = np.hypot(states[:, :n_ttc, VX], states[:, :n_ttc, VY])              # (K, T)
    c, s = cos[:, :n_ttc], sin[:, :n_ttc]
    fdt = (TTC_PROJECTIONS * DT)[None, :, None]                                  # (1, F, 1) seconds ahead
    cx = center[:, :n_ttc, 0].T[:, None, :] + (c * speed).T[:, None, :] * fdt    # (T, F, K) moved centres
    cy = center[:, :n_ttc, 1].T[:, None, :] + (s * speed).T[:, None, :] * fdt
    ttc = _contacts(sc, cx, cy, c, s, TTC_PROJECTIONS)
    unmoved = ttc[2] == 0
    nc = [z[unmoved] for z in ttc]
    if n_ttc < states.shape[1]:                                                   # v2: NC's steps beyond TTC's
        rest = center[:, n_ttc:].transpose(2, 1, 0)[:, :, None, :]               # (2, T', 1, K)
        ki, ti, fi, mi = _contacts(sc, rest[0], rest[1], cos[:, n_ttc:], sin[:, n_ttc:], np.array([0]),
                                   first_frame=n_ttc)
        nc = [np.concatenate(z) for z in zip(nc, (ki, ti + n_ttc, fi, mi))]
    return ttc, nc


def no_at_fault_collisions(sc, states, cos, sin, center, at_risk, contacts):
    """NC (PDMScorer._calculate_no_at_fault_collision): at every step 0..40 the ego box meets the objects of the same
    10 Hz frame. Type by precedence (pdm_scorer_utils.get_collision_type): stopped ego (<= 0.05 m/s), stopped track
    (static type or first-seen speed <= 0.05), rear (centroid > 150 deg off the heading, seen from the rear axle),
    front (front edge FL-FR touches), lateral. At fault: front, stopped track, or lateral while in multiple lanes /
    off-road; value 0 for agents, 0.5 for static objects, NC = min. A token whose first contact is not at fault is
    ignored for the rest of that proposal. contacts: (k, t, f, m) of the boxes meeting objects (f = 0). Returns NC
    (K,)."""
    k, m, nc = states.shape[0], len(sc.obj_hl), np.ones(states.shape[0])
    ki, ti, _, mi = contacts
    st, obj = states[ki, ti], sc.obj_xy[mi, ti]
    ego_stopped = np.hypot(st[:, VX], st[:, VY]) <= CFG.stopped_speed
    behind = _relative_angle(st[:, X], st[:, Y], st[:, HEADING], obj[:, 0], obj[:, 1]) > np.deg2rad(150)
    ca, sa = cos[ki, ti], sin[ki, ti]
    front_mid = center[ki, ti] + sc.ego_hl * np.stack([ca, sa], -1)             # front edge = zero-length box
    front = boxes_overlap(obj - front_mid, ca, sa, 0.0, sc.ego_hw, sc.obj_cos[mi, ti], sc.obj_sin[mi, ti],
                          sc.obj_hl[mi], sc.obj_hw[mi])
    stopped_track = sc.obj_stopped[mi]                                          # lateral = none of the others
    lateral = ~stopped_track & ~behind & ~front
    fault = ~ego_stopped & (stopped_track | (~behind & front) | (lateral & at_risk[ki, ti]))
    counted = _first_contact_rule(k, m, ki, ti, mi, fault)
    np.minimum.at(nc, ki[counted], sc.obj_value[mi[counted]])
    return nc


def time_to_collision(sc, states, at_risk_or_junction, contacts):
    """TTC (PDMScorer._calculate_ttc): for each step t of the given states (v1.1: 0..40, v2: 0..31) and f = 0, 3, 6,
    9 the ego box, moved by speed * (cos h, sin h) * 0.1 f, meets the objects of frame t + f. Steps with ego speed
    < 5e-3 are skipped. Violation if the object's centroid is ahead (< 30 deg from the unshifted rear axle) or, while
    in multiple lanes / off-road / rear axle in an intersection, not behind (<= 150 deg); otherwise the token is
    ignored for the rest of that proposal. contacts: (k, t, f, m) from _all_contacts. Returns TTC (K,)."""
    k, m, f_idx = states.shape[0], len(sc.obj_hl), TTC_PROJECTIONS
    ttc, ki, ti, fi, mi = np.ones(k), *contacts
    keep = np.hypot(states[ki, ti, VX], states[ki, ti, VY]) >= CFG.ttc_stopped_speed
    ki, ti, fi, mi = ki[keep], ti[keep], fi[keep], mi[keep]
    st, obj = states[ki, ti], sc.obj_xy[mi, ti + f_idx[fi]]
    ang = _relative_angle(st[:, X], st[:, Y], st[:, HEADING], obj[:, 0], obj[:, 1])
    bad = (ang < np.deg2rad(30)) | (at_risk_or_junction[ki, ti] & ~(ang > np.deg2rad(150)))
    ttc[ki[_first_contact_rule(k, m, ki, ti * len(f_idx) + fi, mi, bad)]] = 0.0
    return ttc


def drivable_area_compliance(non_drivable):
    """DAC (PDMScorer._calculate_drivable_area_compliance): 0 if at any step 0..40 a corner of the ego box lies in no
    ROADBLOCK / INTERSECTION / CARPARK_AREA / DRIVABLE_AREA polygon (strict interior; lanes do not count, the centre
    is not checked), else 1."""
    return np.where(non_drivable.any(axis=1), 0.0, 1.0)


def driving_direction_compliance(center, oncoming):
    """DDC (PDMScorer._calculate_driving_direction_compliance): centre displacement summed over oncoming steps in
    every 11-sample window; max < 2 m -> 1, < 6 m -> 0.5, else 0. v1.1: oncoming = centre in no on-route lane, weight
    0 (reported only); v2: and not strictly inside an INTERSECTION polygon, multiplicative."""
    step = np.where(oncoming, np.pad(np.linalg.norm(np.diff(center, axis=1), axis=-1), ((0, 0), (1, 0))), 0.0)
    win, lo, hi = CFG.ddc
    windows = np.lib.stride_tricks.sliding_window_view(np.pad(step, ((0, 0), (win, 0))), win + 1, axis=1)
    worst = windows.sum(-1).max(1)
    return np.where(worst < lo, 1.0, np.where(worst < hi, 0.5, 0.0))


def traffic_light_compliance(sc, corners, center, cos, sin):
    """TLC (PDMScorer._calculate_traffic_light_compliance, v2): 0 if at any step 0..40 the ego box meets (touching
    counts) a red-light pseudo-object of that frame, i.e. the polygon of an on-route lane connector whose light is
    red; else 1. No exemption for an ego already inside the connector at t = 0."""
    tlc = np.ones(len(center))
    if not sc.lights:
        return tlc
    # half extents of the boxes' bounding boxes (a hair wider than the corners': a prefilter only)
    ex = sc.ego_hl * np.abs(cos) + sc.ego_hw * np.abs(sin) + 1e-9
    ey = sc.ego_hl * np.abs(sin) + sc.ego_hw * np.abs(cos) + 1e-9
    cx, cy = center[..., 0], center[..., 1]
    for edges, red in sc.lights:
        bb = bbox(edges)
        near = (red[None, :] & (cx - ex <= bb[2]) & (cx + ex >= bb[0]) & (cy - ey <= bb[3]) &
                (cy + ey >= bb[1]))
        ki, ti = np.nonzero(near)
        hit = box_meets_polygon(center[ki, ti], cos[ki, ti], sin[ki, ti], sc.ego_hl, sc.ego_hw, corners[ki, ti],
                                edges)
        tlc[ki[hit]] = 0.0
    return tlc


def lane_keeping(sc, center, centre_junction):
    """LK (PDMScorer._calculate_lane_keeping, v2): a counter over steps 0..40 counts the steps whose centre is
    more than 0.5 m from the centerline polyline and resets on any other step; steps with the centre strictly inside
    an INTERSECTION polygon are skipped without a reset. LK = 0 once the counter reaches 20 (2 s), else 1."""
    steps, (k, t) = CFG.lane_keeping[1], center.shape[:2]
    far = ~sc.centerline.within(center.reshape(-1, 2)).reshape(k, t)
    count = np.cumsum(far & ~centre_junction, axis=1)                            # deviating steps so far
    last_reset = np.maximum.accumulate(np.where(~far & ~centre_junction, count, 0), axis=1)
    return np.where((count - last_reset).max(axis=1) >= steps, 0.0, 1.0)


def progress_raw(sc, center):
    """EP raw progress (PDMScorer._calculate_progress): arc length of the box centre at t = 40 minus t = 0 (the
    shared logged start, projected once) along the centerline (shapely LineString.project: nearest point, first
    segment on ties), clipped at 0."""
    arc = sc.centerline.project(np.concatenate([center[:1, 0], center[:, -1]]))     # (1 + K,)
    return np.clip(arc[1:] - arc[0], 0.0, None)


# ------------------------------------------------------------------------------------------------ all metrics
def _score_states(sc: _Scene, states, history=True):
    """All per-proposal metrics of simulated states (K, 41, 11) under the scene's version; EP normalisation is left
    to the caller. history: compute v2's history comfort (not needed for the reference)."""
    corners, center, cos, sin = _ego_geometry(states, sc.ego_hl, sc.ego_hw, sc.ego_c)
    areas = _ego_areas(sc, corners, center, states[..., :2])
    at_risk = areas["multiple"] | areas["non_drivable"]
    n_ttc = N_STATES if sc.version == "v1.1" else CFG.ttc_steps_v2
    ttc_contacts, nc_contacts = _all_contacts(sc, states, center, cos, sin, n_ttc)
    met = dict(nc=no_at_fault_collisions(sc, states, cos, sin, center, at_risk, nc_contacts),
               dac=drivable_area_compliance(areas["non_drivable"]), progress=progress_raw(sc, center),
               ttc=time_to_collision(sc, states, at_risk | areas["rear_junction"], ttc_contacts))
    if sc.version == "v1.1":
        met.update(c=comfort.comfort(states), ddc=driving_direction_compliance(center, areas["oncoming"]))
        return met
    met.update(ddc=driving_direction_compliance(center, areas["oncoming"] & ~areas["centre_junction"]),
               tlc=traffic_light_compliance(sc, corners, center, cos, sin),
               lk=lane_keeping(sc, center, areas["centre_junction"]),
               hc=comfort.history_comfort(sc.history, states, sc.ego_c) if history else np.ones(len(states)))
    return met


# ------------------------------------------------------------------------------------------------ aggregation
def _aggregate(met, norm_raw):
    """v1.1 EP and score (PDMScorer._aggregate_scores). norm_raw: (K,) max of progress * NC * DAC over the proposals
    of each candidate's scorer call. EP = raw / max if max > 5 m, else 1 (0 where NC * DAC = 0). Returns EP, score."""
    multi = met["nc"] * met["dac"]
    with np.errstate(divide="ignore", invalid="ignore"):
        ep = np.where(norm_raw > CFG.progress_distance_threshold, met["progress"] * multi / norm_raw,
                      np.where(multi == 0.0, 0.0, 1.0))
    return ep, multi * np.dot(CFG.weights, [ep, met["ttc"], met["c"], met["ddc"]]) / sum(CFG.weights)


def _product_v2(met):
    """The v2 multiplicative metrics' product NC * DAC * DDC * TLC (MultiMetricIndex order)."""
    return met["nc"] * met["dac"] * met["ddc"] * met["tlc"]


def _ep_v2(met, norm_raw):
    """v2 EP (PDMScorer._aggregate_pdm_scores): norm_raw = max of progress * product over the proposals of the call;
    EP = clip(progress / norm, 0, 1) with the candidate's own unmasked progress if norm > 5 m, else 1 for all."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(norm_raw > CFG.progress_distance_threshold, np.clip(met["progress"] / norm_raw, 0.0, 1.0), 1.0)


def _weighted_v2(met, ec=None):
    """(5 EP + 5 TTC + 2 LK + 2 HC [+ 2 EC]) / (14 [16]): run_pdm_score_one_stage.compute_final_scores, where a
    missing EC (NaN or None) takes weight 0 (without EC this is also PDMScorer._aggregate_pdm_scores)."""
    w = np.array(CFG.weights_v2)
    ec = np.full(len(met["ep"]), np.nan) if ec is None else ec
    has_ec = ~np.isnan(ec)
    values = np.stack([met["ep"], met["ttc"], met["lk"], met["hc"], np.where(has_ec, ec, 0.0)])   # (5, K)
    weights = np.where(has_ec, w[:, None], np.r_[w[:4], 0.0][:, None])
    return (values * weights).sum(axis=0) / weights.sum(axis=0)


def _row(r):
    """One candidate (or a whole batch) as a float array; an all-NaN (8, 3) row for anything that is not numeric."""
    try:
        return np.asarray(r, np.float64)
    except (TypeError, ValueError):
        return np.full((8, 3), np.nan)


def _shape(x):
    try:
        return np.shape(x)
    except ValueError:                     # a ragged list of rows
        return None


def _check_rows(trajectories):
    """(K, 8, 3) float array with invalid rows zeroed, and the (K,) validity mask (wrong shape or non-finite)."""
    if _shape(trajectories) == (8, 3):     # one trajectory, not 8 candidates of 3 numbers: the caller means K = 1
        raise ValueError("score() takes K candidates (K, 8, 3); got one (8, 3) trajectory: pass trajectory[None]")
    arr = _row(trajectories)                                                    # fast path: a (K, 8, 3) array
    if arr.ndim != 3 or arr.shape[1:] != (8, 3):                                # else row by row
        arr = np.array([r if r.shape == (8, 3) else np.full((8, 3), np.nan) for r in map(_row, trajectories)])
    valid = np.isfinite(arr.reshape(-1, 24)).all(axis=1)
    return np.where(valid[:, None, None], arr.reshape(-1, 8, 3), 0.0), valid


def _metrics_in_chunks(cache, sc, traj, history=True, previous=None):
    """_score_states of all K candidates, CFG.chunk at a time, concatenated. previous: (ego, plans (K or 1, 8, 3))
    of the previous frame, simulated from that ego, for v2's EC (met["ec"])."""
    parts, prev_once = [], None
    if previous is not None and len(previous[1]) == 1:
        prev_once = simulation.simulate(previous[0], previous[1], cache.ego_wheel_base)
    for i in range(0, len(traj), CFG.chunk):
        states = simulate(cache, traj[i:i + CFG.chunk])
        met = _score_states(sc, states, history)
        if previous is not None:
            prev = prev_once if prev_once is not None else \
                simulation.simulate(previous[0], previous[1][i:i + CFG.chunk], cache.ego_wheel_base)
            met["ec"] = comfort.two_frame_extended_comfort(states, prev)[0]
        parts.append(met)
    if not parts:                                                                # K = 0
        keys = ("nc", "dac", "progress", "ttc") + (("c", "ddc") if sc.version == "v1.1" else ("ddc", "tlc", "lk", "hc"))
        return {key: np.zeros(0) for key in keys + (("ec",) if previous is not None else ())}
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def _reference_metrics(cache, sc):
    """Metrics of the reference (cache.reference, or PDM-Closed when it is None), memoised per reference."""
    ref = np.asarray(cache.reference if cache.reference is not None else pdm_closed(cache), np.float64)
    if sc.ref_key != ref.tobytes():
        sc.ref_metrics, sc.ref_key = _score_states(sc, simulate(cache, ref[None]), history=False), ref.tobytes()
    return sc.ref_metrics


def score(cache: MetricCache, trajectories, ep_mode: str = "pairwise", version: str = "v1.1", *, human=None,
          previous=None, human_filter: bool = True):
    """Sub-scores of K candidates (K, 8, 3) (rear-axle poses at 0.5..4.0 s relative to the ego).

    ep_mode="pairwise" (every benchmark number and training target: S*_sim, Stage II rewards): each candidate's EP is
    normalised against the reference alone, exactly as NAVSIM's `pdm_score`, so a label does not depend on the other
    candidates scored with it; "batch": against the best of the reference and all K candidates, as one
    `score_proposals` call (what WoTE-style anchor labels do). The reference is `cache.reference`, or
    `pdm_closed(cache)` (memoised) when it is None. Invalid rows (wrong shape, NaN/inf) get NaN scores and
    valid=False; they never affect the other rows.

    version="v1.1" -> PDMResults (PDMS). version="v2" -> EPDMResults (EPDMS), with the v2-only keywords:
      human: (8, 3) the logged human plan (NAVSIM's metric_cache.human_trajectory, relative to the ego), scored alone
          for the human-penalty filter (pdm_score.pdm_score: a sub-score the human scores exactly 0 on is set to 1
          for every candidate, then the product and the weighted metrics are recomputed; EP is not renormalised).
          None: no filter, as NAVSIM's synthetic scenes.
      previous: (ego, plans): the previous frame's (0.5 s earlier) ego state (7,) in this cache's frame and the
          plans made there, (K, 8, 3) or one (8, 3) for all, relative to that ego; gives the two-frame extended
          comfort EC (weight 2 of 16). None: EC is NaN and its weight is dropped (/ 14).
      human_filter: False scores without the filter even when `human` is given (the values are in .unfiltered
          anyway)."""
    if ep_mode not in ("pairwise", "batch"):
        raise ValueError(f"ep_mode must be 'pairwise' or 'batch', got {ep_mode!r}")
    if version not in VERSIONS:
        raise ValueError(f"version must be one of {VERSIONS}, got {version!r}")
    traj, valid = _check_rows(trajectories)
    if version == "v2":
        return _score_v2(cache, traj, valid, ep_mode, human, previous, human_filter)
    if human is not None or previous is not None:
        raise ValueError("human= and previous= are NAVSIM v2 inputs; use version='v2'")
    sc = _prepare(cache, "v1.1")
    ref = _reference_metrics(cache, sc)
    ref_raw = float(ref["progress"][0] * ref["nc"][0] * ref["dac"][0])
    met = _metrics_in_chunks(cache, sc, traj)
    if len(traj):
        valid &= np.all([np.isfinite(v) for v in met.values()], axis=0)
    raw = met["progress"] * met["nc"] * met["dac"]
    norm = np.maximum(raw, ref_raw) if ep_mode == "pairwise" else np.full(len(raw), max([ref_raw, *raw[valid]]))
    ep, total = _aggregate(met, norm)
    nan = np.where(valid, 1.0, np.nan)
    return PDMResults(met["nc"] * nan, met["dac"] * nan, ep * nan, met["ttc"] * nan, met["c"] * nan,
                      met["ddc"] * nan, total * nan, valid, met["progress"] * nan)


V2_KEYS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")                  # filterable, METRIC_FIELDS_V2 order


def _human_metrics(cache, sc, human):
    """The human plan scored alone (one proposal, no past: HC = 1; EP normalised by itself), memoised."""
    human = np.asarray(human, np.float64)
    if human.shape != (8, 3) or not np.all(np.isfinite(human)):
        raise ValueError(f"human: expected a finite (8, 3) plan, got shape {human.shape}")
    if sc.human_key != human.tobytes():
        met = _score_states(sc, simulate(cache, human[None]), history=False)
        met["ep"] = _ep_v2(met, met["progress"] * _product_v2(met))
        sc.human_metrics, sc.human_key = {key: float(met[key][0]) for key in V2_KEYS}, human.tobytes()
    return sc.human_metrics


def _previous_states(previous, k):
    """score's `previous` checked: plans (K or 1, 8, 3) with invalid rows zeroed, their validity mask, ego (7,)."""
    try:
        ego, plans = previous
    except (TypeError, ValueError):
        raise ValueError("previous: expected (ego (7,), plans (K, 8, 3) or (8, 3))") from None
    ego = np.asarray(ego, np.float64)
    if ego.shape != (7,) or not np.all(np.isfinite(ego)):
        raise ValueError(f"previous: the ego state must be a finite (7,) array, got shape {ego.shape}")
    plans, ok = _check_rows(np.asarray(plans, np.float64)[None] if np.shape(plans) == (8, 3) else plans)
    if len(plans) not in (1, k):
        raise ValueError(f"previous: {len(plans)} plans for {k} candidates (give K plans or one)")
    return plans, ok, ego


def _score_v2(cache, traj, valid, ep_mode, human, previous, human_filter):
    """score(version="v2"): raw metrics, EP, human filter, EC, EPDMS; see score."""
    sc = _prepare(cache, "v2")
    ref = _reference_metrics(cache, sc)
    ref_raw = float(ref["progress"][0] * _product_v2(ref)[0])
    prev = None
    if previous is not None:
        plans, ok, prev_ego = _previous_states(previous, len(traj))
        valid &= ok if len(ok) == len(traj) else ok[0]
        prev = (prev_ego, plans)
    met = _metrics_in_chunks(cache, sc, traj, previous=prev)
    if len(traj):
        valid &= np.all([np.isfinite(v) for v in met.values()], axis=0)
    ec = met.pop("ec", None)
    raw = met["progress"] * _product_v2(met)
    norm = np.maximum(raw, ref_raw) if ep_mode == "pairwise" else np.full(len(raw), max([ref_raw, *raw[valid]]))
    met["ep"] = _ep_v2(met, norm)
    raw_result = _results_v2(met, ec, valid)
    if human is None or not human_filter:
        raw_result.human = None if human is None else _human_metrics(cache, sc, human)
        raw_result.unfiltered = replace(raw_result)
        return raw_result
    him = _human_metrics(cache, sc, human)
    forgiven = [key for key in V2_KEYS if him[key] == 0]                          # exactly 0: 0.5 is not forgiven
    filtered = {**met, **{key: np.where(np.isnan(met[key]), np.nan, 1.0) for key in forgiven}}
    result = _results_v2(filtered, ec, valid, pdm_score=raw_result.pdm_score)
    result.unfiltered, result.human = raw_result, dict(him)
    return result


def _results_v2(met, ec, valid, pdm_score=None):
    """EPDMResults from (possibly filtered) metrics, EC (K,) or None; NaN where not valid."""
    nan = np.where(valid, 1.0, np.nan)
    product = _product_v2(met)
    own = product * _weighted_v2(met)                                            # EC excluded: the scorer's
    final = product * _weighted_v2(met, ec)
    ec = np.full(len(product), np.nan) if ec is None else ec
    return EPDMResults(*(met[key] * nan for key in V2_KEYS), two_frame_extended_comfort=ec * nan,
                       score=final * nan, valid=valid, multiplicative_metrics_prod=product * nan,
                       pdm_score=(own if pdm_score is None else pdm_score) * nan, progress_raw=met["progress"] * nan)


# ------------------------------------------------------------------------------------------------ PDM-Closed
def pdm_closed(cache: MetricCache) -> np.ndarray:
    """A simplified PDM-Closed reference (NAVSIM's MetricCacheProcessor runs PDMClosedPlanner,
    navsim/planning/simulation/planner/pdm_planner/pdm_closed_planner.py): 3 paths (centerline, +-1 m) x IDM at
    0.2..1.0 of the speed limit = 15 proposals (IDM: min gap 1 m, headway 1.5 s, a_max 1.5, b 3.0 as NAVSIM's
    BatchIDMPolicy); the lead is the nearest object present at t = 0 on the path, moved at constant velocity, or a
    red-light polygon (stopped). The proposals are simulated and scored with v1.1's rules (batch EP) against that
    constant-velocity forecast, and the best is kept. Returns (8, 3) poses at 0.5..4.0 s relative to the ego rear
    axle. Memoised on the cache."""
    sc = _prepare(cache)
    if sc.pdm_closed is None:
        ego, cl = np.asarray(cache.ego, np.float64), np.asarray(cache.centerline, np.float64)
        front_length = cache.ego_rear_axle_to_center + cache.ego_length / 2     # rear axle -> front bumper
        forecast = forecast_cache(cache)
        b0 = forecast.obj_boxes[:, 0]                                            # (N, 7) objects at t = 0
        lights = [np.r_[p.mean(0), np.ptp(p, 0).max() / 2, 0, 0][None] for p in map(np.asarray,
                                                                                 cache.red_light_polygons)]
        obs = np.concatenate([np.c_[b0[:, :2], np.maximum(b0[:, 3], b0[:, 4]) / 2, b0[:, 5:7]],  # x, y, r, vx, vy
                              [[1e9, 1e9, 0.0, 0.0, 0.0]]] + lights)             # sentinel: never on the path
        frac, proposals, heading = np.array([0.2, 0.4, 0.6, 0.8, 1.0])[:, None], [], np.unwrap(cl[:, 2])
        for offset in (0.0, -1.0, 1.0):
            path = cl[:, :2] + offset * np.stack([-np.sin(cl[:, 2]), np.cos(cl[:, 2])], -1)
            arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
            s_ego = _project(path, arc, ego[None, :2])[0][0]
            s_obs, lat, tangent = _project(path, arc, obs[:, :2])
            v_obs = (obs[:, 3:5] * tangent).sum(-1)
            on_path = np.abs(lat) < cache.ego_width / 2 + obs[:, 2]
            s, v, traj_s = np.full((5, 1), s_ego), np.full((5, 1), math.hypot(ego[3], ego[4])), []
            for step in range(40):                                               # IDM at 10 Hz, over the 5 speeds
                rear = s_obs + v_obs * step * DT - obs[:, 2]                     # obstacle rear along the path
                ahead = on_path & (rear > s)                                     # (5, N)
                j = np.argmin(np.where(ahead, rear, np.inf), axis=1)
                has = ahead[np.arange(5), j][:, None]                            # a lead exists
                gap = np.where(has, rear[j][:, None] - s - front_length, np.inf)
                v_lead = np.where(has, np.maximum(v_obs[j][:, None], 0.0), v)
                s_star = 1.0 + v * 1.5 + v * (v - v_lead) / (2 * math.sqrt(1.5 * 3.0))
                acc = 1.5 * (1 - (v / (frac * cache.speed_limit)) ** 4 - (s_star / np.maximum(gap, 1e-3)) ** 2)
                v_next = np.maximum(v + np.clip(acc, -3.0, 1.5) * DT, 0.0)
                s, v = s + (v + v_next) / 2 * DT, v_next
                traj_s.append(s[:, 0])
            for sk in np.array(traj_s)[4::5].T:                                  # at 0.5..4.0 s
                pose = np.stack([np.interp(sk, arc, p) for p in (path[:, 0], path[:, 1], heading)], -1)
                proposals.append(_to_relative(ego, pose))
        proposals = np.array(proposals)                                          # (15, 8, 3)
        met = _score_states(_Scene(forecast.validate(), "v1.1", same_map=sc), simulate(forecast, proposals))
        raw = met["progress"] * met["nc"] * met["dac"]
        sc.pdm_closed = proposals[int(np.argmax(_aggregate(met, np.full(len(raw), raw.max()))[1]))]
    return sc.pdm_closed.copy()


def _project(path, arc, pts):
    """Arc length, signed lateral offset and unit tangent of points (N, 2) on a polyline."""
    a, d = path[:-1], np.diff(path, axis=0)
    l2 = np.maximum((d * d).sum(-1), 1e-12)
    rel = pts[:, None] - a                                                       # (N, S, 2)
    f = np.clip((rel * d).sum(-1) / l2, 0, 1)
    j, n = ((rel - f[..., None] * d) ** 2).sum(-1).argmin(1), np.arange(len(pts))
    tan, r = d[j] / np.sqrt(l2[j])[:, None], rel[n, j]
    return arc[j] + f[n, j] * np.sqrt(l2[j]), tan[:, 0] * r[:, 1] - tan[:, 1] * r[:, 0], tan


def _to_relative(ego, poses):
    """Cache-frame poses -> poses relative to the ego rear axle (inverse of relative_to_absolute_poses)."""
    c, s, dx, dy = math.cos(ego[2]), math.sin(ego[2]), poses[:, 0] - ego[0], poses[:, 1] - ego[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(poses[:, 2] - ego[2])], -1)


def forecast_cache(cache: MetricCache, moving: bool = True) -> MetricCache:
    """Copy of the cache whose objects are those present at t = 0, moved at constant velocity (PDM-Closed's view), or
    frozen where they are (moving=False: what one camera frame shows). Its reference is zeros: for NC / TTC only."""
    keep = np.asarray(cache.obj_present, bool)[:, 0]
    agent = np.array([t in AGENT_TYPES for t in cache.obj_types], bool)[keep]
    boxes = np.repeat(np.asarray(cache.obj_boxes, np.float64)[keep, :1], 11, axis=1)
    boxes[..., 5:7] *= agent[:, None, None] * moving                             # static objects do not move
    boxes[..., :2] += boxes[..., 5:7] * (np.arange(11) * 0.5)[None, :, None]
    tokens = [x for x, k in zip(cache.obj_tokens, keep) if k]
    types = [x for x, k in zip(cache.obj_types, keep) if k]
    return replace(cache, obj_tokens=tokens, obj_types=types, obj_boxes=boxes,
                   obj_present=np.ones(boxes.shape[:2], bool), reference=np.zeros((8, 3)))


# ------------------------------------------------------------------------------------------------ CSV
# NAVSIM's CSV columns: v1.1 run_pdm_score.py, v2 run_pdm_score_one_stage.py (with its "average_all_frames" row)
CSV_COLUMNS = ("token", "valid", "no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
               "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score")
CSV_COLUMNS_V2 = ("token", "valid") + METRIC_FIELDS_V2 + ("score",)


def _columns(results):
    """{CSV column: (N,) array} of one result with (N,) arrays or a list of per-scene results of length 1, and the
    CSV layout (columns, name of the average row) of its version."""
    results = [results] if isinstance(results, (PDMResults, EPDMResults)) else list(results)
    v2 = bool(results) and isinstance(results[0], EPDMResults)
    columns, average_name = (CSV_COLUMNS_V2, "average_all_frames") if v2 else (CSV_COLUMNS, "average")
    cols = {c: np.concatenate([np.atleast_1d(getattr(r, c)) for r in results]) for c in columns[1:]}
    return cols, columns, average_name


def average(results) -> dict:
    """NAVSIM's average row: {metric column: mean over the rows that have it} (invalid rows and a missing v2 EC
    are NaN and skipped; per-scene scores averaged, never recombined; NaN if no row has it), plus "n_invalid".
    `results` as for write_csv, v1.1 or v2."""
    cols, columns, _ = _columns(results)
    avg = {m: float(np.nanmean(cols[m])) if np.any(~np.isnan(cols[m])) else float("nan") for m in columns[2:]}
    return {**avg, "n_invalid": int((~cols["valid"].astype(bool)).sum())}


def _fmt(x):
    """A CSV cell: empty for NaN (pandas writes NaN as an empty field), else the float's repr."""
    return "" if np.isnan(x) else repr(float(x))


def write_csv(path, tokens, results) -> float:
    """NAVSIM's CSV: an unnamed index column, one row per scene, then the average row (see `average`). `results`:
    one PDMResults / EPDMResults with (N,) arrays (one row per scene) or a list of per-scene results of length 1.
    Returns the average score."""
    cols, columns, average_name = _columns(results)
    if len(cols["score"]) != len(tokens):
        raise ValueError(f"write_csv: {len(tokens)} tokens for {len(cols['score'])} result rows")
    metrics = columns[2:]
    avg = [average(results)[m] for m in metrics]
    rows = [[i, tok, bool(cols["valid"][i])] + [_fmt(cols[m][i]) for m in metrics] for i, tok in enumerate(tokens)]
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows([[""] + list(columns)] + rows +
                                 [[len(tokens), average_name, bool(np.all(cols["valid"]))] + [_fmt(a) for a in avg]])
    return avg[-1]


# ------------------------------------------------------------------------------------------------ benchmark
def _rect(x0, x1, y0, y1):
    """An axis-aligned rectangle (4, 2)."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)


def benchmark_scene(seed=0) -> MetricCache:
    """Synthetic 2-lane road with a 0.5 m shoulder: 10 sections x (1 roadblock + 2 lanes) = 30 map polygons, and 24
    objects: 12 vehicles in both lanes (4..14 m/s, >= 12 m from the ego), 4 pedestrians and 4 cyclists beside the
    road, 2 cones and 2 barriers on the shoulders; ego at 10 m/s in the right lane. For v2 (v1.1 ignores them): 1.5 s
    of past at 10 m/s and a light on the right lane at 40..70 m that turns red at 2.5 s."""
    rng, x0s = np.random.default_rng(seed), -50.0 + 30 * np.arange(10)
    lanes, ids = [_rect(x, x + 30, y, y + 3.5) for x in x0s for y in (-1.75, 1.75)], [f"lane_{i}" for i in range(20)]
    vehicle = ("vehicle", 4.8, 2.0, (0.0, 3.5), (4, 14), (-60, 80))            # type, size, y, speed, x ranges
    beside = [("pedestrian", 0.6, 0.6, (-3.0, 7.0), (0.5, 2), (0, 100)), ("bicycle", 1.8, 0.7, (-3.0, 7.0), (1, 5),
                                                                          (0, 100))]
    static = [(typ, 0.5, 0.5, (-2.0, 5.5), (0, 0), (10, 100)) for typ in ("traffic_cone", "barrier")]
    spec = [vehicle] * 12 + beside * 4 + static * 2
    boxes, tk = np.zeros((len(spec), 11, 7)), np.arange(11) * 0.5
    for m, (typ, length, width, ys, vs, xs) in enumerate(spec):
        v, x = rng.uniform(*vs), rng.uniform(*xs)
        x += 24 * (typ == "vehicle" and abs(x) < 12)                             # clear of the ego at t = 0
        boxes[m, :, 0], boxes[m, :, 1], boxes[m, :, 3:6] = x + v * tk, rng.choice(ys), (length, width, v)
    cl = np.stack([np.arange(-50, 250.0), np.zeros(300), np.zeros(300)], 1)
    past = np.array([[-10.0 * t, 0, 0, 10.0, 0, 0, 0] for t in (1.5, 1.0, 0.5)])
    return MetricCache(np.array([0, 0, 0, 10.0, 0, 0, 0]), [f"obj_{m}" for m in range(len(spec))],
                       [t[0] for t in spec], boxes, np.ones(boxes.shape[:2], bool),
                       [_rect(x, x + 30, -2.25, 5.75) for x in x0s],
                       ["ROADBLOCK"] * 10, lanes, ids, ids[::2], cl, light_lane_ids=["lane_6"],
                       light_polygons=[lanes[6]], light_red=np.arange(11)[None] >= 5, past_ego_states=past)


def _benchmark_candidates(n=8192, seed=1):
    """n candidates: 2..14 m/s, lateral -0.5..4 m, curving."""
    rng, t = np.random.default_rng(seed), np.arange(1, 9) * 0.5
    v, lat, yaw = rng.uniform(2, 14, (n, 1)), rng.uniform(-0.5, 4.0, (n, 1)), rng.uniform(-0.02, 0.02, (n, 1))
    x, y = v * t, lat * (1 - np.cos(np.pi * t / 4)) / 2 + yaw * (v * t) ** 2 / 20
    return np.stack([x, y, np.arctan2(np.gradient(y, axis=1), np.gradient(x, axis=1) + 1e-6)], -1)


@dataclass
class Config:
    benchmark: bool = arg(False, "time v1.1 and v2 scoring (trajectories/s, one thread) at K = 256 and 8192")
    repeats: int = arg(7, "timed repetitions per K and version (median and best reported)", lo=1)
    sizes: tuple = arg((256, 8192), "numbers of candidates K to time")


def main(cfg: Config):
    """The benchmark: v1.1 (PDMS) and v2 (EPDMS with the human filter, a 1.5 s past and the previous frame's plans,
    0.5 s earlier, for EC) on benchmark_scene, one thread, CPU time and wall clock (the machine may be shared)."""
    if not cfg.benchmark:
        return print("nothing to do: pass --benchmark (see --help)")
    cands, cache, t0 = _benchmark_candidates(max(cfg.sizes)), benchmark_scene(), time.perf_counter()
    cache.reference = pdm_closed(cache)
    human = cands[0]
    prev_ego = np.array([-5.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0])                  # 0.5 s earlier at 10 m/s
    kwargs = {"v1.1": {}, "v2": dict(human=human)}
    for version in VERSIONS:                                                     # warm-up: prepare, build grids
        score(cache, cands[:min(cfg.sizes)], version=version, **kwargs[version])
    print(f"scene: {len(cache.obj_tokens)} objects, {len(cache.drivable_polygons) + len(cache.lane_polygons)} map "
          f"polygons; per-scene preparation (both versions, grids built by a first call of K = {min(cfg.sizes)}) + "
          f"PDM-Closed + that call {1e3 * (time.perf_counter() - t0):.0f} ms")
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} (2 cores; one thread used here)")
    for k in cfg.sizes:
        kw = {"v1.1": {}, "v2": dict(kwargs["v2"], previous=(prev_ego, cands[:k]))}
        runs, rate = {v: [] for v in VERSIONS}, {}
        for _ in range(cfg.repeats):                                             # the versions take turns
            for version in VERSIONS:
                w0, c0 = time.perf_counter(), time.process_time()
                res = score(cache, cands[:k], version=version, **kw[version])
                runs[version].append((time.perf_counter() - w0, time.process_time() - c0, np.nanmean(res.score)))
        for version in VERSIONS:
            wall, cpu, mean = np.array(runs[version]).T
            rate[version] = k / np.median(cpu)
            print(f"{version:>4} K={k:5d}: {rate[version]:6.0f} traj/s per CPU-second median ({k / cpu.min():6.0f} "
                  f"best); wall clock {k / np.median(wall):6.0f} median, {1e3 * np.median(wall):6.1f} ms per call; "
                  f"mean score {mean[-1]:.3f}")
        print(f"        v2 / v1.1 speed at K={k}: {rate['v2'] / rate['v1.1']:.2f}")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main(parse_config(Config, doc=__doc__))
