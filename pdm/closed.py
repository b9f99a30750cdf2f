"""PDM-Closed, NAVSIM's reference planner (the EP normaliser of every score), and the constant-velocity forecast
it plans against.

    from pdm import closed
    candidates, forecast = closed.proposals(cache)     # 15 IDM proposals; scorer.pdm_closed scores them, keeps one

The forecast (forecast_cache) also gives the diagnosis NC / TTC against what t = 0 shows. The caches are
scorer.MetricCache objects (read by attribute, copied with dataclasses.replace).
"""
import math
from dataclasses import replace

import numpy as np

from pdm.metrics import AGENT_TYPES
from pdm.simulation import DT, wrap


def proposals(cache):
    """PDM-Closed's proposals (navsim/planning/simulation/planner/pdm_planner/pdm_closed_planner.py, simplified): 3
    paths (centerline, +-1 m) x IDM at 0.2..1.0 of the speed limit = 15 proposals (IDM: min gap 1 m, headway 1.5 s,
    a_max 1.5, b 3.0 as NAVSIM's BatchIDMPolicy); the lead is the nearest object present at t = 0 on the path, moved
    at constant velocity, or a red-light polygon (stopped). Returns the proposals (15, 8, 3) (poses at 0.5..4.0 s
    relative to the ego rear axle) and the constant-velocity forecast of the scene they are scored against
    (scorer.pdm_closed keeps the best)."""
    ego, cl = np.asarray(cache.ego, np.float64), np.asarray(cache.centerline, np.float64)
    front_length = cache.ego_rear_axle_to_center + cache.ego_length / 2     # rear axle -> front bumper
    forecast = forecast_cache(cache)
    b0 = forecast.obj_boxes[:, 0]                                            # (N, 7) objects at t = 0
    lights = [np.r_[p.mean(0), np.ptp(p, 0).max() / 2, 0, 0][None] for p in map(np.asarray,
                                                                             cache.red_light_polygons)]
    obs = np.concatenate([np.c_[b0[:, :2], np.maximum(b0[:, 3], b0[:, 4]) / 2, b0[:, 5:7]],  # x, y, r, vx, vy
                          [[1e9, 1e9, 0.0, 0.0, 0.0]]] + lights)             # sentinel: never on the path
    frac, plans, heading = np.array([0.2, 0.4, 0.6, 0.8, 1.0])[:, None], [], np.unwrap(cl[:, 2])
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
            plans.append(_to_relative(ego, pose))
    return np.array(plans), forecast                                     # (15, 8, 3)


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


def forecast_cache(cache, moving: bool = True):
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
