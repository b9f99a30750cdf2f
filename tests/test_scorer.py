"""Tests of scorer.py against independent truth: NAVSIM's own v1.1 scorer (golden fixture), hand-built scenes with
sub-scores derived by hand from the rules (NAVSIM v1.1's pdm_scorer.py), shapely cross-checks of the geometry, and
invariants.

    python -m pytest -q tests/test_scorer.py
"""
import csv
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pdm import geometry, metrics  # noqa: E402
import scorer  # noqa: E402
from pdm import simulation  # noqa: E402
from golden import load_case, load_cases  # noqa: E402
from scorer import MetricCache  # noqa: E402

T8 = np.arange(1, 9) * 0.5                       # pose times 0.5..4.0 s
FIELDS = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
          "comfort", "driving_direction_compliance", "score")
GOLDEN_KEYS = dict(zip(("nc", "dac", "ep", "ttc", "c", "ddc", "score"), FIELDS))
CASES = load_cases()


# ------------------------------------------------------------------------------------------------ golden (NAVSIM)
def _check_rows(res, expected, names, atol_keys=("ep", "score")):
    """Discrete metrics exactly, ep and score within 1e-6."""
    for key, field in GOLDEN_KEYS.items():
        got, want = np.asarray(getattr(res, field)), np.asarray(expected[key])
        bad = np.abs(got - want) > 1e-6 if key in atol_keys else got != want
        assert not bad.any(), f"{key}: {[(names[i], got[i], want[i]) for i in np.flatnonzero(bad)]}"


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_golden_pairwise_rows(case):
    """Every pairwise row (= navsim.evaluate.pdm_score.pdm_score(reference, candidate))."""
    cache, cand = load_case(case)
    res = scorer.score(cache, cand, ep_mode="pairwise")
    rows = case["outputs"]["pairwise"]
    expected = {key: [r[key] for r in rows] for key in GOLDEN_KEYS}
    _check_rows(res, expected, case["inputs"]["candidate_names"])
    assert res.valid.all()
    np.testing.assert_allclose(res.progress_raw, [r["debug"]["progress_raw"] for r in rows], atol=1e-6)


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_golden_batch_with_reference_rows(case):
    """Reference + all candidates in one score_proposals call."""
    cache, cand = load_case(case)
    res = scorer.score(cache, cand, ep_mode="batch")
    _check_rows(res, case["outputs"]["batch_with_reference"], case["inputs"]["candidate_names"])


def test_golden_simulated_states():
    """The LQR + bicycle re-simulation reproduces NAVSIM's simulated rear-axle x, y, heading, vx (rounded 1e-6)."""
    worst = 0.0
    for case in CASES:
        cache, cand = load_case(case)
        sim = scorer.simulate(cache, cand)
        for i, row in enumerate(case["outputs"]["pairwise"]):
            want = np.asarray(row["debug"]["sim_xyhv"])
            d = sim[i][:, [0, 1, 2, 3]] - want
            d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
            worst = max(worst, np.abs(d).max())
    assert worst < 2e-6, worst


def test_load_case_roundtrip_local_frame_equals_global():
    """The scorer is frame-independent: the same golden scene moved into its local rear-axle frame scores the same."""
    case = next(c for c in CASES if c["name"] == "random_01")
    cache, cand = load_case(case)
    local = _to_local(cache)
    a, b = scorer.score(cache, cand), scorer.score(local, cand)
    for f in FIELDS[:2] + FIELDS[3:6]:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    np.testing.assert_allclose(a.score, b.score, atol=1e-9)


# ------------------------------------------------------------------------------------------------ scene builders
def _transform(cache, fn_xy, dh):
    """Copy of a cache with every x, y mapped by fn_xy and headings shifted by dh."""
    boxes = cache.obj_boxes.copy()
    boxes[..., :2] = fn_xy(boxes[..., :2])
    boxes[..., 2] = np.arctan2(np.sin(boxes[..., 2] + dh), np.cos(boxes[..., 2] + dh))
    c, s = math.cos(dh), math.sin(dh)
    vel = boxes[..., 5:7].copy()
    boxes[..., 5], boxes[..., 6] = c * vel[..., 0] - s * vel[..., 1], s * vel[..., 0] + c * vel[..., 1]
    ego = cache.ego.copy()
    ego[:2] = fn_xy(ego[None, :2])[0]
    ego[2] = np.arctan2(math.sin(ego[2] + dh), math.cos(ego[2] + dh))
    cl = cache.centerline.copy()
    cl[:, :2] = fn_xy(cl[:, :2])
    cl[:, 2] += dh
    return MetricCache(ego, cache.obj_tokens, cache.obj_types, boxes, cache.obj_present,
                       [fn_xy(p) for p in cache.drivable_polygons], cache.drivable_types,
                       [fn_xy(p) for p in cache.lane_polygons], cache.lane_ids, cache.route_lane_ids, cl,
                       cache.reference, drivable_holes=[[fn_xy(h) for h in hs] for hs in cache.drivable_holes],
                       lane_holes=[[fn_xy(h) for h in hs] for hs in cache.lane_holes])


def _rigid(theta, tx, ty):
    c, s = math.cos(theta), math.sin(theta)
    return lambda p: np.stack([c * p[..., 0] - s * p[..., 1] + tx, s * p[..., 0] + c * p[..., 1] + ty], -1)


def _to_local(cache):
    ex, ey, eh = cache.ego[:3]
    c, s = math.cos(-eh), math.sin(-eh)
    return _transform(cache, lambda p: np.stack([c * (p[..., 0] - ex) - s * (p[..., 1] - ey),
                                                 s * (p[..., 0] - ex) + c * (p[..., 1] - ey)], -1), -eh)


def rect(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)


def obj(token, typ, x, y, vx=0.0, length=4.8, width=2.0, y_of_t=None):
    """Object moving at constant vx along x (y constant or y_of_t(t)), present in all 11 keyframes."""
    t = np.arange(11) * 0.5
    kf = np.zeros((11, 7))
    kf[:, 0], kf[:, 1], kf[:, 3], kf[:, 4], kf[:, 5] = x + vx * t, y if y_of_t is None else y_of_t(t), length, width, vx
    return token, typ, kf


def road(lanes=((-1.75, 1.75), (1.75, 5.25)), objects=(), v0=10.0, shoulder=0.5, roadblock=None, route=None,
         reference=None, ego_extra=(0.0, 0.0, 0.0)):
    """Straight road along +x in the ego's local frame: one roadblock over all lanes (+ shoulder), lane polygons,
    the centerline along y=0, ego at the origin with speed v0."""
    lo, hi = min(l[0] for l in lanes) - shoulder, max(l[1] for l in lanes) + shoulder
    ids = [f"lane_{i}" for i in range(len(lanes))]
    objects = list(objects)
    boxes = np.array([o[2] for o in objects]).reshape(-1, 11, 7)
    cl = np.stack([np.arange(-60.0, 200.0), np.zeros(260), np.zeros(260)], 1)
    return MetricCache(np.array([0.0, 0.0, 0.0, v0, *ego_extra], np.float64),
                       [o[0] for o in objects], [o[1] for o in objects], boxes, np.ones(boxes.shape[:2], bool),
                       [rect(-60, 200, lo, hi) if roadblock is None else roadblock], ["ROADBLOCK"],
                       [rect(-60, 200, a, b) for a, b in lanes], ids, ids if route is None else route, cl,
                       reference)


def along(s, y=0.0):
    """Poses at 0.5..4.0 s for arc positions s (8,) along +x at lateral offset y (heading from the path)."""
    y = np.broadcast_to(np.asarray(y, np.float64), s.shape)
    xs, ys = np.concatenate([[0.0], s]), np.concatenate([[0.0], y])
    h = np.arctan2(np.diff(ys), np.maximum(np.diff(xs), 1e-9)) if np.ptp(y) else np.zeros(8)
    return np.stack([s, y, h], -1)


def const(v, y=0.0):
    return along(v * T8, y)


def braking(v0, decel):
    """Constant deceleration to a stop."""
    t = np.minimum(T8, v0 / decel)
    return along(v0 * t - 0.5 * decel * t * t)


def one(cache, traj, **kw):
    """Score a single candidate -> dict of floats."""
    res = scorer.score(cache, np.asarray(traj)[None], **kw)
    return {f: float(getattr(res, f)[0]) for f in FIELDS + ("progress_raw",)}


# ------------------------------------------------------------------------------------------------ hand-built rules
def test_free_road_constant_speed_all_ones():
    cache = road(reference=const(10.0))
    r = one(cache, const(10.0))
    assert all(r[f] == 1.0 for f in FIELDS), r


def test_braking_into_stopped_car_ahead_is_at_fault():
    """Stopped vehicle (STOPPED_TRACK, agent) -> NC 0, hence EP 0 and score 0 (PDMScorer
    ._calculate_no_at_fault_collision; _aggregate_scores masks EP with NC * DAC)."""
    cache = road(objects=[obj("stopped_car", "vehicle", 20.0, 0.0)], reference=const(10.0))
    r = one(cache, braking(10.0, 2.0))                     # stops at 25 m: too late
    assert (r["no_at_fault_collisions"], r["ego_progress"], r["score"]) == (0.0, 0.0, 0.0)


def test_rear_ended_in_one_lane_is_not_at_fault():
    """A follower 1 m/s faster hits the ego from behind: ACTIVE_REAR -> not at fault, and at 3 m/s the 0.9 s TTC
    projection never puts its centroid ahead of the rear axle, so TTC stays 1 (pdm_scorer_utils.get_collision_type,
    PDMScorer._calculate_ttc)."""
    follower = obj("follower", "vehicle", -1.127 - 2.4 - 1.0, 0.0, vx=4.0)
    cache = road(objects=[follower], v0=3.0, reference=const(3.0))
    r = one(cache, const(3.0))
    sim = scorer.simulate(cache, const(3.0)[None])[0]
    ego_rear_x = sim[-1, 0] - 1.127                         # they really overlap at the end
    assert follower[2][8, 0] + 2.4 > ego_rear_x + 1.0
    assert all(r[f] == 1.0 for f in FIELDS), r


def _alongside(y_end):
    """Vehicle alongside the ego (same speed, centre level with the ego centre), drifting from y=3.5 to y_end."""
    return obj("alongside", "vehicle", 1.461, 3.5, vx=8.0, y_of_t=lambda t: np.maximum(3.5 - 0.75 * t, y_end))


def test_lateral_contact_single_lane_not_at_fault_vs_straddling_at_fault():
    single = road(lanes=((-1.75, 1.75), (1.75, 5.25)), objects=[_alongside(2.0)], v0=8.0, reference=const(8.0))
    r = one(single, const(8.0))
    assert r["no_at_fault_collisions"] == 1.0                # lateral while the ego is in one lane: ignored
    # TTC looks from the *unshifted* rear axle at the neighbour's centroid 0.9 s later: same speed -> 8.7 m ahead,
    # about 15 deg off the heading -> "ahead" -> TTC 0 (PDMScorer._calculate_ttc), and score = (5 + 0 + 2) / 12
    assert r["time_to_collision_within_bound"] == 0.0 and r["score"] == pytest.approx(7 / 12)
    straddle = road(lanes=((-3.5, 0.0), (0.0, 3.5)), objects=[_alongside(2.0)], v0=8.0, reference=const(8.0))
    r = one(straddle, const(8.0))
    assert (r["no_at_fault_collisions"], r["time_to_collision_within_bound"], r["score"]) == (0.0, 0.0, 0.0)


def test_cone_hit_half_and_ep_halved():
    """Static object: at fault, NC 0.5; the raw progress is multiplied by NC before normalisation, so EP is about
    half of the (collision-free) reference's; TTC 0 (cone ahead)."""
    cone = obj("cone", "traffic_cone", 20.0, 1.2, length=0.5, width=0.5)
    cache = road(objects=[cone], v0=8.0, reference=const(8.0, y=-0.3))
    r = one(cache, const(8.0))
    ref = one(cache, const(8.0, y=-0.3))
    assert ref["no_at_fault_collisions"] == 1.0
    assert r["no_at_fault_collisions"] == 0.5 and r["time_to_collision_within_bound"] == 0.0
    assert r["ego_progress"] == pytest.approx(0.5 * r["progress_raw"] / ref["progress_raw"], abs=1e-12)
    assert 0.49 < r["ego_progress"] < 0.51
    assert r["score"] == pytest.approx(0.5 * (5 * r["ego_progress"] + 0 + 2 * r["comfort"]) / 12, abs=1e-12)


def test_one_corner_off_drivable_for_one_step():
    """A 0.3 m notch in the roadblock's left edge catches the front-left corner at exactly one step -> DAC 0."""
    notch = np.array([[-60, -2.25], [200, -2.25], [200, 2.25], [20.3, 2.25], [20.3, 1.0], [20.0, 1.0],
                      [20.0, 2.25], [-60, 2.25]])
    cache = road(lanes=((-1.75, 1.75),), roadblock=notch, reference=const(10.0))
    sim = scorer.simulate(cache, const(10.0)[None])
    corners, _, _, _ = metrics.ego_geometry(sim)
    out = ~shapely.contains_xy(shapely.Polygon(notch), corners[..., 0], corners[..., 1])
    assert out.sum() == 1                                   # independent check: one corner, one step (shapely)
    r = one(cache, const(10.0))
    assert (r["drivable_area_compliance"], r["ego_progress"], r["score"]) == (0.0, 0.0, 0.0)
    assert one(road(lanes=((-1.75, 1.75),), reference=const(10.0)), const(10.0))["drivable_area_compliance"] == 1.0


def test_object_inside_ttc_projection_but_never_touched():
    """Braking to 0.5 m behind a stopped car: a 0.9 s projection of the box reaches it (TTC 0), the box itself
    never does (NC 1). Both facts are checked independently with shapely on the simulated boxes."""
    plan = braking(10.0, 2.5)                               # the LQR lags: still 1.2 m/s at t = 4 s
    free = road(reference=plan)
    sim = scorer.simulate(free, plan[None])
    corners, _, cos, sin = metrics.ego_geometry(sim)
    stop_front = corners[0, -1, 0, 0]
    car = obj("stopped_car", "vehicle", stop_front + 0.5 + 2.4, 0.0)
    car_poly = shapely.Polygon(rect(stop_front + 0.5, stop_front + 5.3, -1.0, 1.0))
    assert shapely.distance(shapely.polygons(corners[0]), car_poly).min() > 0.4        # never touched
    shift = (sim[0, :, 3] * 0.9)[:, None] * np.stack([cos[0], sin[0]], -1)
    assert shapely.intersects(shapely.polygons(corners[0] + shift[:, None]), car_poly).any()  # projection does
    r = one(road(objects=[car], reference=plan), plan)
    assert r["no_at_fault_collisions"] == 1.0 and r["time_to_collision_within_bound"] == 0.0
    assert r["score"] == pytest.approx((5 * 1.0 + 0 + 2 * r["comfort"]) / 12)


def test_standing_still():
    """Ego at rest: TTC steps skipped (< 5e-3 m/s), a pedestrian walking through the box is a STOPPED_EGO contact
    (not at fault), all progress < 5 m -> EP 1."""
    ped = obj("ped", "pedestrian", 1.5, -4.0, length=0.6, width=0.6, y_of_t=lambda t: -4.0 + 1.6 * t)
    ped[2][:, 6] = 1.6
    cache = road(objects=[ped], v0=0.0, reference=np.zeros((8, 3)))
    r = one(cache, np.zeros((8, 3)))
    assert all(r[f] == 1.0 for f in FIELDS), r


def test_reference_that_collides_gives_agent_ep_one():
    """The reference's raw progress is multiplied by its own NC*DAC = 0, so the agent normalises by itself."""
    cache = road(objects=[obj("stopped_car", "vehicle", 40.0, 0.0)], reference=const(10.0))
    assert one(cache, const(10.0))["no_at_fault_collisions"] == 0.0         # the reference collides
    r = one(cache, braking(10.0, 2.5))
    assert r["progress_raw"] > 5.0 and r["ego_progress"] == 1.0 and r["no_at_fault_collisions"] == 1.0


def test_harsh_braking_and_jerky_swerve_fail_comfort():
    cache = road(v0=15.0, reference=const(15.0))
    assert one(cache, const(15.0))["comfort"] == 1.0
    assert one(cache, braking(15.0, 7.5))["comfort"] == 0.0                # -7.5 m/s^2 < -4.05
    swerve = along(10.0 * T8, np.array([2.0, 0.0, -2.0, 0.0, 2.0, 0.0, -2.0, 0.0]))     # +-2 m zig-zag at 10 m/s
    wide = road(lanes=((-6, 6),), v0=10.0, reference=const(10.0))
    assert one(wide, swerve)["comfort"] == 0.0
    sim = scorer.simulate(wide, swerve[None])[0]
    assert np.abs(sim[:, 5]).max() < 2.0                                   # not the longitudinal checks: yaw


def test_heading_wrap_across_pi():
    """The same scene rotated so that the ego heading and the plans cross +-pi, at large global offsets, scores the
    same (discrete metrics exactly)."""
    objects = [obj("lead", "vehicle", 30.0, 0.0, vx=6.0), obj("side", "vehicle", 5.0, 3.5, vx=9.0),
               obj("cone", "traffic_cone", 40.0, -1.6, length=0.5, width=0.5)]
    local = road(objects=objects, reference=const(9.0))
    s = 10.0 * T8
    cands = np.stack([const(10.0), const(6.0), braking(10.0, 3.0), along(s, 3.5 * (1 - np.cos(np.pi * T8 / 4)) / 2),
                      np.stack([50 * np.sin(s / 50), 50 * (1 - np.cos(s / 50)), s / 50], -1)])
    glob = _transform(local, _rigid(math.pi - 0.01, 664123.0, 3998765.0), math.pi - 0.01)
    a, b = scorer.score(local, cands), scorer.score(glob, cands)
    assert np.ptp(b.score) > 0                                               # a non-trivial mix of outcomes
    for f in FIELDS[:2] + FIELDS[3:6]:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    np.testing.assert_allclose(a.ego_progress, b.ego_progress, atol=1e-6)
    sim = scorer.simulate(glob, cands)
    assert np.all((sim[..., 2] >= -np.pi) & (sim[..., 2] < np.pi))
    assert (np.abs(np.diff(sim[4, :, 2])) > np.pi).any()                     # the curve really wraps


def test_human_row_formula():
    """Per-scene formula only: NC 1, DAC 1, EP 0.875, TTC 1, C 0.999 -> 94.8 (the paper's Human row), plus the EP
    threshold: a best progress of <= 5 m gives EP 1 (PDMScorer._aggregate_scores)."""
    met = {"nc": np.array([1.0]), "dac": np.array([1.0]), "progress": np.array([0.875 * 6.0]),
           "ttc": np.array([1.0]), "c": np.array([0.999]), "ddc": np.array([1.0])}
    ep, total = scorer._aggregate(met, np.array([6.0]))                 # normaliser 6 m > 5 m: EP = raw / max
    assert ep[0] == pytest.approx(0.875) and round(100 * total[0], 1) == 94.8
    assert total[0] == pytest.approx((5 * 0.875 + 5 * 1 + 2 * 0.999) / 12)
    ep, total = scorer._aggregate(met, np.array([5.0]))                 # exactly 5 m is not > 5 m: EP = 1
    assert ep[0] == 1.0 and total[0] == pytest.approx((5 + 5 + 2 * 0.999) / 12)


def test_dataset_average_over_valid_rows(tmp_path):
    """NAVSIM's CSV: per-scene rows then an `average` row = column means over valid rows (NaN rows excluded)."""
    cache = road(reference=const(10.0))
    cands = [const(10.0), np.full((8, 3), np.nan), braking(10.0, 2.0)]
    res = scorer.score(cache, cands)
    assert list(res.valid) == [True, False, True]
    path = tmp_path / "scores.csv"
    avg = scorer.write_csv(path, ["a", "b", "c"], res)
    rows = list(csv.reader(open(path)))
    assert rows[0] == ["", "token", "valid", *FIELDS]
    assert rows[2][1:3] == ["b", "False"] and rows[2][3:] == [""] * 7
    assert rows[-1][1:3] == ["average", "False"]
    want = (res.score[0] + res.score[2]) / 2
    assert float(rows[-1][-1]) == pytest.approx(want) and avg == pytest.approx(want)
    assert float(rows[-1][5]) == pytest.approx((res.ego_progress[0] + res.ego_progress[2]) / 2)


# ------------------------------------------------------------------------------------------------ geometry vs shapely
def _box_coords(c, h, hl, hw):
    u, v = np.stack([np.cos(h), np.sin(h)], -1), np.stack([-np.sin(h), np.cos(h)], -1)
    pts = [c + a * hl[:, None] * u + b * hw[:, None] * v for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return np.stack(pts, 1)


def test_box_box_intersection_matches_shapely():
    rng = np.random.default_rng(0)
    n = 20000
    ca, cb = rng.uniform(-4, 4, (n, 2)), rng.uniform(-4, 4, (n, 2))
    ha, hb = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    la, wa, lb, wb = (rng.uniform(0.05, 3.0, n) for _ in range(4))
    got = geometry.boxes_overlap(cb - ca, np.cos(ha), np.sin(ha), la, wa, np.cos(hb), np.sin(hb), lb, wb)
    pa, pb = shapely.polygons(_box_coords(ca, ha, la, wa)), shapely.polygons(_box_coords(cb, hb, lb, wb))
    want = shapely.intersects(pa, pb)
    boundary = np.where(want, shapely.area(shapely.intersection(pa, pb)) < 1e-9, shapely.distance(pa, pb) < 1e-9)
    assert 0.2 < want.mean() < 0.8 and boundary.sum() < 10
    assert np.count_nonzero((got != want) & ~boundary) == 0
    # the front-edge segment test (zero-length box) against shapely LineString.intersects
    coords = _box_coords(ca, ha, la, wa)
    fl, fr = coords[:, 0], coords[:, 3]
    mid = (fl + fr) / 2
    got = geometry.boxes_overlap(cb - mid, np.cos(ha), np.sin(ha), 0.0, wa, np.cos(hb), np.sin(hb), lb, wb)
    seg = shapely.linestrings(np.stack([fl, fr], 1))
    want = shapely.intersects(seg, pb)
    near = np.where(want, shapely.length(shapely.intersection(seg, pb)) < 1e-9, shapely.distance(seg, pb) < 1e-9)
    assert 0.1 < want.mean() < 0.9 and np.count_nonzero((got != want) & ~near) == 0


def _star(rng, center, r_min, r_max, n):
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(r_min, r_max, n)
    return center + np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)


def test_point_in_polygon_matches_shapely_with_holes():
    rng = np.random.default_rng(1)
    disagreements, total = 0, 0
    for i in range(60):
        c = rng.uniform(-50, 50, 2)
        ext = _star(rng, c, 3.0, 10.0, rng.integers(3, 40))
        holes = [_star(rng, c, 0.5, 2.5, rng.integers(3, 8))] if i % 2 else []
        poly = shapely.Polygon(ext, holes)
        if not poly.is_valid:
            continue
        edges = geometry.ring_edges([ext] + holes)
        pts = c + rng.uniform(-11, 11, (400, 2))
        pts[:20] = ext[rng.integers(0, len(ext), 20)]                      # exactly on vertices -> outside
        want = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
        got_direct = geometry.crossing_inside(pts[:, 0], pts[:, 1], edges)
        gridded = geometry.Polygon([ext] + holes)
        gridded._build_grid()                                   # (built lazily for >= 256 points otherwise)
        got_bucketed = geometry.Points(pts).inside(gridded)     # grid + the exact test near edges
        near = shapely.distance(poly.boundary, shapely.points(pts)) < 1e-9
        assert not got_direct[:20].any()
        disagreements += np.count_nonzero(((got_direct != want) | (got_bucketed != want)) & ~near)
        total += len(pts)
    assert total >= 10000 and disagreements == 0


def test_points_on_axis_aligned_edges_are_outside():
    edges = geometry.ring_edges([rect(0, 10, 0, 5)])
    px = np.array([0.0, 10.0, 5.0, 5.0, 5.0, 1e-12])
    py = np.array([2.0, 2.0, 0.0, 5.0, 2.5, 2.5])
    np.testing.assert_array_equal(geometry.crossing_inside(px, py, edges), [False, False, False, False, True, True])



def test_ego_geometry_fields_take_effect():
    """MetricCache's ego car. Default = nuPlan's Pacifica (get_pacifica_parameters: width 2 * 1.1485, front 4.049
    and rear 1.127 m from the rear axle, wheel base 3.089), so NAVSIM's scores stay as they are. A smaller car (the
    Renault Zoe of the nuScenes logs: 4.084 x 1.730 m, centre 1.385 m ahead, wheel base 2.588) clears a cone beside
    its path, a cone just ahead of where it stops and a narrow road that the Pacifica touches or leaves."""
    c = road()
    assert (c.ego_length, c.ego_width, c.ego_rear_axle_to_center, c.ego_wheel_base) == (4.049 + 1.127, 2 * 1.1485,
                                                                                      (4.049 + 1.127) / 2 - 1.127, 3.089)
    zoe = dict(ego_length=4.084, ego_width=1.730, ego_rear_axle_to_center=1.385, ego_wheel_base=2.588)
    small = lambda cache: dataclasses.replace(cache, **zoe)
    side = obj("cone", "traffic_cone", 20.0, 1.1485 + 0.25 - 0.1, length=0.5, width=0.5)   # 0.1 m into the Pacifica
    cache = road(objects=[side], reference=const(10.0))
    assert one(cache, const(10.0))["no_at_fault_collisions"] == 0.5
    assert one(small(cache), const(10.0))["no_at_fault_collisions"] == 1.0           # 0.865 m half width: 0.185 m gap
    plan = braking(10.0, 2.5)                                                       # straight: the same simulation
    stop = scorer.simulate(road(reference=plan), plan[None])[0, -1, 0]
    ahead = obj("cone", "traffic_cone", stop + 3.8 + 0.25, 0.0, length=0.5, width=0.5)   # front 4.049 vs 3.427 m
    cache = road(objects=[ahead], reference=plan)
    assert one(cache, plan)["no_at_fault_collisions"] == 0.5 and one(small(cache), plan)["no_at_fault_collisions"] == 1
    narrow = road(lanes=((-1.0, 1.0),), shoulder=0.0, reference=const(10.0))          # 2.0 m wide roadblock
    assert one(narrow, const(10.0))["drivable_area_compliance"] == 0.0
    assert one(small(narrow), const(10.0))["drivable_area_compliance"] == 1.0
    # wheel base: the bicycle model's yaw rate is v tan(delta) / L with the cache's L (batch_kinematic_bicycle.py), on
    # a 30 m arc
    s = 6.0 * T8
    arc = np.stack([30 * np.sin(s / 30), 30 * (1 - np.cos(s / 30)), s / 30], -1)[None]
    for cache, L in ((road(v0=6.0), 3.089), (small(road(v0=6.0)), 2.588)):
        sim = scorer.simulate(cache, arc)[0, 1:]
        np.testing.assert_allclose(sim[:, 9], sim[:, 3] * np.tan(sim[:, 7]) / L, rtol=1e-12)
        assert np.abs(sim[:, 7]).max() > 0.05                                         # it does steer


# ------------------------------------------------------------------------------------------------ simulation
def test_lqr_tracking_accuracy():
    """Constant speed on a straight line is tracked exactly. NAVSIM's LQR (1 s look-ahead on velocity, steering
    starting at 0, low-pass command delays) lags on smooth manoeuvres: a 1 m lane change over 4 s, a R = 400 m arc
    and a 0.2 m/s^2 speed-up from a consistent initial state are tracked within 0.2 m (measured 0.10-0.17 m; the
    golden test above checks the same simulation against NAVSIM to 1e-6 m)."""
    s = 10.0 * T8
    trajs = np.stack([const(10.0), along(s, 0.5 * (1 - np.cos(np.pi * T8 / 4))),
                      np.stack([400 * np.sin(s / 400), 400 * (1 - np.cos(s / 400)), s / 400], -1),
                      along(s + 0.1 * T8 ** 2)])
    cache = road(v0=10.0, ego_extra=(0.0, 0.2, 0.0))
    sim = scorer.simulate(cache, trajs[:3])
    sim = np.concatenate([scorer.simulate(road(v0=10.0), trajs[:3]), scorer.simulate(cache, trajs[3:])])
    ref = simulation.interpolate_poses(cache.ego, trajs)
    err = np.hypot(sim[..., 0] - ref[..., 0], sim[..., 1] - ref[..., 1]).max(axis=1)
    assert err[0] < 1e-9 and np.all(err[1:] < 0.2), err
    assert np.abs(sim[0, :, 3] - 10.0).max() < 1e-9


def test_simulation_quirks_lateral_acceleration_zero_after_t0():
    """a_y (and v_y) are the logged values at t=0 only; the bicycle model sets them to 0 afterwards
    (batch_kinematic_bicycle.py)."""
    cache = road(v0=10.0, ego_extra=(0.3, 0.5, 1.2))                # vy, ax, ay logged
    sim = scorer.simulate(cache, np.stack([const(10.0), braking(10.0, 2.0)]))
    assert np.all(sim[:, 0, [4, 5, 6]] == [0.3, 0.5, 1.2])
    assert np.all(sim[:, 1:, 6] == 0.0) and np.all(sim[:, 1:, 4] == 0.0)
    assert np.all(sim[:, 0, 7:] == 0.0)                              # steering, rates start at 0


# ------------------------------------------------------------------------------------------------ robustness
def test_nan_trajectory_in_batch_of_256():
    case = next(c for c in CASES if c["name"] == "random_01")
    cache, cand = load_case(case)
    rng = np.random.default_rng(0)
    cands = cand[rng.integers(0, len(cand), 256)] + rng.normal(0, 0.3, (256, 8, 3)) * [1, 1, 0.02]
    base = scorer.score(cache, cands)
    bad = cands.copy()
    bad[17, 3, 1] = np.nan
    res = scorer.score(cache, bad)
    assert res.valid.sum() == 255 and not res.valid[17]
    assert all(np.isnan(getattr(res, f)[17]) for f in FIELDS)
    keep = np.arange(256) != 17
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(res, f)[keep], getattr(base, f)[keep])
    # batch mode: the invalid row does not enter the normaliser -> identical to scoring the 255 alone
    np.testing.assert_array_equal(scorer.score(cache, bad, ep_mode="batch").score[keep],
                                  scorer.score(cache, cands[keep], ep_mode="batch").score)
    # wrong shapes and infinities in a list are invalid rows too
    res = scorer.score(cache, [cands[0], np.zeros((7, 3)), np.full((8, 3), np.inf), cands[1]])
    assert list(res.valid) == [True, False, False, True]
    assert res.score[0] == base.score[0] and res.score[3] == base.score[1]
    # a coordinate too large to square (>= 1e154) invalidates its own row only
    huge = cands[:3].copy()
    huge[1, 3, 0] = 1e154
    res = scorer.score(cache, huge)
    assert list(res.valid) == [True, False, True]
    assert res.score[0] == base.score[0] and res.score[2] == base.score[2]
    # a lone (8, 3) trajectory is not 8 candidates: a clear error, and [None] scores it
    with pytest.raises(ValueError, match=r"pass trajectory\[None\]"):
        scorer.score(cache, cands[0])
    assert scorer.score(cache, cands[0][None]).score[0] == base.score[0]


@pytest.mark.parametrize("field,value", [
    ("obj_boxes", np.zeros((1, 10, 7))), ("obj_types", ["vehicle", "spaceship"]), ("ego", np.array([0, 0, np.nan, 1, 0, 0, 0.0])),
    ("centerline", np.zeros((5, 2))), ("drivable_types", ["ROADBLOCK", "PARKING"]), ("reference", np.zeros((7, 3))),
    ("obj_present", np.ones((2, 12), bool)), ("lane_ids", ["a"]), ("ego_width", 0.0), ("ego_wheel_base", np.nan)])
def test_malformed_cache_raises_value_error_naming_field(field, value):
    cache = road(objects=[obj("a", "vehicle", 20, 0), obj("b", "pedestrian", 30, 4)], reference=const(10.0))
    cache.drivable_polygons = cache.drivable_polygons * 2
    cache.drivable_types = ["ROADBLOCK", "INTERSECTION"]
    cache.validate()
    setattr(cache, field, value)
    with pytest.raises(ValueError, match=field):
        cache.validate()
    with pytest.raises(ValueError, match=field):
        scorer.score(cache, const(10.0)[None])


def test_ep_mode_batch_normalises_by_best_candidate():
    cache = road(reference=const(8.0))
    cands = np.stack([const(8.0), const(12.0)])
    pair, batch = scorer.score(cache, cands), scorer.score(cache, cands, ep_mode="batch")
    assert pair.ego_progress[1] == 1.0 and pair.ego_progress[0] == pytest.approx(1.0, abs=1e-9)
    assert batch.ego_progress[1] == 1.0
    assert batch.ego_progress[0] == pytest.approx(pair.progress_raw[0] / pair.progress_raw[1])
    with pytest.raises(ValueError):
        scorer.score(cache, cands, ep_mode="nope")


# ------------------------------------------------------------------------------------------------ PDM-Closed
def test_pdm_closed_free_road_and_stopped_car():
    free = road(v0=10.0)
    ref = scorer.pdm_closed(free)
    assert ref.shape == (8, 3) and np.all(np.isfinite(ref))
    r = one(free, ref)
    assert r["no_at_fault_collisions"] == r["drivable_area_compliance"] == 1.0 and r["progress_raw"] > 35.0
    blocked = road(objects=[obj("stopped_car", "vehicle", 30.0, 0.0)], v0=10.0)
    ref = scorer.pdm_closed(blocked)
    r = one(blocked, ref)
    assert r["no_at_fault_collisions"] == 1.0 and r["progress_raw"] < 25.0
    # with no reference in the cache, score() uses PDM-Closed (memoised)
    assert blocked.reference is None
    assert one(blocked, const(10.0))["no_at_fault_collisions"] == 0.0


def test_pdm_closed_stops_at_red_light():
    cache = road(v0=8.0)
    cache.red_light_polygons = [rect(25.0, 26.0, -1.75, 1.75)]
    ref = scorer.pdm_closed(cache)
    sim = scorer.simulate(cache, ref[None])[0]
    assert sim[-1, 0] + 4.049 < 25.5


def test_polygon_grid_matches_shapely_in_global_coordinates():
    """_Polygon's grid (cells known inside / outside, the exact test near edges) on long, thin, rotated and curved
    polygons at large global offsets (NAVSIM's frame): strict containment equals shapely contains on 60,000 points,
    including points exactly on vertices."""
    rng = np.random.default_rng(7)
    total = disagree = 0
    for i in range(12):
        theta, length, width = rng.uniform(-np.pi, np.pi), rng.uniform(20, 200), rng.uniform(2.5, 8.0)
        s = np.linspace(0, length, 60)
        bend = rng.uniform(-0.01, 0.01) * s ** 1.5 if i % 2 else 0.0 * s
        centre = np.stack([s, bend], -1)
        left, right = centre + [0, width / 2], centre - [0, width / 2]
        ring = np.concatenate([right, left[::-1]])
        c, sn = math.cos(theta), math.sin(theta)
        ring = ring @ np.array([[c, sn], [-sn, c]]) + [664123.0 + 100 * i, 3998765.0]
        poly = shapely.Polygon(ring)
        pts = ring[rng.integers(0, len(ring), 5000)] + rng.normal(0, width / 3, (5000, 2))
        pts[:50] = ring[rng.integers(0, len(ring), 50)]
        got = geometry.Points(pts).inside(geometry.Polygon([ring]))
        want = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
        near = shapely.distance(poly.boundary, shapely.points(pts)) < 1e-7
        assert not got[:50].any() and 0.2 < want.mean() < 0.8
        disagree += np.count_nonzero((got != want) & ~near)
        total += len(pts)
    assert total == 60000 and disagree == 0


def test_centerline_projection_matches_shapely():
    """progress_raw's projection (_Polyline.project: segments hashed into cells, the full scan for points far from
    the line) equals shapely LineString.project on points near and far (up to 60 m) from curved polylines with
    uneven and zero-length segments; on a tie (a point equidistant from two segments) the first one wins."""
    rng = np.random.default_rng(8)
    worst = 0.0
    for i in range(8):
        s = np.cumsum(rng.uniform(0.0 if i % 2 else 0.5, 2.0, 150))
        offset = np.array([664123.0, 3998765.0]) if i % 3 == 0 else np.zeros(2)
        pts = np.stack([s, 15 * np.sin(s / (15 + 5 * i))], -1) + offset
        line = shapely.LineString(pts)
        spread = 1 + 20 * (rng.random((3000, 1)) < 0.1)                       # 10 % of the points far away
        q = pts[rng.integers(0, len(pts), 3000)] + rng.normal(0, 1.0, (3000, 2)) * spread
        got = geometry.Polyline(pts, 0.5).project(q)
        want = shapely.line_locate_point(line, shapely.points(q))
        worst = max(worst, np.abs(got - want).max())
    assert worst < 1e-6, worst
    # a point on the bisector of a right angle: both legs are 1 m away; the first segment is taken
    corner = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    assert geometry.Polyline(corner, 0.5).project(np.array([[9.0, 1.0]]))[0] == 9.0
    assert shapely.line_locate_point(shapely.LineString(corner), shapely.Point(9.0, 1.0)) == 9.0


def test_a_cache_pickled_before_new_fields_gets_their_defaults():
    """Caches written by an earlier version (without e.g. the v2 light fields) unpickle with the fields' defaults and
    score as before."""
    import pickle
    cache = load_case(load_cases()[0])[0]
    state = cache.__getstate__()
    for name in ("light_lane_ids", "light_polygons", "light_red", "past_ego_states", "ego_wheel_base"):
        state.pop(name)
    old = object.__new__(scorer.MetricCache)
    old.__setstate__(state)
    again = pickle.loads(pickle.dumps(old))
    assert again.light_polygons == [] and again.past_ego_states is None and again.ego_wheel_base == scorer.WHEEL_BASE
    traj = np.zeros((1, 8, 3))
    assert np.array_equal(scorer.score(again, traj).score, scorer.score(cache, traj).score, equal_nan=True)
