"""NAVSIM's PDM scores of K candidate trajectories in one scene: v1.1 PDMS (the paper's metric) and v2 EPDMS.

    python scorer.py --benchmark        # v1.1 and v2 trajectories/s on one thread, K=256 and K=8192

One scene (MetricCache), K candidates (K, 8, 3) of rear-axle poses at 0.5..4.0 s -> 41 states at 10 Hz, re-simulated
by NAVSIM's LQR tracker and kinematic bicycle model (pdm/simulation.py) -> ego boxes -> sub-scores, vectorised over K
(pdm/metrics.py, with shapely's predicates done by pdm/geometry.py and the comfort filters by pdm/comfort.py) -> the
aggregates below, in this file, with the scene's reference PDM-Closed (its proposals: pdm/closed.py) and NAVSIM's CSV.
  version="v1.1": NAVSIM v1.1 (branch v1.1, 3e8291b) `navsim/evaluate/pdm_score.py::pdm_score`
      PDMS  = NC * DAC * (5 EP + 5 TTC + 2 C) / 12                           (DDC reported with weight 0)
  version="v2":   NAVSIM v2 (main, 0a380a9) `pdm_score` with the human-penalty filter, then the one-stage script's
      two-frame extended comfort and final score (navsim/planning/script/run_pdm_score_one_stage.py)
      EPDMS = NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16   (/ 14 without a previous frame)
The metrics re-implement navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py (PDMScorer, cited
by method name in pdm/metrics.py), pdm_scorer_utils.py (collision types) and pdm_comfort_metrics.py (comfort); the observation
follows navsim/planning/metric_caching/metric_cache_processor.py. tests/test_scorer.py (v1.1) and
tests/test_scorer_v2.py (v2) check them against golden scenes scored by NAVSIM's own code (tests/fixtures/).
"""
import csv
import os
import time

if __name__ == "__main__":                      # single-threaded BLAS for the benchmark (must precede numpy)
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import List, Optional

import numpy as np

from config import arg, parse_config
from pdm import closed, comfort, metrics, simulation
from pdm.metrics import CFG, EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER, WHEEL_BASE, simulate  # noqa: F401

# NAVSIM's object type names (navsim_scenario_utils.annotations_to_detection_tracks), minus "ego".
OBJECT_TYPES = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object")
DRIVABLE_TYPES = ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA", "DRIVABLE_AREA")
VERSIONS = ("v1.1", "v2")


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
    # the ego car (nuPlan VehicleParameters): the Pacifica by default; real/scene.py sets the car that recorded a log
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
        met = metrics.score_states(sc, states, history)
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
        sc.ref_metrics, sc.ref_key = metrics.score_states(sc, simulate(cache, ref[None]), history=False), ref.tobytes()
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
    sc = metrics.prepare(cache, "v1.1")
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
        met = metrics.score_states(sc, simulate(cache, human[None]), history=False)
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
    sc = metrics.prepare(cache, "v2")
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
    """A simplified PDM-Closed reference (NAVSIM's MetricCacheProcessor runs PDMClosedPlanner): the 15 IDM
    proposals of pdm/closed.py, simulated and scored with v1.1's rules (batch EP) against the constant-velocity
    forecast they were planned on; the best is kept. Returns (8, 3) poses at 0.5..4.0 s relative to the ego rear
    axle. Memoised on the cache."""
    sc = metrics.prepare(cache)
    if sc.pdm_closed is None:
        plans, forecast = closed.proposals(cache)
        met = metrics.score_states(metrics.Scene(forecast.validate(), "v1.1", same_map=sc),
                                   metrics.simulate(forecast, plans))
        raw = met["progress"] * met["nc"] * met["dac"]
        sc.pdm_closed = plans[int(np.argmax(_aggregate(met, np.full(len(raw), raw.max()))[1]))]
    return sc.pdm_closed.copy()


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
