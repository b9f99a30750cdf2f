"""The PDM sub-scores of simulated ego states in one scene: NAVSIM's PDMScorer metrics, vectorised over K candidates.

    from pdm import metrics
    sc = metrics.prepare(cache, "v1.1")                                   # per scene, memoised on the MetricCache
    met = metrics.score_states(sc, metrics.simulate(cache, trajectories))  # {"nc", "dac", "progress", "ttc", ...}

What does not depend on the candidates is prepared once per scene and version (`Scene`: objects interpolated to
10 Hz, map polygons and the centerline prepared for the predicates of pdm/geometry.py); the ego states come from
pdm/simulation.py; each metric is one function named after NAVSIM's (PDMScorer._calculate_*, cited in each): NC, DAC,
TTC, DDC, EP's raw progress, C (pdm/comfort.py), and v2's TLC, LK, HC. scorer.py aggregates them into PDMS / EPDMS.
The caches are scorer.MetricCache objects (read by attribute; this file imports nothing above pdm/).
"""
import math
import pickle
from dataclasses import dataclass

import numpy as np

from pdm import comfort, simulation
from pdm.geometry import Points, Polygon, Polyline, bbox, box_meets_polygon, boxes_overlap, ring_edges
from pdm.simulation import DT, HEADING, N_STATES, VX, VY, X, Y, principal, wrap

# NAVSIM's agent types (the objects that move and whose collisions count fully)
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")
# Chrysler Pacifica (nuPlan get_pacifica_parameters): MetricCache's default ego; poses are rear-axle poses.
EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER, WHEEL_BASE = 5.176, 2.297, 1.461, 3.089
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


# ------------------------------------------------------------------------------------------------ per-scene prep
def _interpolate_objects(c, n_key: int):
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


class Scene:
    """Everything of a MetricCache that does not depend on the candidates, for one version, computed once."""

    def __init__(self, c, version: str, same_map=None):
        """same_map: a Scene of a cache with the same map, whose prepared polygons and centerline are reused."""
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


def _meets_ego_at_t0(c, xyh0, size):
    """(M,) bool: object box at frame 0 meets the ego box at its logged pose (touching counts)."""
    e = np.asarray(c.ego, np.float64)
    ce, se = math.cos(e[2]), math.sin(e[2])
    centre = e[:2] + c.ego_rear_axle_to_center * np.array([ce, se])
    return boxes_overlap(xyh0[:, :2] - centre, ce, se, c.ego_length / 2, c.ego_width / 2,
                         np.cos(xyh0[:, 2]), np.sin(xyh0[:, 2]), size[:, 0] / 2, size[:, 1] / 2)


def _history_states(c):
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


def prepare(c, version: str = "v1.1") -> Scene:
    """The per-scene precomputation memoised on the cache, rebuilt (after validation) if any input changed."""
    key = hash(pickle.dumps({k: v for k, v in c.__dict__.items() if k not in ("_prep", "reference")}))
    if c.__dict__.get("_prep", (None,))[0] != key:
        c.validate()
        c.__dict__["_prep"] = (key, {})
    scenes = c.__dict__["_prep"][1]
    if version not in scenes:
        scenes[version] = Scene(c, version)
    return scenes[version]


# ------------------------------------------------------------------------------------------------ ego boxes
def _relative_angle(rx, ry, h, ox, oy):
    """nuPlan's relative angle: arccos(ego heading . unit(object - ego rear axle)), NaN at zero distance (no clip)."""
    vx, vy, n = ox - rx, oy - ry, np.hypot(ox - rx, oy - ry)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.arccos(np.cos(h) * (vx / n) + np.sin(h) * (vy / n))


def ego_geometry(states, hl=EGO_LENGTH / 2, hw=EGO_WIDTH / 2, c=REAR_AXLE_TO_CENTER):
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


def simulate(cache, trajectories) -> np.ndarray:
    """(K, 8, 3) rear-axle poses at 0.5..4.0 s relative to the ego -> (K, 41, 11) simulated states (NAVSIM layout,
    cache frame); see pdm/simulation.py. Rows are independent: a NaN row gives NaN states."""
    return simulation.simulate(cache.ego, trajectories, cache.ego_wheel_base)


# ------------------------------------------------------------------------------------------------ metrics
def ego_areas(sc: Scene, corners, center, rear):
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
def score_states(sc: Scene, states, history=True):
    """All per-proposal metrics of simulated states (K, 41, 11) under the scene's version; EP normalisation is left
    to the caller. history: compute v2's history comfort (not needed for the reference)."""
    corners, center, cos, sin = ego_geometry(states, sc.ego_hl, sc.ego_hw, sc.ego_c)
    areas = ego_areas(sc, corners, center, states[..., :2])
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
