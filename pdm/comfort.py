"""NAVSIM's comfort metrics with the Savitzky-Golay filters as precomputed linear operators.

Re-implements navsim/planning/simulation/planner/pdm_planner/scoring/pdm_comfort_metrics.py (NAVSIM v1.1's
ego_is_comfortable for C; v2's ego_is_comfortable for the history comfort HC and ego_is_two_frame_extended_comfort,
called by scoring/scene_aggregator.py, for the two-frame extended comfort EC). NAVSIM smooths and differentiates
each signal with scipy.signal.savgol_filter (mode "interp": polynomial fits at the edges), which for a series of
fixed length is a linear map: savgol_operator builds that (n, n) matrix once per length / window / order /
derivative, and one matmul filters all K candidates (no per-call least squares, hence no dependence on the BLAS
thread count). tests/test_scorer_v2.py checks the operators and the thresholded outcomes against scipy. This file
imports only numpy.
"""
import functools
import math

import numpy as np

# the columns of a state (K, T, 11) that comfort reads (pdm_planner/utils/pdm_enums.py StateIndex, as simulation.py)
HEADING, AX, AY, YAW_RATE, YAW_ACC = 2, 5, 6, 9, 10
DT, N_STATES = 0.1, 41                                                          # 10 Hz; 41 simulated states

# pdm_comfort_metrics.py's bounds (all strict): lon. acc min / max, |lat. acc|, |jerk|, |lon. jerk|, |yaw rate|,
# |yaw acc|; and the extended-comfort thresholds (<=) on the RMS of the acc, jerk, yaw rate, yaw acc differences
COMFORT_BOUNDS = (-4.05, 2.40, 4.89, 8.37, 4.13, 0.95, 1.93)
EC_THRESHOLDS = (0.7, 0.5, 0.1, 0.1)


@functools.lru_cache(maxsize=None)
def savgol_operator(n, window, order, deriv=0, delta=1.0):
    """(n, n) matrix M with M @ x = scipy.signal.savgol_filter(x, min(window, n), order, deriv, delta,
    mode="interp") for any series x of length n (tests/test_scorer.py checks it against scipy). Row i evaluates the
    deriv-th derivative of the least-squares polynomial of degree `order` fitted to w = min(window, n) samples: the
    first / last w samples for the w // 2 rows at either end, else the window starting at i - (w - 1) // 2,
    evaluated at its middle (so an even window's value is the fit half a sample after i, as scipy's convolution)."""
    w = min(window, n)
    centre = (w - 1) / 2
    tau = np.arange(w) - centre                                                 # centred positions: well conditioned
    fit = np.linalg.pinv(tau[:, None] ** np.arange(order + 1))                  # (order + 1, w): samples -> coefs

    def row(u):                                                                  # the derivative at position u
        powers = [math.factorial(j) / math.factorial(j - deriv) * (u - centre) ** (j - deriv) if j >= deriv else 0.0
                  for j in range(order + 1)]
        return np.array(powers) @ fit / delta ** deriv

    m = np.zeros((n, n))
    for i in range(w // 2):
        m[i, :w] = row(i)
        m[n - 1 - i, n - w:] = row(w - 1 - i)
    middle = row(centre)
    for i in range(w // 2, n - w // 2):
        start = i - (w - 1) // 2
        m[i, start:start + w] = middle
    return m


def _smooth(signal, window, order, deriv=0, delta=1.0):
    """Savitzky-Golay filter along the last axis, rounded to 8 decimals as every stage of pdm_comfort_metrics."""
    return np.round(signal @ savgol_operator(signal.shape[-1], window, order, deriv, delta).T, 8)


def _phase_unwrap(headings):
    """pdm_comfort_metrics._phase_unwrap: successive differences brought into [-pi, pi] by whole turns."""
    turns = np.cumsum(np.round(np.diff(headings, axis=-1) / (2 * np.pi)), axis=-1)
    return headings - 2 * np.pi * np.pad(turns, ((0, 0), (1, 0)))


COMFORT_CHECKS = ("lon_acc", "lat_acc", "jerk", "lon_jerk", "yaw_acc", "yaw_rate")   # ego_is_comfortable's order


def comfort_checks(lon_acc, lat_acc, mag_acc, heading, acc_window, jerk_window):
    """pdm_comfort_metrics.ego_is_comfortable over (K, n) series at 0.1 s: (K, 6) bool, one column per check of
    COMFORT_CHECKS, True if it holds at every sample (strict bounds, COMFORT_BOUNDS): lon. and lat. acceleration
    (window acc_window, order 2); jerk = derivative (window jerk_window, order 2) of |a| smoothed with window 8, and
    lon. jerk likewise from lon_acc; yaw acceleration and yaw rate of the unwrapped heading (window 5, orders 3 and 2;
    _extract_ego_yaw_rate never forwards its window). Series sharing a filter are stacked into one matmul."""
    lo_acc, hi_acc, lat_max, jerk_max, lon_jerk_max, yaw_rate_max, yaw_acc_max = COMFORT_BOUNDS
    k, n = lon_acc.shape
    dx = np.diff(np.arange(n) * DT).mean()                                      # _approximate_derivatives' delta
    lon, lat = np.split(_smooth(np.concatenate([lon_acc, lat_acc]), acc_window, 2), 2)
    acc = _smooth(np.concatenate([mag_acc, lon_acc]), 8, 2)
    jerk, lon_jerk = np.split(_smooth(acc, jerk_window, 2, 1, dx), 2)
    yaw = _phase_unwrap(heading)
    yaw_rate, yaw_acc = _smooth(yaw, 5, 2, 1, dx), _smooth(yaw, 5, 3, 2, dx)
    return np.stack([((lon > lo_acc) & (lon < hi_acc)).all(-1), (np.abs(lat) < lat_max).all(-1),
                     (np.abs(jerk) < jerk_max).all(-1), (np.abs(lon_jerk) < lon_jerk_max).all(-1),
                     (np.abs(yaw_acc) < yaw_acc_max).all(-1), (np.abs(yaw_rate) < yaw_rate_max).all(-1)], -1)


def comfort(states):
    """C (v1.1): the six checks over the 41 simulated states at the rear axle, acceleration windows 41 and the
    jerk derivative window 41 (v1.1's ego_is_comfortable)."""
    ax, ay = states[..., AX], states[..., AY]
    n = states.shape[1]
    return comfort_checks(ax, ay, np.hypot(ax, ay), states[..., HEADING], n, n).all(-1).astype(np.float64)


def history_comfort(past, states, c, checks=False):
    """HC (PDMScorer._calculate_history_comfort, v2): the six checks over the 14 past samples (-1.5..-0.2 s, the same
    for all K) followed by the 41 simulated states, all taken as 0.1 s apart (55 samples); v2 windows 8 (acceleration)
    and 15 (jerk derivative); the longitudinal acceleration at the box centre, a_x + c (omega^2 + alpha)
    (state_array_to_center_state_array); |a| at the rear axle. 1 for every proposal without a past (NAVSIM's branch
    for a missing past_human_trajectory). past: (14, 11) states or None; c: rear axle to box centre (m).
    checks=True: the (K, 6) checks (COMFORT_CHECKS) instead."""
    if past is None:
        return np.ones((len(states), 6), bool) if checks else np.ones(len(states))
    k = len(states)
    ax, ay, yaw_rate, yaw_acc, heading = (np.concatenate([np.broadcast_to(past[:, i], (k, len(past))), states[..., i]],
                                                         axis=1) for i in (AX, AY, YAW_RATE, YAW_ACC, HEADING))
    lon = ax + c * (yaw_rate ** 2 + yaw_acc)                                    # (K, 55) each
    ok = comfort_checks(lon, ay, np.hypot(ax, ay), heading, 8, 15)
    return ok if checks else ok.all(-1).astype(np.float64)


def _ec_features(states):
    """pdm_comfort_metrics.extract_features of (K, n, 11) states: |a| (window 8), its jerk (window 15), yaw rate
    and yaw acceleration (window 5, order 2 for both), each rounded to 8 decimals; (4, K, n)."""
    n = states.shape[1]
    dx = np.diff(np.arange(n) * DT).mean()
    acc = _smooth(np.hypot(states[..., AX], states[..., AY]), 8, 2)
    yaw = _phase_unwrap(states[..., HEADING])
    return np.stack([acc, _smooth(acc, 15, 2, 1, dx), _smooth(yaw, 5, 2, 1, dx), _smooth(yaw, 5, 2, 2, dx)])


def two_frame_extended_comfort(current, previous):
    """EC (scene_aggregator.SceneAggregator._compute_two_frame_comfort, pdm_comfort_metrics
    .ego_is_two_frame_extended_comfort): a plan simulated now (K, 41, 11) against the previous frame's plan simulated
    0.5 s earlier (K or 1, 41, 11), aligned in absolute time: current[0..35] vs previous[5..40]. EC = 1 if the RMS
    over the 36 samples of the feature differences (|a|, jerk, yaw rate, yaw acceleration) are all <= 0.7, 0.5, 0.1,
    0.1, else 0. Returns EC (K,) and the RMS (4, K)."""
    overlap = N_STATES - 5                                                       # round(0.5 s / 0.1 s) = 5
    diff = _ec_features(current[:, :overlap]) - _ec_features(previous[:, 5:])
    rms = np.sqrt(np.mean(diff ** 2, axis=-1))                                   # (4, K)
    return np.all(rms <= np.array(EC_THRESHOLDS)[:, None], axis=0).astype(np.float64), rms
