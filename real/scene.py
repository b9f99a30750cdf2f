"""One sample, and what every real-log source shares to make it: the recording cars (VEHICLES), the constants
of a sample (SPEED_LIMIT, RADIUS, HIST / FUT / KEY), LogFormatError, the geometry of world-frame poses, the restricted
unpickler, and make_scene: world-frame parts (ego poses, object boxes, a map dict of the surroundings) -> data.Scene,
the rear-axle frame of NAVSIM's samples (navsim/common/dataclasses.py). real/av2.py, real/nuscenes.py and
real/openscene.py build on it; real/logs.py gathers them into sources and caches.

    from real import scene
    scene.make_scene(token, "av2", poses, vel, acc, None, objects, road_map, cfg, route_xy, vehicle="av2")
"""
import pickle

import cv2
import numpy as np
from matplotlib.path import Path as MplPath

import scorer
import world
from data import Scene
from scorer import MetricCache


def ego_car(length, width, rear_axle_to_center, wheel_base):
    """MetricCache.ego_* fields of a car (m)."""
    return dict(ego_length=length, ego_width=width, ego_rear_axle_to_center=rear_axle_to_center,
                ego_wheel_base=wheel_base)


# The car that recorded each source, scored as the ego (MetricCache.ego_*). AV2 files have no ego size and
# ScenarioNet swaps the ego's length and width, so neither is read (docs/real-data.md, "Quirks handled").
VEHICLES = {"av2": ego_car(4.869, 1.852, 1.339, 2.850),       # Ford Fusion Hybrid, py123d estimate
            "nuscenes": ego_car(4.084, 1.730, 1.385, 2.588),  # Renault Zoe, py123d estimate
            "navsim": {}}                                     # nuPlan's Pacifica: the MetricCache defaults
SPEED_LIMIT = 15.0      # m/s: no speed limits in these maps -> NAVSIM's PDM-Closed fallback_target_velocity
RADIUS = 100.0          # m: objects and map kept around the ego (NAVSIM's metric cache map_radius)
HIST, FUT, KEY = 4, 8, 11   # history poses (incl. now), expert poses, object keyframes


class LogFormatError(ValueError):
    """A malformed log or export file; the message (one line) names the file and, where it applies, the frame."""


def one_line(e) -> str:
    """'Type: first line of the message' of an exception, for one-line errors."""
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0][:200]}" if msg else type(e).__name__


# ----------------------------------------------------------------------------- geometry

def wrap(a):
    """Angles to [-pi, pi]."""
    return np.arctan2(np.sin(a), np.cos(a))


def quat_yaw(q):
    """Yaw of unit quaternions (..., 4) scalar first (w, x, y, z): pyquaternion yaw_pitch_roll[0]."""
    w, x, y, z = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_matrix(q):
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) scalar first."""
    w, x, y, z = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def rotate(v, angle):
    """Vectors (..., 2) rotated by angle (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def to_global(xyh, pose):
    """Local poses (..., 2|3) in the frame of `pose` (x, y, heading) -> world (inverse of world.to_local)."""
    xy = pose[:2] + rotate(xyh[..., :2], pose[2])
    return np.concatenate([xy, wrap(xyh[..., 2:3] + pose[2])], -1) if xyh.shape[-1] > 2 else xy


def ego_status(p_prev, p0, p_next, dt=0.5):
    """Body-frame velocity and acceleration at p0 from central differences of world poses 0.5 s apart: the real logs
    have no measured ego dynamics (NAVSIM's have ego_dynamic_state); central = the unbiased instantaneous estimate."""
    v = (p_next[:2] - p_prev[:2]) / (2 * dt)
    a = (p_next[:2] - 2 * p0[:2] + p_prev[:2]) / dt ** 2
    return rotate(v, -p0[2]), rotate(a, -p0[2])


def track_velocity(t, xy, span=5):
    """(n, 2) world velocities of a track from central differences over +-span samples (shrunk at the ends)."""
    k = np.arange(len(t))
    a, b = np.maximum(k - span, 0), np.minimum(k + span, len(t) - 1)
    return np.where((b > a)[:, None], (xy[b] - xy[a]) / np.where(b > a, t[b] - t[a], 1.0)[:, None], 0.0)


def thin_path(xy, step=0.5):
    """Keep points at least `step` apart (removes the standstill jitter that would zig-zag a resampled path)."""
    keep = [0]
    for k in range(1, len(xy)):
        if np.hypot(*(xy[k] - xy[keep[-1]])) >= step:
            keep.append(k)
    return xy[keep]


def near(poly, pose, r=RADIUS + 20):
    """True when the bounding box of a polygon / polyline (P, 2+) comes within r of the pose."""
    gap = np.maximum(0, np.maximum(poly[:, :2].min(0) - pose[:2], pose[:2] - poly[:, :2].max(0)))
    return np.hypot(*gap) < r


# ----------------------------------------------------------------------------- one sample

def make_scene(token, family, poses, vel, acc, command, objects, road_map, cfg, route_xy=None, reference=None,
               camera=None, vehicle="navsim"):
    """Assemble a data.Scene from world-frame parts. poses: (12, 3) ego rear-axle poses at -1.5..4.0 s (index 3 =
    now); vel, acc: (2,) body frame; command: (4,) one-hot, or None -> NAVSIM's rule on the centerline; objects:
    [(track, type, boxes (11, 7) world x, y, heading, length, width, vx, vy, present (11,))]; road_map: map dict
    (_map_dict); route_xy: (P, 2) the ego's logged path, the route when the map has none; reference: (8, 3) local
    PDM-Closed poses (NAVSIM's metric cache), else scorer.pdm_closed; vehicle: the ego car (VEHICLES key)."""
    p0 = poses[HIST - 1]

    def loc(a):
        return world.to_local(np.asarray(a, np.float64), p0)

    tokens, types, boxes, present = [], [], [], []
    for track, typ, b, pr in objects:                               # objects within 100 m at some keyframe
        if pr.any() and np.hypot(*(b[pr, :2] - p0[:2]).T).min() <= RADIUS:
            lb = np.c_[loc(b[:, :3]), b[:, 3:5], rotate(b[:, 5:7], -p0[2])] * pr[:, None]
            tokens.append(str(track))
            types.append(typ)
            boxes.append(lb)
            present.append(pr)

    def keep(polys):
        return [i for i, p in enumerate(polys) if near(np.asarray(p), p0)]

    di, li = keep(road_map["drivable"]), keep(road_map["lanes"])
    if road_map["even_odd"] and di:    # one polygon whose other rings are holes: the crossing parity = even-odd rule
        drivable = [loc(road_map["drivable"][di[0]])]
        holes = [[loc(road_map["drivable"][i]) for i in di[1:]]]
        dtypes = [road_map["drivable_types"][di[0]]]
    else:
        drivable, dtypes = [loc(road_map["drivable"][i]) for i in di], [road_map["drivable_types"][i] for i in di]
        holes = [[loc(h) for h in road_map["drivable_holes"][i]] for i in di] if road_map["drivable_holes"] else []
    lane_ids = [road_map["lane_ids"][i] for i in li]
    if road_map["centerline"] is not None:
        centerline, route_ids = loc(road_map["centerline"]), set(road_map["route_lane_ids"])
    else:
        centerline, route_ids = route_centerline(route_xy, p0), route_lanes(road_map, route_xy, li)
    cache = MetricCache(ego=np.r_[0.0, 0.0, 0.0, vel, acc], obj_tokens=tokens, obj_types=types,
                        obj_boxes=np.array(boxes, np.float64).reshape(-1, KEY, 7),
                        obj_present=np.array(present, bool).reshape(-1, KEY), drivable_polygons=drivable,
                        drivable_types=dtypes, drivable_holes=holes,
                        lane_polygons=[loc(road_map["lanes"][i]) for i in li], lane_ids=lane_ids,
                        route_lane_ids=[i for i in lane_ids if i in route_ids], centerline=centerline,
                        speed_limit=road_map.get("speed_limit") or SPEED_LIMIT, **VEHICLES[vehicle],
                        red_light_polygons=[loc(p) for p in road_map.get("red_lights", [])]).validate()
    cache.reference = np.asarray(reference, np.float64) if reference is not None else scorer.pdm_closed(cache)
    command = np.asarray(command, np.float32) if command is not None else world.driving_command(centerline)
    return Scene(token, family, loc(poses[:HIST]), np.asarray(vel, np.float64), np.asarray(acc, np.float64),
                 command, loc(poses[HIST:HIST + FUT]), camera, render_bev(road_map, p0, cache, cfg), cache, False)


def route_centerline(route_xy, p0, before=30.0, after=200.0):
    """Route centerline (C, 3) at 1 m in the local frame: the ego's logged path (the logs have no route), extended
    straight at both ends and cut to [-before, +after] m of arc around the ego. A parked ego gets a straight line."""
    xy = thin_path(np.asarray(route_xy, np.float64)[:, :2])
    if len(xy) < 3:
        xy = p0[:2] + np.outer(np.arange(-1.0, 2.0), [np.cos(p0[2]), np.sin(p0[2])])
    path = world.extend(world.resample(xy), int(before) + 50, int(after) + 50)
    arc = np.r_[0, np.cumsum(np.hypot(*np.diff(path[:, :2], axis=0).T))]
    s0 = arc[np.argmin(np.hypot(*(path[:, :2] - p0[:2]).T))]
    return world.to_local(path[(arc >= s0 - before) & (arc <= s0 + after)], p0)


def route_lanes(road_map, route_xy, idx, max_angle=np.pi / 3):
    """On-route lanes: lane polygons holding points of the ego's logged path while heading the same way (< 60 deg)."""
    xy = thin_path(np.asarray(route_xy, np.float64)[:, :2])
    xy = world.resample(xy) if len(xy) > 2 else np.zeros((0, 3))          # a parked ego has no route

    def on_route(i):
        p, cl = xy[MplPath(road_map["lanes"][i][:, :2]).contains_points(xy[:, :2])], road_map["lane_centers"][i]
        j = np.argmin(np.hypot(cl[None, :, 0] - p[:, None, 0], cl[None, :, 1] - p[:, None, 1]), axis=1)  # (n,)
        return bool(np.any(np.abs(wrap(cl[j, 2] - p[:, 2])) < max_angle))

    return {road_map["lane_ids"][i] for i in idx if len(xy) and on_route(i)}


def render_bev(road_map, p0, cache, cfg):
    """world.render_bev on the local map: road = lane polygons, plus (maps with polygon-less lanes) the drivable area."""
    Hb, Wb = cfg.bev_hw

    def sel(polys):
        return [world.to_local(np.asarray(p, np.float64)[:, :2], p0) for p in polys
                if near(np.asarray(p), p0, np.hypot(Hb, Wb / 2) * cfg.bev_res + 10)]

    now = cache.obj_present[:, 0]
    bev = world.render_bev(sel(road_map["lanes"]), sel(road_map["intersections"]), sel(road_map["walkways"]),
                           sel(road_map["lane_centers"]), cache.obj_boxes[now, 0],
                           [t for t, p in zip(cache.obj_types, now) if p], cfg.bev_hw, cfg.bev_res)
    if road_map["road_from_drivable"]:
        def px(p):                                                   # local metres -> BEV pixels, 3 fraction bits
            return np.round(np.clip(np.stack([p[:, 1] / cfg.bev_res + Wb / 2, p[:, 0] / cfg.bev_res], 1), -1e4, 1e4)
                            * 8).astype(np.int32)
        rings = [px(p) for p in sel(road_map["drivable"] + sum(road_map["drivable_holes"], []))]
        mask = np.zeros((Hb, Wb), np.uint8)
        for group in ([rings] if road_map["even_odd"] else [[r] for r in rings]) if rings else []:
            cv2.fillPoly(mask, group, 1, shift=3)       # even-odd: one call over all rings, so holes stay empty
        bev[(bev == 0) & (mask == 1)] = 1
    return bev


def _map_dict(**kw):
    """World map parts: drivable rings + drivable_types [+ drivable_holes | even_odd], lanes (polygons) + lane_ids +
    lane_centers ((P, 3) per lane; extra ones after them: centreline-only lanes), [intersections, walkways, a given
    route's centerline (C, 3) + route_lane_ids, speed_limit, red_lights], road_from_drivable (BEV road class)."""
    return {**dict(drivable_holes=[], even_odd=False, intersections=[], walkways=[], centerline=None, route_lane_ids=[],
                   road_from_drivable=False), **kw}


def lane_center(left, right, n=None):
    """Centreline (n, 3) of a lane from its two boundaries resampled by arc length (what av2.map does)."""
    def at(p, u):
        d = np.r_[0, np.cumsum(np.hypot(*np.diff(p[:, :2], axis=0).T))]
        return np.stack([np.interp(u * d[-1], d, p[:, 0]), np.interp(u * d[-1], d, p[:, 1])], 1)

    u = np.linspace(0, 1, n or max(len(left), len(right), 2))
    c = (at(left, u) + at(right, u)) / 2
    return np.c_[c, np.arctan2(np.gradient(c[:, 1]), np.gradient(c[:, 0]))]


# ----------------------------------------------------------------------------- restricted unpickling

NUMPY_GLOBALS = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
                 ("numpy", "ndarray"), ("numpy", "dtype")}
NUMPY_2 = int(np.__version__.split(".")[0]) >= 2


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only an allow-list of globals (numpy arrays), so a foreign pickle cannot run code."""
    allowed = NUMPY_GLOBALS

    def find_class(self, module, name):
        if (module, name) not in self.allowed:
            raise pickle.UnpicklingError(f"blocked global {module}.{name} (allowed: numpy arrays only)")
        if NUMPY_2 and module.startswith("numpy.core."):      # numpy 1.x pickles; numpy 2 keeps them in numpy._core
            module = "numpy._core." + module[len("numpy.core."):]
        return getattr(__import__(module, fromlist=[name]), name)


def safe_load(path, allowed=NUMPY_GLOBALS):
    """pickle.load with RestrictedUnpickler and this allow-list."""
    with open(path, "rb") as f:
        return type("Unpickler", (RestrictedUnpickler,), dict(allowed=allowed))(f).load()
