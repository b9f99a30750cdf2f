"""NAVSIM's re-simulation of a planned trajectory: 10 Hz interpolation, batch LQR tracker, kinematic bicycle model.

Every plan NAVSIM scores (v1.1 and v2 alike) is first turned into the ego states a real controller would produce:
the 8 poses (0.5..4.0 s, rear axle, relative to the ego) are interpolated to 41 states at 10 Hz with the logged
initial state prepended, then tracked for 40 steps of 0.1 s by NAVSIM's batch LQR on a kinematic bicycle model.
Re-implements, vectorised over K plans:
    navsim/evaluate/pdm_score.py                                  transform_trajectory, get_trajectory_as_array
    navsim/planning/simulation/planner/pdm_planner/simulation/
        pdm_simulator.py                                          PDMSimulator.simulate_proposals
        batch_lqr.py, batch_lqr_utils.py                          BatchLQRTracker, the velocity / curvature fits
        batch_kinematic_bicycle.py                                BatchKinematicBicycleModel
scorer.py scores the states; this file knows nothing about scenes (it imports only numpy).
"""
import math
from dataclasses import dataclass

import numpy as np

DT, N_STATES = 0.1, 41                        # 10 Hz; 41 simulated states (t = 0..4 s)
# the 11 columns of a state (pdm_planner/utils/pdm_enums.py StateIndex): rear-axle pose, body-frame velocity and
# acceleration, steering, yaw rate and yaw acceleration
X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACC = range(11)


@dataclass(frozen=True)
class TrackerConfig:
    """The constants of NAVSIM's BatchLQRTracker (batch_lqr.py) and BatchKinematicBicycleModel."""
    lqr_lon: tuple = (10.0, 1.0)                 # longitudinal LQR Q, R
    lqr_lat: tuple = (1.0, 10.0, 0.0, 1.0)       # lateral LQR Q (lateral error, heading error, steering), R
    horizon: int = 10                            # LQR tracking horizon (steps)
    fit_penalties: tuple = (1e-4, 1e-2, 1e-10)   # profile fits: jerk, curvature rate, initial curvature
    stopping: tuple = (0.5, 0.2)                 # stopping controller: P gain, engage below this speed (m/s)
    max_steering: float = math.pi / 3            # rad, bicycle model steering limit
    tau: tuple = (0.2, 0.05)                     # s, low-pass time constants of acceleration and steering


TRACKER = TrackerConfig()


def wrap(a):
    """NAVSIM's normalize_angle: the angle in [-pi, pi] via arctan2."""
    return np.arctan2(np.sin(a), np.cos(a))


def principal(a):
    """nuPlan's principal_value: the angle in [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def interpolate_poses(ego, traj):
    """(K, 8, 3) poses relative to the ego rear axle -> (K, 41, 3) poses in the cache frame at t = 0..4 s.

    pdm_score.transform_trajectory prepends the real initial pose at t = 0 (relative_to_absolute_poses maps the
    poses to the cache frame); get_trajectory_as_array samples nuPlan's InterpolatedTrajectory: x, y linear, the
    heading unwrapped then linear (scipy interp1d over microseconds), then principal_value."""
    c, s = math.cos(ego[2]), math.sin(ego[2])
    glob = np.stack([ego[0] + c * traj[..., 0] - s * traj[..., 1],
                     ego[1] + s * traj[..., 0] + c * traj[..., 1],
                     wrap(ego[2] + traj[..., 2])], -1)
    knots = np.concatenate([np.broadcast_to(ego[:3], (len(traj), 1, 3)), glob], axis=1)    # (K, 9, 3)
    knots[..., 2] = np.unwrap(knots[..., 2], axis=1)
    t_knot, t = np.arange(9) * 500000, np.arange(N_STATES) * 100000                   # microseconds
    hi = np.clip(np.searchsorted(t_knot, t, side="left"), 1, 8)
    lo = hi - 1
    slope = (knots[:, hi] - knots[:, lo]) / (t_knot[hi] - t_knot[lo])[:, None]
    out = slope * (t - t_knot[lo])[:, None] + knots[:, lo]                            # (K, 41, 3)
    out[..., 2] = principal(out[..., 2])
    return out


# ------------------------------------------------------------------------------------------------ reference profiles
def _velocity_fit_matrix(m=N_STATES - 1, dt=DT):
    """pinv(A^T A + jerk R^T R) of the velocity least squares (batch_lqr_utils). A^T A does not depend on the
    headings (cos^2 + sin^2 = 1): entry (j, k) = c_j c_k (m - max(j, k)), c_0 = dt, c_j = dt^2."""
    c, j = np.r_[dt, np.full(m - 1, dt * dt)], np.arange(m)
    ata = c[:, None] * c[None, :] * (m - np.maximum(j[:, None], j[None, :]))
    # nuPlan's banded "difference" matrix: its second assignment overwrites the first, leaving -I plus one +1 in the
    # last column, so the "jerk" penalty is in effect a penalty on the accelerations. Reproduced as is.
    r = np.zeros((m - 2, m))                                                    # columns: v0, a_0..a_{m-2}
    r[:, 1:m - 1] = -np.eye(m - 2)
    r[-1, -1] = 1.0
    return np.linalg.pinv(ata + TRACKER.fit_penalties[0] * r.T @ r), c


def _lateral_coefficients(hz=TRACKER.horizon):
    """With v_k = v + k*alpha (constant acceleration, k = 0..hz-1), every entry of NAVSIM's composed lateral system
    x_N = A x_0 + B u + g is a polynomial in (v, alpha) with these coefficients; g is linear in kappa_k as well."""
    k = np.arange(hz, dtype=np.float64)
    rest = hz - 1 - k                                                           # number of later steps
    later = np.array([k[i + 1:].sum() for i in range(hz)])                      # sum of the later step indices
    c1, c2, c3 = rest, k * rest + later, k * later                              # kappa_k weights of g
    poly = dict(a01=(hz, k.sum()),
                a02=(c1.sum(), c2.sum(), c3.sum()),
                b1=(rest.sum(), later.sum()),
                b0=((k * c1).sum(), (k * c2).sum(), (k * c3).sum()))
    return poly, np.stack([np.ones(hz), k, c1, c2, c3], axis=1)                 # (hz, 5) kappa weights


_VEL_PINV, _VEL_C = _velocity_fit_matrix()
_LAT, _LAT_KAPPA = _lateral_coefficients()


def _fit_profiles(poses):
    """Reference velocity and curvature profiles (K, 40) from the reference poses only (batch_lqr_utils
    get_velocity_curvature_profiles_with_derivatives_from_poses): regularised least squares of (v0, accelerations)
    and of (kappa0, curvature rates)."""
    dxy, h = np.diff(poses[..., :2], axis=1), poses[:, :-1, 2]                  # (K, 40, 2), (K, 40)
    u = np.cos(h) * dxy[..., 0] + np.sin(h) * dxy[..., 1]                       # displacement along the heading
    sol = (_VEL_C * np.cumsum(u[:, ::-1], axis=1)[:, ::-1]) @ _VEL_PINV.T       # A^T y -> (v0, a_0..a_38)
    v = sol[:, :1] + np.pad(np.cumsum(sol[:, 1:] * DT, axis=1), ((0, 0), (1, 0)))
    # Curvature: minimise sum (v_i dt k_i - dh_i)^2 + (lambda/dt^2) sum (k_i - k_{i-1})^2 + eps k_0^2 over the
    # profile k itself (same minimiser as NAVSIM's pinv over (k0, rates)); tridiagonal -> Thomas algorithm.
    w, mu, n = v * DT, TRACKER.fit_penalties[1] / DT ** 2, v.shape[1]
    diag, rhs = (w * w + 2 * mu).T, (w * wrap(np.diff(poses[..., 2], axis=1))).T   # (40, K): one row per step
    diag[0] += TRACKER.fit_penalties[2] - mu
    diag[-1] -= mu
    cp, dp, kappa = np.empty_like(diag), np.empty_like(diag), np.empty_like(diag)
    cp[0], dp[0] = -mu / diag[0], rhs[0] / diag[0]
    for i in range(1, n):
        den = diag[i] + mu * cp[i - 1]
        cp[i], dp[i] = -mu / den, (rhs[i] + mu * dp[i - 1]) / den
    kappa[-1] = dp[-1]
    for i in range(n - 2, -1, -1):
        kappa[i] = dp[i] - cp[i] * kappa[i + 1]
    return v, kappa.T


# ------------------------------------------------------------------------------------------------ tracking
def simulate_poses(ego, ref, wheel_base):
    """PDMSimulator.simulate_proposals: (K, 41, 3) reference poses -> (K, 41, 11) states. State 0 is the logged
    ego (7,) with steering, steering rate, yaw rate and yaw acceleration 0; then 40 steps of the batch LQR tracker
    (errors w.r.t. the reference pose at the current index) and the kinematic bicycle model (wheel base L)."""
    L, k, hz = wheel_base, len(ref), TRACKER.horizon
    (q0, q1, _, r_lat), (q_lon, r_lon) = TRACKER.lqr_lat, TRACKER.lqr_lon
    v_prof, kappa = _fit_profiles(ref)
    kappa = np.concatenate([kappa, np.repeat(kappa[:, -1:], hz, axis=1)], axis=1)
    # what does not depend on the tracked state, for all 40 steps at once, one row per step
    ref_x, ref_y = ref[:, :-1, 0].T.copy(), ref[:, :-1, 1].T.copy()             # (40, K)
    ref_h = ref[:, :-1, 2].T.copy()
    sin_r, cos_r = np.sin(ref_h), np.cos(ref_h)
    v_ref = v_prof[:, np.minimum(np.arange(N_STATES - 1) + hz, v_prof.shape[1] - 1)].T.copy()
    b_lon = hz * DT
    lon_gain = -1.0 / (b_lon * q_lon * b_lon + r_lon) * b_lon * q_lon          # one-step longitudinal LQR gain
    dt2_l, dt3_l = DT * DT / L, DT ** 3 / L
    keep_a, keep_d = DT / (DT + TRACKER.tau[0]), DT / (DT + TRACKER.tau[1])     # first-order lags
    x, y, h, v, a = (np.array(ego[i], np.float64).repeat(k) for i in (X, Y, HEADING, VX, AX))
    d, w, tan_d = np.zeros(k), np.zeros(k), np.zeros(k)
    columns = (X, Y, HEADING, VX, AX, STEER, STEER_RATE, YAW_RATE, YAW_ACC)
    out = []                                                                    # per step: the 9 columns
    for t in range(N_STATES - 1):
        hr = ref_h[t]
        e_lat = -(x - ref_x[t]) * sin_r[t] + (y - ref_y[t]) * cos_r[t]
        e_head = wrap(h - hr)
        # longitudinal: one-step LQR over the horizon, or the stopping P controller (batch_lqr._stopping_controller)
        stop = (v_ref[t] <= TRACKER.stopping[1]) & (v <= TRACKER.stopping[1])
        dv = v - v_ref[t]
        acc_cmd = np.where(stop, -TRACKER.stopping[0] * dv, lon_gain * dv)
        # lateral LQR (batch_lqr._lateral_lqr_controller) over the horizon, x_N = A x_0 + B u + g with
        # A_k = I + v_k dt E01 + v_k dt / L E12, in closed form (see _lateral_coefficients)
        al = acc_cmd * DT
        ks = kappa[:, t:t + hz] @ _LAT_KAPPA                                    # (K, 5) weighted curvature sums
        vv, va, aa = v * v, v * al, al * al
        a01 = DT * (_LAT["a01"][0] * v + _LAT["a01"][1] * al)
        a02 = dt2_l * (_LAT["a02"][0] * vv + _LAT["a02"][1] * va + _LAT["a02"][2] * aa)
        b0 = dt3_l * (_LAT["b0"][0] * vv + _LAT["b0"][1] * va + _LAT["b0"][2] * aa)
        b1 = dt2_l * (_LAT["b1"][0] * v + _LAT["b1"][1] * al)
        err0 = e_lat + a01 * e_head + a02 * d - DT * DT * (vv * ks[:, 2] + va * ks[:, 3] + aa * ks[:, 4])
        err1 = wrap(e_head + a01 / L * d - DT * (v * ks[:, 0] + al * ks[:, 1]))
        rate_cmd = np.where(stop, 0.0, -(b0 * q0 * err0 + b1 * q1 * err1) / (b0 * b0 * q0 + b1 * b1 * q1 + r_lat))
        # kinematic bicycle with first-order command delays; derivatives use the current v and steering
        a_new = keep_a * (acc_cmd - a) + a
        rate = (keep_d * ((DT * rate_cmd + d) - d) + d - d) / DT
        x, y = x + v * np.cos(h) * DT, y + v * np.sin(h) * DT
        h = principal(h + v * tan_d / L * DT)                                   # tan_d = tan(d) of the current d
        v = v + a_new * DT
        d = np.minimum(np.maximum(d + rate * DT, -TRACKER.max_steering), TRACKER.max_steering)
        tan_d = np.tan(d)
        w_new = v * tan_d / L
        out.append((x, y, h, v, a_new, d, rate, w_new, (w_new - w) / DT))
        a, w = a_new, w_new
    s = np.zeros((k, N_STATES, 11))
    s[:, 0, :7] = ego
    s[:, 1:, columns] = np.array(out).transpose(2, 0, 1)                        # (40, 9, K) -> (K, 40, 9)
    return s


def simulate(ego, trajectories, wheel_base):
    """(K, 8, 3) rear-axle poses at 0.5..4.0 s relative to the ego state (7,) -> (K, 41, 11) simulated states in the
    ego's frame. Rows are independent: a NaN row gives NaN states and leaves the others unchanged."""
    traj, ego = np.asarray(trajectories, np.float64), np.asarray(ego, np.float64)
    if traj.ndim != 3 or traj.shape[1:] != (8, 3):
        raise ValueError(f"trajectories: expected (K, 8, 3), got {traj.shape}")
    with np.errstate(all="ignore"):
        return simulate_poses(ego, interpolate_poses(ego, traj), float(wheel_base))
