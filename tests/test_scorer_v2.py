"""Tests of scorer.py's NAVSIM v2 EPDMS (score(..., version="v2")) against independent truth: NAVSIM v2's own scorer
(33 golden scenes, tests/fixtures/epdms_golden_cases.json), one hand-built scene per v2 rule with the expected values
derived from the rule, scipy's savgol_filter for the comfort operators, and shapely for the new geometry.

    python -m pytest -q tests/test_scorer_v2.py
"""
import csv
import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
from scipy.signal import savgol_filter

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pdm import comfort  # noqa: E402
from pdm import geometry, metrics  # noqa: E402
import scorer  # noqa: E402
from pdm import simulation  # noqa: E402
from golden import load_case_v2, load_cases_v2  # noqa: E402
from test_scorer import T8, along, braking, const, obj, rect, road  # noqa: E402

CASES = load_cases_v2()
KEYS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")                  # the golden file's sub-score names
FIELD = dict(zip(KEYS + ("ec",), scorer.METRIC_FIELDS_V2))
CONTINUOUS = ("ep",)


@pytest.fixture(scope="module")
def golden():
    """Every case scored once: {name: (case, cache, candidates, kwargs, EPDMResults)}."""
    out = {}
    for case in CASES:
        cache, cand, kw = load_case_v2(case)
        out[case["name"]] = (case, cache, cand, kw, scorer.score(cache, cand, version="v2", **kw))
    return out


def v2(cache, trajs, **kw):
    return scorer.score(cache, np.asarray(trajs, np.float64).reshape(-1, 8, 3), version="v2", **kw)


# ------------------------------------------------------------------------------------------------ golden (NAVSIM v2)
def _compare(got, want, key, where):
    """Discrete sub-scores exactly, continuous ones within 1e-6; returns the absolute difference."""
    diff = abs(got - want)
    assert (diff <= 1e-6) if key in CONTINUOUS else got == want, f"{where} {key}: got {got}, NAVSIM {want}"
    return diff


@pytest.mark.parametrize("name", [c["name"] for c in CASES])
def test_golden_pairwise_rows(golden, name):
    """Every pairwise row: the raw (unfiltered) and the human-filtered sub-scores, EC, the product, the scorer's own
    pdm_score and the final EPDMS with and without the filter, as NAVSIM v2's pdm_score + compute_final_scores."""
    case, _, _, kw, res = golden[name]
    rows, names = case["outputs"]["pairwise"], case["inputs"]["candidate_names"]
    assert res.valid.all() and len(rows) == len(res.score)
    for i, row in enumerate(rows):
        where = f"{name}/{names[i]}"
        for key in KEYS:
            _compare(getattr(res.unfiltered, FIELD[key])[i], row[key], key, where + " raw")
            _compare(getattr(res, FIELD[key])[i], row["filtered"][key], key, where + " filtered")
        _compare(res.multiplicative_metrics_prod[i], row["filtered"]["multiplicative"], "prod", where)
        ec = res.two_frame_extended_comfort[i]
        assert (np.isnan(ec) and row["ec"] is None) if kw["previous"] is None else ec == row["ec"], where
        for key, got, want in (("epdms", res.score[i], row["epdms"]), ("pdm_score", res.pdm_score[i], row["pdm_score"]),
                               ("epdms_unfiltered", res.unfiltered.score[i], row["epdms_unfiltered"]),
                               ("progress_raw", res.progress_raw[i], row["debug"]["progress_raw"])):
            assert abs(got - want) <= 1e-6, f"{where} {key}: got {got}, NAVSIM {want}"


def test_golden_totals_and_max_differences(golden):
    """All 335 rows of the 33 scenes; the max differences of the continuous values stay far below 1e-6; the human
    filter changes something in 38 rows and every raw / filtered value class of the coverage table in ../shared/spec/epdms_golden/README.md occurs."""
    n_rows, n_changed, worst = 0, 0, 0.0
    for case, _, _, _, res in golden.values():
        for i, row in enumerate(case["outputs"]["pairwise"]):
            n_rows += 1
            n_changed += any(row[k] != row["filtered"][k] for k in KEYS)
            worst = max(worst, abs(res.ego_progress[i] - row["filtered"]["ep"]), abs(res.score[i] - row["epdms"]),
                        abs(res.unfiltered.score[i] - row["epdms_unfiltered"]),
                        abs(res.pdm_score[i] - row["pdm_score"]))
    assert (len(golden), n_rows, n_changed) == (33, 335, 38)
    assert worst < 1e-12, worst


def test_golden_human_rows(golden):
    """The human plan scored alone (outputs.human): every sub-score; EP and HC are always 1."""
    n = 0
    for name, (case, _, _, kw, res) in golden.items():
        want = case["outputs"]["human"]
        if want is None:
            assert kw["human"] is None and res.human is None
            continue
        n += 1
        assert res.human == {k: want[k] for k in KEYS}, name
        assert res.human["ep"] == res.human["hc"] == 1.0
    assert n == 32                                         # every scene but the synthetic one


def test_golden_batch_with_reference(golden):
    """Reference + all K candidates in one scoring call (raw values, no filter, no EC), EP over the whole batch."""
    for name, (case, cache, cand, _, _) in golden.items():
        res = scorer.score(cache, cand, ep_mode="batch", version="v2")
        want = case["outputs"]["batch_with_reference"]
        for key in KEYS:
            for i, (got, w) in enumerate(zip(getattr(res, FIELD[key]), want[key])):
                _compare(got, w, key, f"{name}/{i} batch")
        np.testing.assert_allclose(res.pdm_score, want["pdm_score"], atol=1e-6, rtol=0)
        np.testing.assert_allclose(res.score, want["pdm_score"], atol=1e-6, rtol=0)      # no EC: score = pdm_score
        np.testing.assert_allclose(res.progress_raw, want["progress_raw"], atol=1e-6, rtol=0)
        ref = scorer._reference_metrics(cache, metrics.prepare(cache, "v2"))
        for key in ("nc", "dac", "ddc", "tlc", "ttc", "lk"):
            assert ref[key][0] == want["reference"][key], (name, key)
        assert abs(ref["progress"][0] - want["reference"]["progress_raw"]) < 1e-6


def test_golden_debug_history_checks_and_ec_rms(golden):
    """The six history-comfort checks one by one, and the four EC RMS values (within 1e-6)."""
    worst = 0.0
    for name, (case, cache, cand, kw, res) in golden.items():
        sc = metrics.prepare(cache, "v2")
        states = scorer.simulate(cache, cand)
        checks = comfort.history_comfort(sc.history, states, cache.ego_rear_axle_to_center, checks=True)
        prev = None if kw["previous"] is None else simulation.simulate(kw["previous"][0], kw["previous"][1],
                                                                             cache.ego_wheel_base)
        rms = None if prev is None else comfort.two_frame_extended_comfort(states, prev)[1]
        for i, row in enumerate(case["outputs"]["pairwise"]):
            want = row["debug"]["hc_checks"]
            assert dict(zip(comfort.COMFORT_CHECKS, checks[i].tolist())) == want, (name, i)
            if row["debug"]["ec_rms"] is None:
                assert prev is None
                continue
            got = dict(zip(("acceleration", "jerk", "yaw_rate", "yaw_accel"), rms[:, i]))
            worst = max(worst, max(abs(got[k] - v) for k, v in row["debug"]["ec_rms"].items()))
    assert worst < 1e-6, worst


def test_golden_simulated_states_current_and_previous_frame(golden):
    """Each case's first row keeps NAVSIM's simulated states (rounded 1e-6) of the plan and of its previous-frame
    plan, simulated from the previous frame's ego state."""
    worst = 0.0
    for name, (case, cache, cand, kw, _) in golden.items():
        row = case["outputs"]["pairwise"][0]["debug"]
        sims = [(scorer.simulate(cache, cand[:1])[0], row["sim_xyhv"])]
        if kw["previous"] is not None:
            ego, plans = kw["previous"]
            sims.append((simulation.simulate(ego, plans[:1], cache.ego_wheel_base)[0], row["prev_sim_xyhv"]))
        for sim, want in sims:
            d = sim[:, :4] - np.asarray(want)
            d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
            worst = max(worst, np.abs(d).max())
    assert worst < 2e-6, worst


def test_golden_human_filter_off_gives_raw_values(golden):
    """human_filter=False (or no human) returns the raw values as the main result."""
    case, cache, cand, kw, res = golden["human_filter_dac"]
    off = scorer.score(cache, cand, version="v2", human_filter=False, **kw)
    for f in scorer.METRIC_FIELDS_V2 + ("score", "pdm_score"):
        np.testing.assert_array_equal(getattr(off, f), getattr(res.unfiltered, f), err_msg=f)
    assert off.human == res.human and off.unfiltered is not None
    assert not np.array_equal(res.drivable_area_compliance, off.drivable_area_compliance)   # the filter acts here


# ------------------------------------------------------------------------------------------------ hand-built scenes
def connector_road(red=(True,) * 11, lc=(30.0, 40.0), on_route=True, v0=10.0, past=None):
    """Straight two-lane road: the ego lane is cut into lane_in (x < lc[0]), the connector lc_0 (lc[0]..lc[1]) and
    lane_out; lane_onc is the oncoming lane (off route). One traffic light on lc_0 with the given keyframe states."""
    x0, x1 = lc
    lanes = [rect(-60, x0, -1.75, 1.75), rect(x0, x1, -1.75, 1.75), rect(x1, 200, -1.75, 1.75),
             rect(-60, 200, 1.75, 5.25)]
    ids = ["lane_in", "lc_0", "lane_out", "lane_onc"]
    cache = road(v0=v0, reference=const(v0))
    cache.lane_polygons, cache.lane_ids = lanes, ids
    cache.route_lane_ids = ids[:3] if on_route else [ids[0], ids[2]]
    cache.light_lane_ids, cache.light_polygons = ["lc_0"], [lanes[1]]
    cache.light_red = np.array([red], bool)
    cache.past_ego_states = past
    return cache.validate()


def _box_polygons(states, cache):
    corners, _, _, _ = metrics.ego_geometry(states, cache.ego_length / 2, cache.ego_width / 2,
                                            cache.ego_rear_axle_to_center)
    return shapely.polygons(corners)


def test_red_light_stop_before_run_and_inside_at_t0():
    """TLC: stopping short of a red connector keeps 1, running it gives 0 (and the whole EPDMS 0), an ego already
    inside the connector at t = 0 gets 0 even when it stands still; green, or red on an off-route connector, gives
    1. Cross-checked with shapely: the ego box intersects the connector at a red frame."""
    stop, run = braking(8.0, 2.5), const(8.0)                  # stop at 12.8 m (front ~18 m) / pass 30 m at ~3.2 s
    cache = connector_road(v0=8.0)
    res = v2(cache, [stop, run])
    assert list(res.traffic_light_compliance) == [1.0, 0.0]
    assert res.score[1] == 0.0 and res.score[0] > 0.5
    poly = shapely.Polygon(cache.light_polygons[0])
    boxes = _box_polygons(scorer.simulate(cache, np.stack([stop, run])), cache)
    assert not shapely.intersects(boxes[0], poly).any() and shapely.intersects(boxes[1], poly).any()
    # only the frames of red keyframes count: red until 2.5 s (keyframes 0..4 -> frames 0..24), green afterwards
    first_touch = int(np.argmax(shapely.intersects(boxes[1], poly)))
    assert first_touch > 25
    assert v2(connector_road(v0=8.0, red=[k <= 4 for k in range(11)]), run).traffic_light_compliance[0] == 1.0
    assert v2(connector_road(v0=8.0, red=[k >= 5 for k in range(11)]), run).traffic_light_compliance[0] == 0.0
    assert v2(connector_road(v0=8.0, red=(False,) * 11), run).traffic_light_compliance[0] == 1.0
    assert v2(connector_road(v0=8.0, on_route=False), run).traffic_light_compliance[0] == 1.0
    # already inside at t = 0 (the connector spans the ego box), standing still: no exemption
    inside = connector_road(v0=0.0, lc=(-3.0, 10.0))
    assert v2(inside, np.zeros((8, 3))).traffic_light_compliance[0] == 0.0
    assert scorer.score(inside, np.zeros((1, 8, 3))).score[0] > 0                # v1.1 has no TLC


def test_light_turns_red_while_inside_counts():
    """Connector over x 20..34 at 10 m/s: the box (front 4.049 + 10 t, rear -1.127 + 10 t) enters on green at
    1.6 s and leaves at 3.5 s. A light that turns red at 3.0 s (keyframe 6), while the ego is inside, gives TLC 0; one
    that turns red at 4.0 s (keyframe 8), after it has left, gives 1."""
    run = const(10.0)
    cache = connector_road(v0=10.0, lc=(20.0, 34.0))
    boxes = _box_polygons(scorer.simulate(cache, run[None]), cache)[0]
    inside = np.flatnonzero(shapely.intersects(boxes, shapely.Polygon(cache.light_polygons[0])))
    assert 15 <= inside.min() <= 17 and 34 <= inside.max() <= 36           # frames (0.1 s)
    for first_red, want in ((6, 0.0), (8, 1.0), (0, 0.0), (11, 1.0)):
        cache.light_red = np.array([[k >= first_red for k in range(11)]])
        assert v2(cache, run).traffic_light_compliance[0] == want, first_red


def _off_centre_scene(junction=None, offset=1.0):
    """Centerline 1 m (offset) to the right of the ego's straight path; optional INTERSECTION polygon (x range)."""
    cache = road(lanes=((-2.75, 1.75), (1.75, 5.25)), v0=10.0, reference=const(10.0))
    cache.centerline = cache.centerline.copy()
    cache.centerline[:, 1] = -offset
    if junction is not None:
        cache.drivable_polygons = cache.drivable_polygons + [rect(junction[0], junction[1], -2.5, 4.5)]
        cache.drivable_types = cache.drivable_types + ["INTERSECTION"]
    return cache.validate()


def test_lane_keeping_under_and_over_two_seconds():
    """LK: deviation > 0.5 m for 20 consecutive steps (2 s) -> 0. The simulated centre (the tracker lags the plan)
    stays beyond 0.5 m for 24 steps with a held 1 m offset, exactly 20 with a long swerve (fails: the counter
    reaches 20), 15 with a short one (passes), never with a 0.4 m offset."""
    cache = road(v0=10.0, reference=const(10.0))
    s = 10.0 * T8
    plans = np.stack([along(s, np.asarray(y, np.float64)) for y in ([1.0] * 8, [1, 1.5, 1.5, 1.0, 0.2, 0, 0, 0],
                                                                     [0.6, 1.2, 1.0, 0.3, 0, 0, 0, 0], [0.4] * 8)])
    res = v2(cache, plans)
    dev = np.abs(metrics.ego_geometry(scorer.simulate(cache, plans))[1][..., 1])
    runs = [max(len(r) for r in "".join("1" if d > 0.5 else "0" for d in row).split("0")) for row in dev]
    assert runs == [24, 20, 15, 0], runs
    assert list(res.lane_keeping) == [0.0, 0.0, 1.0, 1.0]
    # the counter starts at t = 0: an ego that starts 1 m off the centerline and drives straight fails
    assert v2(_off_centre_scene(), const(10.0)).lane_keeping[0] == 0.0
    # LK weighs 2 of 14 (no previous frame)
    want = res.multiplicative_metrics_prod * (5 * res.ego_progress + 5 * res.time_to_collision_within_bound +
                                              2 * res.lane_keeping + 2 * res.history_comfort) / 14
    np.testing.assert_allclose(res.score, want, atol=1e-12)


def test_lane_keeping_pauses_in_intersections_without_reset():
    """The centre is 1 m off the centerline at every step (x_centre = 1.461 + step). Inside an INTERSECTION the
    steps are skipped without resetting: 10 steps before + 10 after a junction over steps 10..30 reach 20 -> LK 0;
    with the junction over steps 9..30 only 19 -> LK 1. A reset (a common mistake) would pass both."""
    assert v2(_off_centre_scene(junction=(10.9, 32.0)), const(10.0)).lane_keeping[0] == 0.0
    assert v2(_off_centre_scene(junction=(9.9, 32.0)), const(10.0)).lane_keeping[0] == 1.0
    sc = metrics.prepare(_off_centre_scene(junction=(10.9, 32.0)), "v2")
    center = metrics.ego_geometry(scorer.simulate(_off_centre_scene(), const(10.0)[None]))[1]
    assert np.allclose(center[0, :, 0], 1.461 + np.arange(41), atol=1e-9)
    assert sc.centerline.within(center[0]).sum() == 0      # never within 0.5 m


def _oncoming_scene(junction=False, v0=10.0):
    """Route lane y in (-1.75, 1.75), oncoming lane (off route) y in (1.75, 5.25); optionally an INTERSECTION
    polygon over x in (10, 60) covering both lanes."""
    cache = road(v0=v0, route=["lane_0"], reference=const(v0))
    if junction:
        cache.drivable_polygons = cache.drivable_polygons + [rect(10.0, 60.0, -2.25, 5.75)]
        cache.drivable_types = cache.drivable_types + ["INTERSECTION"]
    return cache.validate()


def test_oncoming_lane_in_and_outside_an_intersection():
    """DDC (v2 multiplicative): driving in the oncoming lane for over a second gives 0 outside an intersection (so
    EPDMS 0), 1 when those steps are strictly inside an INTERSECTION polygon (v1.1 gives 0 either way); at 4 m/s a
    full 1 s window holds 4 m of oncoming progress -> 0.5."""
    s = 10.0 * T8
    swerve = along(s, np.r_[1.5, 3.5, 3.5, 3.5, 3.5, 3.5, 3.5, 3.5])
    for junction, want in ((False, 0.0), (True, 1.0)):
        cache = _oncoming_scene(junction)
        res = v2(cache, swerve)
        assert res.driving_direction_compliance[0] == want
        assert scorer.score(cache, swerve[None]).driving_direction_compliance[0] == 0.0       # v1.1: no exemption
        if not junction:
            assert res.score[0] == 0.0 and res.multiplicative_metrics_prod[0] == 0.0
    # the centre is in the oncoming lane from ~1 s, the junction covers x 10..60 (centre x <= 41.5): all inside
    center = metrics.ego_geometry(scorer.simulate(_oncoming_scene(), swerve[None]))[1][0]
    onc = center[:, 1] > 1.75
    assert onc.sum() > 25 and np.all(center[onc, 0] > 10.0)
    slow = _oncoming_scene(v0=4.0)
    slow_swerve = along(4.0 * T8, np.r_[1.5, 3.5, 3.5, 3.5, 3.5, 3.5, 3.5, 3.5])
    assert v2(slow, slow_swerve).driving_direction_compliance[0] == 0.5


def _past(v, a, lateral=0.0):
    """3 past states at -1.5, -1.0, -0.5 s (straight along x) with speeds v (3,) and accelerations a (3,)."""
    x = -np.array([1.5, 1.0, 0.5]) * np.mean(v)
    return np.array([[xi, lateral, 0.0, vi, 0.0, ai, 0.0] for xi, vi, ai in zip(x, v, a)])


def test_history_comfort_smooth_and_jerky_past():
    """HC: the same plan (constant 10 m/s, comfortable by itself: v1.1 C = 1) passes after a steady past and fails
    after a hard-braking past (-5.5 m/s^2 < -4.05 in the smoothed longitudinal acceleration, which the 8-sample
    window carries into the past samples); no past at all gives HC = 1."""
    plan = const(10.0)
    smooth = road(v0=10.0, reference=const(10.0))
    smooth.past_ego_states = _past([10.0, 10.0, 10.0], [0.0, 0.0, 0.0])
    jerky = dataclasses.replace(smooth, past_ego_states=_past([16.0, 13.0, 10.5], [-5.5, -5.5, -5.0]))
    none = dataclasses.replace(smooth, past_ego_states=None)
    assert scorer.score(smooth, plan[None]).comfort[0] == 1.0
    assert [v2(c, plan).history_comfort[0] for c in (smooth, jerky, none)] == [1.0, 0.0, 1.0]
    sc = metrics.prepare(jerky, "v2")
    checks = comfort.history_comfort(sc.history, scorer.simulate(jerky, plan[None]), jerky.ego_rear_axle_to_center, checks=True)
    assert not checks[0, comfort.COMFORT_CHECKS.index("lon_acc")]
    # a 10 Hz past (15 states) of the same steady drive gives the same 14 interpolated samples as the 2 Hz one
    ten = dataclasses.replace(smooth, past_ego_states=np.array([[-10.0 * (1.5 - 0.1 * i), 0, 0, 10.0, 0, 0, 0]
                                                                for i in range(15)]))
    np.testing.assert_allclose(metrics.prepare(ten, "v2").history, metrics.prepare(smooth, "v2").history, atol=1e-12)
    # the past samples: -1.5..-0.2 s, linear between the logged states, yaw rate / acceleration 0
    h = metrics.prepare(jerky, "v2").history
    assert h.shape == (14, 11) and np.all(h[:, [simulation.YAW_RATE, simulation.YAW_ACC]] == 0.0)
    assert h[5, simulation.VX] == pytest.approx(13.0) and h[2, simulation.VX] == pytest.approx(16.0 - 3.0 * 0.2 / 0.5)


def test_history_uses_the_centre_acceleration():
    """HC's longitudinal acceleration is taken at the box centre: a_x + 1.461 (omega^2 + alpha). A tight circle at
    constant speed has a_x = 0 at the rear axle but omega^2 * 1.461 at the centre."""
    states = np.zeros((1, 41, 11))
    states[0, :, simulation.VX], states[0, :, simulation.YAW_RATE] = 5.0, 1.4          # omega^2 * c = 2.86 > 2.40
    states[0, :, simulation.HEADING] = simulation.wrap(1.4 * 0.1 * np.arange(41))
    cache = road(v0=5.0, reference=const(5.0))
    cache.past_ego_states = _past([5.0] * 3, [0.0] * 3)
    sc = metrics.prepare(cache, "v2")
    checks = dict(zip(comfort.COMFORT_CHECKS, comfort.history_comfort(sc.history, states, 1.461, checks=True)[0]))
    assert not checks["lon_acc"] and checks["lat_acc"]
    assert dict(zip(comfort.COMFORT_CHECKS, comfort.history_comfort(sc.history, states, 0.0, checks=True)[0]))["lon_acc"]


def test_two_frame_extended_comfort_consistent_and_inconsistent_plans():
    """EC: the previous frame (0.5 s earlier, 5 m back at 10 m/s) planned constant speed; a current constant-speed
    plan agrees (EC 1), a braking one does not (|a| differs by ~3 m/s^2 -> RMS > 0.7: EC 0). EC enters with weight
    2 of 16; without a previous frame it is NaN and the weights are out of 14."""
    cache = road(v0=10.0, reference=const(10.0))
    prev_ego = np.array([-5.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    cands = np.stack([const(10.0), braking(10.0, 3.0)])
    res = v2(cache, cands, previous=(prev_ego, const(10.0)))          # one previous plan for all candidates
    assert list(res.two_frame_extended_comfort) == [1.0, 0.0]
    _, rms = comfort.two_frame_extended_comfort(scorer.simulate(cache, cands),
                                               simulation.simulate(prev_ego, const(10.0)[None], 3.089))
    assert rms[0, 0] < 0.05 and rms[0, 1] > 0.7
    # broadcasting one previous plan = giving it K times
    same = v2(cache, cands, previous=(prev_ego, np.stack([const(10.0)] * 2)))
    np.testing.assert_array_equal(same.score, res.score)
    none = v2(cache, cands)
    assert np.isnan(none.two_frame_extended_comfort).all()
    w = dict(ep=res.ego_progress, ttc=res.time_to_collision_within_bound, lk=res.lane_keeping, hc=res.history_comfort)
    base = 5 * w["ep"] + 5 * w["ttc"] + 2 * w["lk"] + 2 * w["hc"]
    np.testing.assert_allclose(res.score, res.multiplicative_metrics_prod * (base + 2 * res.two_frame_extended_comfort)
                               / 16, atol=1e-12)
    np.testing.assert_allclose(none.score, none.multiplicative_metrics_prod * base / 14, atol=1e-12)
    np.testing.assert_array_equal(none.score, none.pdm_score)
    slow_prev = v2(cache, cands, previous=(np.array([-5.0, 0, 0, 6.0, 0, 0, 0]), const(6.0)))
    assert slow_prev.two_frame_extended_comfort[0] == 1.0 and slow_prev.two_frame_extended_comfort[1] == 0.0


def test_ec_aligns_the_two_plans_in_absolute_time():
    """EC compares current[0..35] with previous[5..40]: a previous plan whose acceleration profile is the current
    one delayed by 0.5 s (the same manoeuvre seen from 0.5 s earlier) gives RMS 0 and EC 1; the same profile not
    delayed differs by ~1.3 m/s^2 RMS -> EC 0."""
    t = np.arange(41) * 0.1
    profile = lambda tt: 2.5 * np.sin(1.5 * tt)
    cur, aligned, same = np.zeros((1, 41, 11)), np.zeros((1, 41, 11)), np.zeros((1, 41, 11))
    cur[0, :, simulation.AX], aligned[0, :, simulation.AX], same[0, :, simulation.AX] = profile(t), profile(t - 0.5), profile(t)
    ec, rms = comfort.two_frame_extended_comfort(np.abs(cur), np.abs(aligned))
    assert ec[0] == 1.0 and rms[:, 0].max() < 1e-12
    ec, rms = comfort.two_frame_extended_comfort(np.abs(cur), np.abs(same))
    assert ec[0] == 0.0 and rms[0, 0] > 0.7


def test_human_failing_a_metric_is_forgiven():
    """Human-penalty filter: the human swerves off the road (DAC 0), outside every route lane (DDC 0) and stays
    off-centre (LK 0): every candidate's DAC, DDC and LK become 1, the product and the weighted sum are recomputed,
    EP is kept as computed with the raw product; NC, TLC, TTC, HC are untouched. A human DDC of 0.5 does not
    trigger the filter."""
    cache = road(v0=10.0, reference=const(10.0))
    s = 10.0 * T8
    off_road = along(s, np.r_[-1.0, -3.0, -4.0, -4.0, -4.0, -4.0, -4.0, -4.0])
    cands = np.stack([const(10.0), off_road])
    res = v2(cache, cands, human=off_road)
    assert {k for k, v in res.human.items() if v == 0} == {"dac", "ddc", "lk"}
    raw = res.unfiltered
    assert list(raw.drivable_area_compliance) == [1.0, 0.0] and list(raw.lane_keeping) == [1.0, 0.0]
    assert list(res.drivable_area_compliance) == [1.0, 1.0] and list(res.lane_keeping) == [1.0, 1.0]
    assert raw.score[1] == 0.0 and res.score[1] > 0.5 and list(raw.driving_direction_compliance) == [1.0, 0.0]
    assert list(res.driving_direction_compliance) == [1.0, 1.0]
    for f in ("no_at_fault_collisions", "traffic_light_compliance", "time_to_collision_within_bound",
              "history_comfort"):
        np.testing.assert_array_equal(getattr(res, f), getattr(raw, f))
    np.testing.assert_array_equal(res.ego_progress, raw.ego_progress)             # not renormalised
    want = res.multiplicative_metrics_prod * (5 * res.ego_progress + 5 * res.time_to_collision_within_bound +
                                              2 * res.lane_keeping + 2 * res.history_comfort) / 14
    np.testing.assert_allclose(res.score, want, atol=1e-12)
    np.testing.assert_array_equal(res.pdm_score, raw.pdm_score)                   # NAVSIM keeps the raw pdm_score
    # a human with DDC 0.5 (4 m of oncoming driving at 4 m/s) leaves DDC alone
    slow = _oncoming_scene(v0=4.0)
    onc = along(4.0 * T8, np.r_[1.5, 3.5, 3.5, 3.5, 3.5, 3.5, 3.5, 3.5])
    r = v2(slow, np.stack([onc, const(4.0)]), human=onc)
    assert r.human["ddc"] == 0.5 and r.driving_direction_compliance[0] == 0.5
    assert r.human["lk"] == 0.0 and r.lane_keeping[0] == 1.0 and r.unfiltered.lane_keeping[0] == 0.0


def test_human_failing_tlc_inside_at_t0():
    """Already inside a red connector at t = 0 everyone fails TLC, the human too: filtered TLC is 1 for all."""
    cache = connector_road(v0=0.0, lc=(-3.0, 10.0))
    res = v2(cache, np.zeros((2, 8, 3)), human=np.zeros((8, 3)))
    assert res.human["tlc"] == 0.0 and list(res.unfiltered.traffic_light_compliance) == [0.0, 0.0]
    assert list(res.traffic_light_compliance) == [1.0, 1.0] and np.all(res.score > 0)


def test_initial_overlap_removed_in_v2_only():
    """An object whose box meets the ego's at t = 0 is deleted from every frame in v2 (log-replay policy); v1.1
    keeps it (NC 0.5 for a cone hit while moving). A cone just clear of the ego box stays and is hit."""
    overlap = obj("cone", "traffic_cone", 4.2, 0.0, length=0.5, width=0.5)       # front bumper at 4.049
    cache = road(objects=[overlap], v0=10.0, reference=const(10.0))
    assert scorer.score(cache, const(10.0)[None]).no_at_fault_collisions[0] == 0.5
    r = v2(cache, const(10.0))
    assert r.no_at_fault_collisions[0] == 1.0 and r.time_to_collision_within_bound[0] == 1.0
    clear = road(objects=[obj("cone", "traffic_cone", 4.049 + 0.25 + 0.05, 0.0, length=0.5, width=0.5)], v0=10.0,
                 reference=const(10.0))
    assert v2(clear, const(10.0)).no_at_fault_collisions[0] == 0.5


def test_ttc_horizon_and_41_frames():
    """v2's TTC evaluates ego steps 0..31 only (frames t + 9 <= 40): a stopped car whose rear is at 47 m is reached
    by the projected box only from t = 40 (front at 44.05 + 0.3..0.9 s x 10 m/s), so v1.1 (steps 0..40, frames up to
    49) says TTC 0 and v2 says 1; neither collides."""
    car = obj("car", "vehicle", 47.0 + 2.4, 0.0)
    cache = road(objects=[car], v0=10.0, reference=const(10.0))
    v1 = scorer.score(cache, const(10.0)[None])
    r = v2(cache, const(10.0))
    assert v1.time_to_collision_within_bound[0] == 0.0 and r.time_to_collision_within_bound[0] == 1.0
    assert v1.no_at_fault_collisions[0] == r.no_at_fault_collisions[0] == 1.0


def test_ep_normalisation_v2():
    """v2 EP = clip(progress / max(progress * product), 0, 1) with the candidate's own unmasked progress: a
    candidate that hits a stopped car (product 0) keeps EP ~ its progress over the reference's (v1.1: 0); when no
    proposal makes more than 5 m every EP is 1, a colliding one included (v1.1: 0)."""
    car = obj("car", "vehicle", 25.0, 0.0)
    cache = road(objects=[car], v0=6.0, reference=braking(6.0, 2.0))            # the reference stops before it
    hit = const(6.0)
    r, v1 = v2(cache, hit), scorer.score(cache, hit[None])
    ref = scorer._reference_metrics(cache, metrics.prepare(cache, "v2"))
    assert r.no_at_fault_collisions[0] == 0.0 and v1.ego_progress[0] == 0.0
    assert r.ego_progress[0] == pytest.approx(min(1.0, r.progress_raw[0] / ref["progress"][0]), abs=1e-12)
    assert r.ego_progress[0] == 1.0                                              # it went further than the reference
    crawl = road(objects=[obj("car", "vehicle", 5.0 + 2.4, 0.0)], v0=0.5, reference=const(0.5))
    r, v1 = v2(crawl, const(1.0)), scorer.score(crawl, const(1.0)[None])
    assert r.progress_raw[0] < 5.0 and r.no_at_fault_collisions[0] == v1.no_at_fault_collisions[0] == 0.0
    assert r.ego_progress[0] == 1.0 and v1.ego_progress[0] == 0.0
    assert v2(crawl, np.zeros((8, 3))).ego_progress[0] == 1.0


# ------------------------------------------------------------------------------------------------ interface
def test_interface_errors_invalid_rows_and_csv(tmp_path):
    """v2 keywords with v1.1 raise; invalid rows are NaN and do not touch the others (v2 too); EPDMResults
    .subscores() is (K, 9); write_csv / average write NAVSIM v2's columns and average_all_frames, skipping a missing
    EC in the mean."""
    cache = road(v0=10.0, reference=const(10.0))
    with pytest.raises(ValueError, match="v2"):
        scorer.score(cache, const(10.0)[None], human=const(10.0))
    with pytest.raises(ValueError, match="version"):
        scorer.score(cache, const(10.0)[None], version="v3")
    with pytest.raises(ValueError, match="previous"):
        v2(cache, const(10.0), previous=np.zeros(7))
    with pytest.raises(ValueError, match="human"):
        v2(cache, const(10.0), human=np.zeros((7, 3)))
    prev_ego = np.array([-5.0, 0, 0, 10.0, 0, 0, 0])
    empty = v2(cache, np.zeros((0, 8, 3)), human=const(10.0), previous=(prev_ego, np.zeros((0, 8, 3))))
    assert empty.score.shape == empty.unfiltered.two_frame_extended_comfort.shape == (0,)
    cands = [const(10.0), np.full((8, 3), np.nan), braking(10.0, 2.0)]
    res = scorer.score(cache, cands, version="v2", previous=(prev_ego, const(10.0)))
    alone = v2(cache, np.stack([cands[0], cands[2]]), previous=(np.array([-5.0, 0, 0, 10.0, 0, 0, 0]), const(10.0)))
    assert list(res.valid) == [True, False, True] and res.subscores().shape == (3, 9)
    assert np.isnan(res.subscores()[1]).all() and np.isnan(res.score[1])
    # equal up to rounding: batched NumPy kernels may round the last bit differently for 2 and 3 rows (seen on one
    # 2-core AMD EPYC machine: 6.7e-16); a leak from the invalid row would be many orders larger
    np.testing.assert_allclose(res.score[[0, 2]], alone.score, rtol=1e-12, atol=0)
    path = tmp_path / "v2.csv"
    no_ec = v2(cache, np.stack([const(10.0)]))
    per_scene = [dataclasses.replace(res, **{f: getattr(res, f)[i:i + 1] for f in scorer.CSV_COLUMNS_V2[1:]})
                 for i in range(3)]
    avg = scorer.write_csv(path, ["a", "b", "c", "d"], per_scene + [no_ec])
    rows = list(csv.reader(open(path)))
    assert rows[0] == [""] + list(scorer.CSV_COLUMNS_V2)
    assert rows[-1][1:3] == ["average_all_frames", "False"] and rows[2][3:] == [""] * 10
    ec_col = scorer.CSV_COLUMNS_V2.index("two_frame_extended_comfort") + 1
    assert rows[4][ec_col] == ""
    assert float(rows[-1][ec_col]) == pytest.approx(np.nanmean(res.two_frame_extended_comfort))
    assert avg == pytest.approx(np.mean([res.score[0], res.score[2], no_ec.score[0]]))


@pytest.mark.parametrize("field,value", [
    ("light_red", np.ones((1, 9), bool)), ("light_polygons", [np.zeros((2, 2))]), ("light_lane_ids", ["a", "b"]),
    ("past_ego_states", np.zeros((3, 6))), ("past_ego_states", np.full((3, 7), np.nan)),
    ("light_red", np.full((1, 11), 2))])
def test_malformed_v2_fields_raise(field, value):
    cache = connector_road()
    cache.past_ego_states = _past([10.0] * 3, [0.0] * 3)
    cache.validate()
    setattr(cache, field, value)
    with pytest.raises(ValueError, match=field):
        v2(cache, const(10.0))


def test_v11_results_ignore_the_v2_fields():
    """Lights and a past change nothing in v1.1 (whose red_light_polygons feed PDM-Closed only)."""
    plain = road(objects=[obj("lead", "vehicle", 30.0, 0.0, vx=6.0)], v0=10.0, reference=const(9.0))
    full = connector_road(past=_past([10.0] * 3, [-5.0] * 3))
    full.obj_tokens, full.obj_types, full.obj_boxes, full.obj_present = (plain.obj_tokens, plain.obj_types,
                                                                       plain.obj_boxes, plain.obj_present)
    full.lane_polygons, full.lane_ids, full.route_lane_ids = plain.lane_polygons, plain.lane_ids, plain.route_lane_ids
    full.reference = plain.reference
    cands = np.stack([const(10.0), const(8.0), braking(10.0, 3.0)])
    a, b = scorer.score(plain, cands), scorer.score(full, cands)
    for f in ("score", "comfort", "time_to_collision_within_bound", "ego_progress"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


# ------------------------------------------------------------------------------------------------ comfort vs scipy
def test_savgol_operators_equal_scipy():
    """Every filter the scorer uses (v1.1 C on 41 samples, v2 HC on 55, EC on 36) and a few odd / even / capped
    windows: M @ x equals scipy's savgol_filter(mode="interp") within 1e-12 on signals of magnitude ~10."""
    rng = np.random.default_rng(0)
    combos = [(41, 41, 2, 0), (41, 8, 2, 0), (41, 41, 2, 1), (41, 5, 2, 1), (41, 5, 3, 2), (55, 8, 2, 0),
              (55, 15, 2, 1), (55, 5, 2, 1), (55, 5, 3, 2), (36, 8, 2, 0), (36, 15, 2, 1), (36, 5, 2, 1),
              (36, 5, 2, 2), (9, 15, 2, 1), (20, 7, 3, 0), (12, 6, 4, 3)]
    for n, w, p, d in combos:
        x = rng.normal(0, 10, (50, n)) + np.cumsum(rng.normal(0, 1, (50, n)), axis=1)
        dx = np.diff(np.arange(n) * 0.1).mean()
        got = x @ comfort.savgol_operator(n, w, p, d, dx).T
        want = savgol_filter(x, min(w, n), p, deriv=d, delta=dx, axis=-1)
        assert np.abs(got - want).max() < 1e-12 * max(1.0, np.abs(want).max()), (n, w, p, d)


def test_comfort_reads_simulations_state_layout():
    """comfort.py keeps its own copy of the state columns (it imports only numpy): they are simulation.py's."""
    for name in ("HEADING", "AX", "AY", "YAW_RATE", "YAW_ACC", "DT", "N_STATES"):
        assert getattr(comfort, name) == getattr(simulation, name), name


def _scipy_comfort(lon, lat, mag, heading, acc_w, jerk_w):
    """A straight transcription of pdm_comfort_metrics with scipy's savgol_filter: (K, 6) checks."""
    n = lon.shape[1]
    dx = np.diff(np.arange(n) * 0.1).mean()
    sg = lambda x, w, p, **kw: np.round(savgol_filter(x, min(w, n), p, axis=-1, **kw), 8)
    unwrapped = heading.copy()
    unwrapped[:, 1:] -= 2 * np.pi * np.cumsum(np.round(np.diff(heading, axis=-1) / (2 * np.pi)), axis=-1)
    lon_f, lat_f = sg(lon, acc_w, 2), sg(lat, acc_w, 2)
    jerk = sg(sg(mag, 8, 2), jerk_w, 2, deriv=1, delta=dx)
    lon_jerk = sg(sg(lon, 8, 2), jerk_w, 2, deriv=1, delta=dx)
    yaw_rate, yaw_acc = sg(unwrapped, 5, 2, deriv=1, delta=dx), sg(unwrapped, 5, 3, deriv=2, delta=dx)
    return np.stack([((lon_f > -4.05) & (lon_f < 2.40)).all(-1), (np.abs(lat_f) < 4.89).all(-1),
                     (np.abs(jerk) < 8.37).all(-1), (np.abs(lon_jerk) < 4.13).all(-1),
                     (np.abs(yaw_acc) < 1.93).all(-1), (np.abs(yaw_rate) < 0.95).all(-1)], -1)


def _scipy_ec(cur, prev):
    dx = np.diff(np.arange(36) * 0.1).mean()
    sg = lambda x, w, p, **kw: np.round(savgol_filter(x, w, p, axis=-1, **kw), 8)

    def feats(s):
        acc = sg(np.hypot(s[..., simulation.AX], s[..., simulation.AY]), 8, 2)
        h = s[..., simulation.HEADING].copy()
        h[:, 1:] -= 2 * np.pi * np.cumsum(np.round(np.diff(h, axis=-1) / (2 * np.pi)), axis=-1)
        return [acc, sg(acc, 15, 2, deriv=1, delta=dx), sg(h, 5, 2, deriv=1, delta=dx), sg(h, 5, 2, deriv=2, delta=dx)]

    rms = [np.sqrt(np.mean((a - b) ** 2, axis=1)) for a, b in zip(feats(cur[:, :36]), feats(prev[:, 5:]))]
    return np.all([r <= t for r, t in zip(rms, (0.7, 0.5, 0.1, 0.1))], axis=0).astype(float)


def test_comfort_outcomes_equal_scipy_on_golden_states(golden):
    """The thresholded outcomes (v1.1 C, v2 HC checks, EC) from the operators equal those of scipy's savgol_filter
    on every golden candidate's simulated states, and on 2,000 perturbed plans of the comfort scenes."""
    rng = np.random.default_rng(1)
    n_rows = 0
    for name, (case, cache, cand, kw, _) in golden.items():
        if name in ("comfort_v12", "history_brake_to_throttle", "ec_consistent_vs_inconsistent"):
            cand = np.concatenate([cand, cand[rng.integers(0, len(cand), 660)] + rng.normal(0, 0.3, (660, 8, 3)) *
                                   [1, 0.3, 0.01]])
        states = scorer.simulate(cache, cand)
        ax, ay = states[..., simulation.AX], states[..., simulation.AY]
        assert np.array_equal(comfort.comfort(states), _scipy_comfort(ax, ay, np.hypot(ax, ay), states[..., 2], 41,
                                                                     41).all(-1).astype(float))
        sc = metrics.prepare(cache, "v2")
        s = np.concatenate([np.broadcast_to(sc.history, (len(states), 14, 11)), states], axis=1)
        spin = s[..., simulation.YAW_RATE] ** 2 + s[..., simulation.YAW_ACC]
        lon = s[..., simulation.AX] + cache.ego_rear_axle_to_center * spin
        want = _scipy_comfort(lon, s[..., simulation.AY], np.hypot(s[..., simulation.AX], s[..., simulation.AY]), s[..., 2], 8, 15)
        assert np.array_equal(comfort.history_comfort(sc.history, states, cache.ego_rear_axle_to_center, checks=True), want)
        if kw["previous"] is not None:
            ego, plans = kw["previous"]
            prev = simulation.simulate(ego, plans[np.arange(len(cand)) % len(plans)], cache.ego_wheel_base)
            assert np.array_equal(comfort.two_frame_extended_comfort(states, prev)[0], _scipy_ec(states, prev))
        n_rows += len(cand)
    assert n_rows > 2300


# ------------------------------------------------------------------------------------------------ geometry vs shapely
def _star(rng, center, r_min, r_max, n):
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(r_min, r_max, n)
    return center + np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)


def test_box_meets_polygon_matches_shapely_including_touching():
    """TLC's geometry: oriented boxes against star polygons (some with holes) agree with shapely intersects on
    20,000 random boxes; touching exactly (a box edge on a polygon edge, a corner on a vertex) counts."""
    rng = np.random.default_rng(2)
    total = disagree = 0
    for i in range(40):
        c = rng.uniform(-30, 30, 2)
        ext = _star(rng, c, 2.0, 8.0, rng.integers(3, 30))
        holes = [_star(rng, c, 0.3, 1.8, 6)] if i % 2 else []
        poly = shapely.Polygon(ext, holes)
        if not poly.is_valid:
            continue
        n = 500
        ctr, h = c + rng.uniform(-11, 11, (n, 2)), rng.uniform(-np.pi, np.pi, n)
        hl, hw = 2.588 * rng.uniform(0.1, 1.0), 1.1485 * rng.uniform(0.1, 1.0)
        corners = np.stack([ctr + a * hl * np.stack([np.cos(h), np.sin(h)], -1) + b * hw *
                            np.stack([-np.sin(h), np.cos(h)], -1) for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))], 1)
        got = geometry.box_meets_polygon(ctr, np.cos(h), np.sin(h), hl, hw, corners, geometry.ring_edges([ext] + holes))
        boxes = shapely.polygons(corners)
        want = shapely.intersects(boxes, poly)
        near = shapely.distance(boxes, poly.boundary) < 1e-9
        disagree += np.count_nonzero((got != want) & ~near)
        total += n
    assert total >= 15000 and disagree == 0
    # exact touching: a unit square against unit boxes that share an edge or a corner, one 1e-9 away, one inside,
    # and a big box that holds the whole square (no corner of it inside the square)
    square = geometry.ring_edges([rect(0, 1, 0, 1)])
    ctr = np.array([[1.5, 0.5], [1.5, 1.5], [1.5 + 1e-9, 0.5], [0.5, 0.5]])
    corners = ctr[:, None] + np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * 0.5
    got = geometry.box_meets_polygon(ctr, np.ones(4), np.zeros(4), 0.5, 0.5, corners, square)
    want = shapely.intersects(shapely.polygons(corners), shapely.Polygon(rect(0, 1, 0, 1)))
    assert list(got) == list(want) == [True, True, False, True]
    big = np.array([[[5.0, 5.0], [-5.0, 5.0], [-5.0, -5.0], [5.0, -5.0]]])
    assert geometry.box_meets_polygon(np.zeros((1, 2)), np.ones(1), np.zeros(1), 5.0, 5.0, big, square)[0]


def test_point_strictly_inside_intersection_matches_shapely():
    """The centre-in-INTERSECTION flags (v2 DDC and LK) of random ego states equal shapely contains (boundary points
    are outside); an intersection polygon with a hole."""
    rng = np.random.default_rng(3)
    ext, hole = _star(rng, np.zeros(2), 6.0, 12.0, 25), _star(rng, np.zeros(2), 1.0, 2.5, 7)
    cache = road(v0=5.0, reference=const(5.0))
    cache.drivable_polygons = cache.drivable_polygons + [ext]
    cache.drivable_types = cache.drivable_types + ["INTERSECTION"]
    cache.drivable_holes = [[], [hole]]
    sc = metrics.prepare(cache.validate(), "v2")
    states = np.zeros((200, 41, 11))
    states[..., :2] = rng.uniform(-14, 14, (200, 41, 2))
    states[..., 2] = rng.uniform(-np.pi, np.pi, (200, 41))
    corners, center, _, _ = metrics.ego_geometry(states)
    center[:20, :5] = ext[rng.integers(0, len(ext), (20, 5))]                    # centres exactly on vertices
    got = metrics.ego_areas(sc, corners, center, states[..., :2])["centre_junction"]
    poly = shapely.Polygon(ext, [hole])
    want = shapely.contains_xy(poly, center[..., 0], center[..., 1])
    near = shapely.distance(poly.boundary, shapely.points(center)) < 1e-9
    assert 0.2 < want.mean() < 0.8 and not got[:20, :5].any()
    assert np.count_nonzero((got != want) & ~near) == 0


def test_point_to_polyline_distance_matches_shapely():
    """Lane keeping's 'within 0.5 m of the centerline' for 50,000 points near curved polylines (with uneven and
    zero-length segments) equals shapely's Point.distance(LineString) <= 0.5."""
    rng = np.random.default_rng(4)
    total = disagree = 0
    for i in range(10):
        s = np.cumsum(rng.uniform(0.0 if i % 3 == 0 else 0.3, 2.0, 120))
        pts = np.stack([30 * np.sin(s / (20 + 10 * i)) + 5 * i, s * 0.7, np.zeros(120)], -1)[:, :2]
        pts += rng.normal(0, 0.05, pts.shape) * (i % 2)
        near = geometry.Polyline(pts, 0.5)
        q = pts[rng.integers(0, len(pts), 5000)] + rng.normal(0, 0.6, (5000, 2))
        got = near.within(q)
        dist = shapely.distance(shapely.points(q), shapely.LineString(pts))
        want = dist <= 0.5
        disagree += np.count_nonzero((got != want) & (np.abs(dist - 0.5) > 1e-9))
        total += len(q)
        assert 0.2 < want.mean() < 0.9
    assert total == 50000 and disagree == 0
    assert not geometry.Polyline(np.array([[0.0, 0.0], [1.0, 0.0]]), 0.5).within(np.array([[np.nan, 0.0]]))[0]
