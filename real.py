"""Readers that turn real logs (NAVSIM OpenScene, Argoverse 2, nuScenes via ScenarioNet) into data.Scene, so every
later stage runs on them unchanged. A reader only: the caches are written through data.CacheWriter, and the tables
and figures on these logs come from `python evaluate.py --source real`.

    real.load_source("real", "../shared/real", cfg=data.DataConfig(image_hw=None))   # 178 Scenes (AV2 + nuScenes)
    real.build_cache("real", "../shared/real", cfg, n_anchors=256)                   # ... as a dataset cache

Samples follow NAVSIM (navsim/common/dataclasses.py, navsim/common/dataloader.py): rear-axle frame at the current
pose, 4 history poses (-1.5..0 s), 8 expert poses (0.5..4.0 s), object keyframes at 0..5 s (2 Hz) for
scorer.MetricCache, world.render_bev's BEV raster.
- "navsim": OpenScene log pickles, 14-frame SceneFilter windows, token = frame 3; the map from the nuPlan map API or
  NAVSIM's metric cache, both needing the devkits (never a silent fallback).
- "av2", "nuscenes", "real" (both): ../shared/real (its README.md describes the files), bev input only, a sample
  every 0.5 s where 1.5 s of history and 5 s of future exist; no devkit (pyarrow for AV2's feather files).
"""
import json
import os
import pickle
import time
from pathlib import Path
from typing import Dict, List, Optional

import cv2
import numpy as np
from matplotlib.path import Path as MplPath

import data
import scorer
import world as world_lib  # 'world' names the map dicts below
from data import DataConfig, Scene
from scorer import MetricCache


def ego_car(length, width, rear_axle_to_center, wheel_base):
    """MetricCache.ego_* fields of a car (m)."""
    return dict(ego_length=length, ego_width=width, ego_rear_axle_to_center=rear_axle_to_center,
                ego_wheel_base=wheel_base)


# The car that recorded each source, scored as the ego (MetricCache.ego_*). AV2 files have no ego size and
# ScenarioNet swaps the ego's length and width, so neither is read (README, "Real data": ego car).
VEHICLES = {"av2": ego_car(4.869, 1.852, 1.339, 2.850),       # Ford Fusion Hybrid, py123d estimate
            "nuscenes": ego_car(4.084, 1.730, 1.385, 2.588),  # Renault Zoe, py123d estimate
            "navsim": {}}                                     # nuPlan's Pacifica: the MetricCache defaults
# AV2 categories -> NAVSIM object types; other AV2 classes (SIGN, STOP_SIGN, DOG, ANIMAL, ...) -> generic_object
AV2_TYPES = {**{k: "vehicle" for k in ("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "SCHOOL_BUS", "ARTICULATED_BUS",
                                         "TRUCK", "BOX_TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER", "RAILED_VEHICLE")},
             **{k: "pedestrian" for k in ("PEDESTRIAN", "STROLLER", "WHEELCHAIR", "OFFICIAL_SIGNALER")},
             **{k: "bicycle" for k in ("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE",
                                       "WHEELED_RIDER")},
             **{k: "czone_sign" for k in ("MESSAGE_BOARD_TRAILER", "MOBILE_PEDESTRIAN_SIGN", "TRAFFIC_LIGHT_TRAILER")},
             "CONSTRUCTION_CONE": "traffic_cone", "BOLLARD": "barrier", "CONSTRUCTION_BARREL": "barrier"}
SN_TYPES = {"VEHICLE": "vehicle", "PEDESTRIAN": "pedestrian", "CYCLIST": "bicycle", "TRAFFIC_CONE": "traffic_cone",
            "TRAFFIC_BARRIER": "barrier"}
SPEED_LIMIT = 15.0      # m/s: no speed limits in these maps -> NAVSIM's PDM-Closed fallback_target_velocity
RADIUS = 100.0          # m: objects and map kept around the ego (NAVSIM's metric cache map_radius)
HIST, FUT, KEY = 4, 8, 11   # history poses (incl. now), expert poses, object keyframes
CONVERSION = 2              # version of these readers: a cache converted by another version is converted again
INSTALL_NAVSIM = ("pip install nuplan-devkit (v1.2) and navsim (v1.1, github.com/autonomousvision/navsim) and set "
                  "NUPLAN_MAPS_ROOT, or pass a NAVSIM metric cache (--navsim_metric_cache)")


class LogFormatError(ValueError):
    """A malformed log; the message names the log file and the frame."""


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
    """Local poses (..., 2|3) in the frame of `pose` (x, y, heading) -> world (inverse of world_lib.to_local)."""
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

def make_scene(token, family, poses, vel, acc, command, objects, world, cfg, route_xy=None, reference=None,
               camera=None, vehicle="navsim"):
    """Assemble a data.Scene from world-frame parts. poses: (12, 3) ego rear-axle poses at -1.5..4.0 s (index 3 =
    now); vel, acc: (2,) body frame; command: (4,) one-hot, or None -> NAVSIM's rule on the centerline; objects:
    [(track, type, boxes (11, 7) world x, y, heading, length, width, vx, vy, present (11,))]; world: map dict
    (_map_dict); route_xy: (P, 2) the ego's logged path, the route when the map has none; reference: (8, 3) local
    PDM-Closed poses (NAVSIM's metric cache), else scorer.pdm_closed; vehicle: the ego car (VEHICLES key)."""
    p0 = poses[HIST - 1]

    def loc(a):
        return world_lib.to_local(np.asarray(a, np.float64), p0)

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

    di, li = keep(world["drivable"]), keep(world["lanes"])
    if world["even_odd"] and di:    # one polygon whose other rings are holes: the crossing parity = even-odd rule
        drivable = [loc(world["drivable"][di[0]])]
        holes = [[loc(world["drivable"][i]) for i in di[1:]]]
        dtypes = [world["drivable_types"][di[0]]]
    else:
        drivable, dtypes = [loc(world["drivable"][i]) for i in di], [world["drivable_types"][i] for i in di]
        holes = [[loc(h) for h in world["drivable_holes"][i]] for i in di] if world["drivable_holes"] else []
    lane_ids = [world["lane_ids"][i] for i in li]
    if world["centerline"] is not None:
        centerline, route_ids = loc(world["centerline"]), set(world["route_lane_ids"])
    else:
        centerline, route_ids = route_centerline(route_xy, p0), route_lanes(world, route_xy, li)
    cache = MetricCache(ego=np.r_[0.0, 0.0, 0.0, vel, acc], obj_tokens=tokens, obj_types=types,
                        obj_boxes=np.array(boxes, np.float64).reshape(-1, KEY, 7),
                        obj_present=np.array(present, bool).reshape(-1, KEY), drivable_polygons=drivable,
                        drivable_types=dtypes, drivable_holes=holes,
                        lane_polygons=[loc(world["lanes"][i]) for i in li], lane_ids=lane_ids,
                        route_lane_ids=[i for i in lane_ids if i in route_ids], centerline=centerline,
                        speed_limit=world.get("speed_limit") or SPEED_LIMIT, **VEHICLES[vehicle],
                        red_light_polygons=[loc(p) for p in world.get("red_lights", [])]).validate()
    cache.reference = np.asarray(reference, np.float64) if reference is not None else scorer.pdm_closed(cache)
    command = np.asarray(command, np.float32) if command is not None else world_lib.driving_command(centerline)
    return Scene(token, family, loc(poses[:HIST]), np.asarray(vel, np.float64), np.asarray(acc, np.float64),
                 command, loc(poses[HIST:HIST + FUT]), camera, render_bev(world, p0, cache, cfg), cache, False)


def route_centerline(route_xy, p0, before=30.0, after=200.0):
    """Route centerline (C, 3) at 1 m in the local frame: the ego's logged path (the logs have no route), extended
    straight at both ends and cut to [-before, +after] m of arc around the ego. A parked ego gets a straight line."""
    xy = thin_path(np.asarray(route_xy, np.float64)[:, :2])
    if len(xy) < 3:
        xy = p0[:2] + np.outer(np.arange(-1.0, 2.0), [np.cos(p0[2]), np.sin(p0[2])])
    path = world_lib.extend(world_lib.resample(xy), int(before) + 50, int(after) + 50)
    arc = np.r_[0, np.cumsum(np.hypot(*np.diff(path[:, :2], axis=0).T))]
    s0 = arc[np.argmin(np.hypot(*(path[:, :2] - p0[:2]).T))]
    return world_lib.to_local(path[(arc >= s0 - before) & (arc <= s0 + after)], p0)


def route_lanes(world, route_xy, idx, max_angle=np.pi / 3):
    """On-route lanes: lane polygons holding points of the ego's logged path while heading the same way (< 60 deg)."""
    xy = thin_path(np.asarray(route_xy, np.float64)[:, :2])
    xy = world_lib.resample(xy) if len(xy) > 2 else np.zeros((0, 3))          # a parked ego has no route

    def on_route(i):
        p, cl = xy[MplPath(world["lanes"][i][:, :2]).contains_points(xy[:, :2])], world["lane_centers"][i]
        j = np.argmin(np.hypot(cl[None, :, 0] - p[:, None, 0], cl[None, :, 1] - p[:, None, 1]), axis=1)  # (n,)
        return bool(np.any(np.abs(wrap(cl[j, 2] - p[:, 2])) < max_angle))

    return {world["lane_ids"][i] for i in idx if len(xy) and on_route(i)}


def render_bev(world, p0, cache, cfg):
    """world.render_bev on the local map: road = lane polygons, plus (maps with polygon-less lanes) the drivable area."""
    Hb, Wb = cfg.bev_hw

    def sel(polys):
        return [world_lib.to_local(np.asarray(p, np.float64)[:, :2], p0) for p in polys
                if near(np.asarray(p), p0, np.hypot(Hb, Wb / 2) * cfg.bev_res + 10)]

    now = cache.obj_present[:, 0]
    bev = world_lib.render_bev(sel(world["lanes"]), sel(world["intersections"]), sel(world["walkways"]),
                               sel(world["lane_centers"]), cache.obj_boxes[now, 0],
                               [t for t, p in zip(cache.obj_types, now) if p], cfg.bev_hw, cfg.bev_res)
    if world["road_from_drivable"]:
        def px(p):                                                   # local metres -> BEV pixels, 3 fraction bits
            return np.round(np.clip(np.stack([p[:, 1] / cfg.bev_res + Wb / 2, p[:, 0] / cfg.bev_res], 1), -1e4, 1e4)
                            * 8).astype(np.int32)
        rings = [px(p) for p in sel(world["drivable"] + sum(world["drivable_holes"], []))]
        mask = np.zeros((Hb, Wb), np.uint8)
        for group in ([rings] if world["even_odd"] else [[r] for r in rings]) if rings else []:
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


# ----------------------------------------------------------------------------- Argoverse 2

def load_av2(log_dir, cfg: DataConfig) -> List[Scene]:
    """One AV2 sensor log (annotations.feather, city_SE3_egovehicle.feather, map/log_map_archive_*.json) -> Scenes
    at sweeps 15, 20, ... (0.5 s) while 5 s of future sweeps exist. City frame; pose origin = rear axle."""
    try:
        import pyarrow.feather as feather
    except ImportError:
        raise RuntimeError("reading Argoverse 2 feather files needs pyarrow: pip install pyarrow") from None
    log_dir = Path(log_dir)

    def read(f):
        return {k: np.asarray(v) for k, v in feather.read_table(log_dir / f).to_pydict().items()}

    ann, pose = read("annotations.feather"), read("city_SE3_egovehicle.feather")
    pose = {k: v[np.argsort(pose["timestamp_ns"], kind="stable")] for k, v in pose.items()}
    keep = np.r_[True, np.diff(pose["timestamp_ns"]) > 1000]     # the pose table repeats rows 1-13 ns apart
    tp = pose["timestamp_ns"][keep]
    q_ego = np.stack([pose[k][keep] for k in ("qw", "qx", "qy", "qz")], 1)
    t_ego = np.stack([pose[k][keep] for k in ("tx_m", "ty_m", "tz_m")], 1)
    yaw = np.unwrap(quat_yaw(q_ego))

    def at(t):
        return np.stack([np.interp(t, tp, t_ego[:, 0]), np.interp(t, tp, t_ego[:, 1]), wrap(np.interp(t, tp, yaw))],
                        -1)

    # boxes: ego frame of their own sweep -> city in full SE(3) (roll / pitch are not 0); exact pose rows
    ts, cat, uuid = ann["timestamp_ns"], ann["category"], ann["track_uuid"]
    row = np.minimum(np.searchsorted(tp, ts), len(tp) - 1)
    if not np.all(tp[row] == ts):
        raise LogFormatError(f"{log_dir}: a sweep timestamp has no exact row in city_SE3_egovehicle.feather")
    R_ego = quat_matrix(q_ego[row])
    p = np.einsum("nij,nj->ni", R_ego, np.stack([ann[k] for k in ("tx_m", "ty_m", "tz_m")], 1)) + t_ego[row]
    R = R_ego @ quat_matrix(np.stack([ann[k] for k in ("qw", "qx", "qy", "qz")], 1))
    box = np.c_[p[:, :2], np.arctan2(R[:, 1, 0], R[:, 0, 0]), ann["length_m"], ann["width_m"], np.zeros((len(ts), 2))]
    sweeps, tracks = np.unique(ts), {}
    for uid in dict.fromkeys(uuid[cat != "EGO_VEHICLE"]):
        m = np.flatnonzero(uuid == uid)
        m = m[np.argsort(ts[m])]
        box[m, 5:7] = track_velocity(ts[m] * 1e-9, box[m, :2])
        tracks[uid] = (AV2_TYPES.get(cat[m[0]], "generic_object"), dict(zip(np.searchsorted(sweeps, ts[m]), box[m])))
    world = av2_map(next(iter(sorted((log_dir / "map").glob("log_map_archive_*.json")))))
    route, scenes = at(tp[(tp >= sweeps[0]) & (tp <= sweeps[-1])])[:, :2], []
    for i in range(15, len(sweeps) - 50, 5):
        poses = at(sweeps[i] + 5e8 * np.arange(-3, FUT + 1))          # exact 0.5 s spacing from the pose table
        objects = [(uid, typ, np.array([rows.get(i + 5 * j, np.zeros(7)) for j in range(KEY)]),
                    np.array([i + 5 * j in rows for j in range(KEY)])) for uid, (typ, rows) in tracks.items()]
        scenes.append(make_scene(f"av2-{log_dir.name[:8]}-{i:03d}", "av2", poses, *ego_status(*poses[2:5]), None,
                                 objects, world, cfg, route, vehicle="av2"))
    return scenes


def av2_map(path) -> dict:
    """AV2 map archive (city frame): drivable areas (open rings -> polygons), lane segments (left + reversed right
    boundary; BIKE lanes left out, nuPlan has none), intersection lanes also as INTERSECTION polygons (TTC's junction
    rule; they lie inside the drivable area), centrelines = averaged boundaries."""
    m = json.loads(Path(path).read_text())

    def xy(pts):
        return np.array([[q["x"], q["y"]] for q in pts], np.float64)

    drivable = [xy(a["area_boundary"]) for a in m["drivable_areas"].values()]
    lanes, ids, centers, inters = [], [], [], []
    for seg in m["lane_segments"].values():
        if seg["lane_type"] == "BIKE":
            continue
        left, right = xy(seg["left_lane_boundary"]), xy(seg["right_lane_boundary"])
        lanes.append(np.concatenate([left, right[::-1]]))
        ids.append(str(seg["id"]))
        centers.append(lane_center(left, right))
        if seg["is_intersection"]:
            inters.append(lanes[-1])
    return _map_dict(drivable=drivable + inters,
                     drivable_types=["DRIVABLE_AREA"] * len(drivable) + ["INTERSECTION"] * len(inters), lanes=lanes,
                     lane_ids=ids, lane_centers=centers, intersections=inters, road_from_drivable=True)


# ----------------------------------------------------------------------------- ScenarioNet (nuScenes)

NUMPY_GLOBALS = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
                 ("numpy", "ndarray"), ("numpy", "dtype")}
OPENSCENE_GLOBALS = NUMPY_GLOBALS | {("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar")}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only an allow-list of globals (numpy arrays), so a foreign pickle cannot run code."""
    allowed = NUMPY_GLOBALS

    def find_class(self, module, name):
        if (module, name) not in self.allowed:
            raise pickle.UnpicklingError(f"blocked global {module}.{name} (allowed: numpy arrays only)")
        return getattr(__import__(module, fromlist=[name]), name)


def safe_load(path, allowed=NUMPY_GLOBALS):
    """pickle.load with RestrictedUnpickler and this allow-list."""
    with open(path, "rb") as f:
        return type("Unpickler", (RestrictedUnpickler,), dict(allowed=allowed))(f).load()


def load_scenarionet(path, cfg: DataConfig) -> List[Scene]:
    """One ScenarioNet scenario pickle (nuScenes converter of May 2023) -> Scenes at steps 15, 20, ... (keyframes,
    the 10 Hz steps at 0 mod 5 are nuScenes' annotated 2 Hz samples, the others interpolated) while 5 s of future
    exist and the ego track is CAN-based."""
    sd = safe_load(path)
    sdc, T, ts = sd["metadata"]["sdc_id"], int(sd["length"]), np.asarray(sd["metadata"]["ts"], np.float64)
    ego = np.c_[sd["tracks"][sdc]["state"]["position"][:, :2], sd["tracks"][sdc]["state"]["heading"]]
    # the last CAN-less ego steps fall back to keyframe interpolation and jump backwards: the log ends there
    forward = np.einsum("ni,ni->n", np.diff(ego[:, :2], axis=0), np.c_[np.cos(ego[:-1, 2]), np.sin(ego[:-1, 2])])
    back = np.flatnonzero(forward < -0.2)
    end, tracks = int(back[0]) + 1 if len(back) else T, []
    for tid, tr in ((k, v) for k, v in sd["tracks"].items() if k != sdc):
        st, valid = tr["state"], tr["state"]["valid"] > 0.5            # sizes are 0 where valid = 0
        b = np.c_[st["position"][:, :2], st["heading"], st["length"][:, 0], st["width"][:, 0], np.zeros((T, 2))]
        if valid.any():                                                # the file's velocity is 0 next to gaps
            b[valid, 5:7] = track_velocity(ts[valid], b[valid, :2])
            tracks.append((tid, SN_TYPES.get(tr["type"], "generic_object"), b, valid))
    world = scenarionet_map(sd["map_features"])
    return [make_scene(f"nus-{sd['id']}-{i:03d}", "nuscenes", ego[i - 15:i + 41:5], *ego_status(*ego[i - 5:i + 6:5]),
                       None, [(tid, typ, b[i:i + 51:5], v[i:i + 51:5]) for tid, typ, b, v in tracks], world, cfg,
                       ego[:end, :2], vehicle="nuscenes") for i in range(15, end - 50, 5)]


def scenarionet_map(features) -> dict:
    """ScenarioNet map features: drivable = even-odd area of the `boundary_*` rings (road_segment + road_block; the
    lane polygons cover only 54-100 % of the expert's path); lanes = LANE_SURFACE_STREET polygons
    (nuScenes lanes; lane connectors have none, so they appear only as BEV centrelines); polyline column 3 is yaw."""
    rings, lanes, ids, centers, extra = [], [], [], [], []
    for fid, f in features.items():
        pl = np.asarray(f["polyline"], np.float64)
        if str(fid).startswith("boundary_"):
            rings.append(pl[:, :2])
        elif f["type"] == "LANE_SURFACE_STREET":
            c = np.c_[pl[:, :2], pl[:, 2]] if pl.shape[1] >= 3 else lane_center(pl, pl)
            poly = np.asarray(f.get("polygon", []), np.float64).reshape(-1, 2)
            if len(poly) >= 3:
                lanes.append(poly)
                ids.append(str(fid))
                centers.append(c)
            else:
                extra.append(c)
    return _map_dict(drivable=rings, drivable_types=["DRIVABLE_AREA"] * len(rings), even_odd=True, lanes=lanes,
                     lane_ids=ids, lane_centers=centers + extra, road_from_drivable=True)


# ----------------------------------------------------------------------------- NAVSIM OpenScene

FRAME_KEYS = {"token": None, "timestamp": None, "log_name": None, "map_location": None, "roadblock_ids": None,
              "ego2global_translation": (3,), "ego2global_rotation": (4,), "ego_dynamic_state": (4,),
              "driving_command": (4,)}
ANN_KEYS = {"gt_names": (None,), "gt_boxes": (None, 7), "gt_velocity_3d": (None, 3), "track_tokens": (None,)}
NAVSIM_TYPES = set(scorer.OBJECT_TYPES)          # NAVSIM names; "ego" and unknown names are not scored objects


def check_log(frames, log) -> List[dict]:
    """Raise LogFormatError naming the log and frame for a missing key, a wrong shape or a frame gap (2 Hz)."""
    if not isinstance(frames, list) or not frames or not all(isinstance(f, dict) for f in frames):
        raise LogFormatError(f"{log}: expected a non-empty list of per-frame dicts")
    for i, f in enumerate(frames):
        where = f"{log} frame {i} (token {f.get('token', '?')})"
        keys = [(k, f, s) for k, s in FRAME_KEYS.items()] + [("anns." + k, f["anns"], s) for k, s in ANN_KEYS.items()
                                                               if isinstance(f.get("anns"), dict)]
        for key, d, shape in keys:
            if key.split(".")[-1] not in d:
                raise LogFormatError(f"{where}: missing key {key!r}")
            a = np.asarray(d[key.split(".")[-1]])
            n = len(f["anns"]["gt_names"]) if key.startswith("anns.") else 0
            want = shape and tuple(n if x is None else x for x in shape)
            if shape and (a.shape != want or (a.dtype.kind in "fc" and not np.all(np.isfinite(a)))):
                raise LogFormatError(f"{where}: {key} has shape {a.shape}, expected {want} (finite)")
        if i and not 0.4e6 <= f["timestamp"] - frames[i - 1]["timestamp"] <= 0.6e6:
            raise LogFormatError(f"{where}: frame gap of {(f['timestamp'] - frames[i - 1]['timestamp']) / 1e6:.2f} s "
                                 f"after the previous frame (OpenScene logs are 2 Hz, 0.5 s)")
    return frames


def read_log(path) -> List[dict]:
    """An OpenScene log pickle (list of plain per-frame dicts), with the restricted unpickler (numpy arrays only)."""
    try:
        return check_log(safe_load(path, OPENSCENE_GLOBALS), path)
    except (pickle.UnpicklingError, EOFError, OSError) as e:
        raise LogFormatError(f"{path}: not a readable OpenScene log ({e})") from e


def scene_windows(frames, num_history=4, num_future=10, frame_interval=None, has_route=True, tokens=None):
    """NAVSIM SceneFilter (dataloader.filter_scenes): windows frames[i:i+14] every frame_interval (default 14), dropped
    if short, without a route at the current frame (index 3) or not in `tokens`. Returns [(token, window)]."""
    n, now = num_history + num_future, num_history - 1
    wins = [frames[i:i + n] for i in range(0, len(frames), frame_interval or n)]
    return [(w[now]["token"], w) for w in wins if len(w) == n and (w[now]["roadblock_ids"] or not has_route)
            and (tokens is None or w[now]["token"] in tokens)]


def frame_pose(f):
    """Global rear-axle pose (x, y, yaw) of an OpenScene frame."""
    return np.r_[np.asarray(f["ego2global_translation"], np.float64)[:2], quat_yaw(f["ego2global_rotation"])]


def window_objects(window, start=HIST - 1):
    """Annotations of frames 3..13 -> [(track, type, boxes (11, 7) world, present (11,))]: boxes are in each frame's
    ego frame (x, y, z, l, w, h, yaw), velocities gt_velocity_3d[:2] in that ego frame (navsim/common/dataclasses.py
    Annotations)."""
    tracks = {}
    empty = dict(gt_boxes=[], gt_velocity_3d=[], gt_names=[], track_tokens=[])
    for j, f in enumerate(window[start:start + KEY]):
        a, pose = f.get("anns") or empty, frame_pose(f)
        b = np.asarray(a["gt_boxes"], np.float64).reshape(-1, 7)
        v = np.asarray(a["gt_velocity_3d"], np.float64).reshape(-1, 3)
        for k in [k for k, name in enumerate(a["gt_names"]) if name in NAVSIM_TYPES]:
            typ, boxes, pr = tracks.setdefault(str(a["track_tokens"][k]),
                                               (str(a["gt_names"][k]), np.zeros((KEY, 7)), np.zeros(KEY, bool)))
            boxes[j] = np.r_[to_global(b[k, [0, 1, 6]], pose), b[k, 3:5], rotate(v[k, :2], pose[2])]
            pr[j] = True
    return [(tok, typ, b, pr) for tok, (typ, b, pr) in tracks.items()]


def scene_from_window(token, window, cfg: DataConfig, map_provider, sensor_root=None) -> Scene:
    """One NAVSIM scene: ego status of frame 3 (pose, ego_dynamic_state, driving_command), history frames 0..3,
    expert frames 4..11 relative to frame 3, objects of frames 3..13, map (and optionally the PDM-Closed reference)
    from map_provider(token, window, pose0), cameras L0/F0/R0 of frame 3 when sensor_root is given."""
    poses, f0 = np.stack([frame_pose(f) for f in window[:HIST + FUT]]), window[HIST - 1]
    dyn, world = np.asarray(f0["ego_dynamic_state"], np.float64), map_provider(token, window, poses[HIST - 1])
    camera = stitch_cameras(f0, sensor_root, cfg.image_hw) if sensor_root and cfg.image_hw else None
    return make_scene(token, f"navsim-{f0['map_location']}", poses, dyn[:2], dyn[2:4], f0["driving_command"],
                      window_objects(window), world, cfg, reference=world.get("reference"), camera=camera)


def stitch_cameras(frame, sensor_root, hw):
    """TransFuser's camera feature: L0[28:-28, 416:-416] | F0[28:-28] | R0[28:-28, 416:-416], resized to (W, H)."""
    imgs = []
    for cam, cols in (("CAM_L0", slice(416, -416)), ("CAM_F0", slice(None)), ("CAM_R0", slice(416, -416))):
        img = cv2.imread(str(Path(sensor_root) / frame["cams"][cam]["data_path"]), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"{frame['log_name']} token {frame['token']}: sensor blob "
                                    f"{Path(sensor_root) / frame['cams'][cam]['data_path']} missing or unreadable")
        imgs.append(cv2.cvtColor(img[28:-28, cols], cv2.COLOR_BGR2RGB))
    return cv2.resize(np.concatenate(imgs, 1), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def static_maps(maps: Dict[str, dict]):
    """Map provider from world map dicts keyed by token (tests, user maps)."""
    return lambda token, window, pose0: maps[token]


def _ring(polygon):
    """(P, 2) exterior ring of a shapely polygon, without the closing point."""
    return np.asarray(polygon.exterior.coords)[:-1, :2]


def nuplan_maps(maps_root=None, version="nuplan-maps-v1.0", radius=RADIUS):
    """Map provider through the nuPlan map API: drivable ROADBLOCK / INTERSECTION / CARPARK_AREA, the lanes of
    roadblocks and roadblock connectors, walkways; route = lanes of the frame's roadblock_ids; centerline = their
    baseline paths chained from the on-route lane nearest the ego; red lights = red lane connectors of the frame.
    Needs nuplan-devkit and NUPLAN_MAPS_ROOT; untested here (no devkit on this machine)."""
    try:
        from nuplan.common.actor_state.state_representation import Point2D
        from nuplan.common.maps.maps_datatypes import SemanticMapLayer as L
        from nuplan.common.maps.nuplan_map.map_factory import get_maps_api
    except ImportError:
        raise RuntimeError(f"the NAVSIM map needs the nuPlan map API: {INSTALL_NAVSIM}") from None
    root, apis = maps_root or os.environ.get("NUPLAN_MAPS_ROOT"), {}
    if not root:
        raise RuntimeError(f"NUPLAN_MAPS_ROOT is not set: {INSTALL_NAVSIM}")
    names = {"las_vegas": "us-nv-las-vegas-strip", "boston": "us-ma-boston", "pittsburgh": "us-pa-pittsburgh-hazelwood",
             "singapore": "sg-one-north"}                            # OpenScene map_location -> nuPlan map name

    def provide(token, window, pose0):
        name = names.get(window[0]["map_location"], window[0]["map_location"])
        if name not in apis:
            apis[name] = get_maps_api(root, version, name)
        layers = [L.ROADBLOCK, L.ROADBLOCK_CONNECTOR, L.INTERSECTION, L.CARPARK_AREA, L.WALKWAYS]
        objs = apis[name].get_proximal_map_objects(Point2D(*pose0[:2]), radius, layers)
        drv = [(_ring(o.polygon), layer.name, [np.asarray(h.coords)[:-1, :2] for h in o.polygon.interiors])
               for layer in (L.ROADBLOCK, L.INTERSECTION, L.CARPARK_AREA) for o in objs[layer]]
        rb = set(map(str, window[HIST - 1]["roadblock_ids"]))
        lanes = {str(ln.id): (ln, str(b.id) in rb) for b in objs[L.ROADBLOCK] + objs[L.ROADBLOCK_CONNECTOR]
                 for ln in b.interior_edges}
        center = {i: np.array([[p.x, p.y, p.heading] for p in ln.baseline_path.discrete_path])
                  for i, (ln, _) in lanes.items()}
        route = sorted(i for i, (_, on) in lanes.items() if on)
        path, lane = [], None
        if route:
            lane = lanes[min(route, key=lambda i: np.hypot(*(center[i][:, :2] - pose0[:2]).T).min())][0]
        while lane is not None and len(path) < 30:                   # follow on-route successors
            path.append(center[str(lane.id)])
            lane = next((e for e in lane.outgoing_edges if str(e.id) in route), None)
        red = {str(i) for i, is_red in window[HIST - 1]["traffic_lights"] if is_red}
        return _map_dict(drivable=[d[0] for d in drv], drivable_types=[d[1] for d in drv],
                         drivable_holes=[d[2] for d in drv], lanes=[_ring(ln.polygon) for ln, _ in lanes.values()],
                         lane_ids=list(lanes), lane_centers=list(center.values()),
                         walkways=[_ring(o.polygon) for o in objs[L.WALKWAYS]],
                         intersections=[_ring(o.polygon) for o in objs[L.INTERSECTION]], route_lane_ids=route,
                         centerline=world_lib.resample(np.concatenate(path)) if path else None,
                         red_lights=[_ring(lanes[i][0].polygon) for i in red if i in lanes])
    return provide


def metric_cache_maps(cache_root):
    """Map provider from NAVSIM's own metric cache (navsim/planning/metric_caching/metric_cache.py): its drivable
    map, route lanes, centerline and the PDM-Closed trajectory NAVSIM scores EP against. Unpickling it needs navsim
    and nuplan-devkit importable (the pickles hold their classes); untested here."""
    try:
        from navsim.common.dataloader import MetricCacheLoader
    except ImportError:
        raise RuntimeError(f"reading a NAVSIM metric cache needs navsim: {INSTALL_NAVSIM}") from None
    loader = MetricCacheLoader(Path(cache_root))

    def provide(token, window, pose0):
        mc = loader.get_from_token(token)
        dm = mc.drivable_area_map
        parts = list(zip(map(str, dm._tokens), [t.name for t in dm._map_types], dm._geometries))
        drv = [(_ring(g), t, [np.asarray(h.coords)[:-1, :2] for h in g.interiors]) for _, t, g in parts
               if t not in ("LANE", "LANE_CONNECTOR")]
        lanes = [(i, _ring(g)) for i, t, g in parts if t in ("LANE", "LANE_CONNECTOR")]
        states = mc.trajectory.get_sampled_trajectory()             # PDM-Closed, 10 Hz, global rear-axle poses
        t = np.array([s.time_point.time_us for s in states], np.float64) - mc.ego_state.time_point.time_us
        xyh = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in states])
        at = 5e5 * np.arange(1, 9)                                   # 0.5 .. 4.0 s in microseconds
        ref = np.stack([np.interp(at, t, xyh[:, 0]), np.interp(at, t, xyh[:, 1]),
                        np.interp(at, t, np.unwrap(xyh[:, 2]))], 1)
        world = _map_dict(drivable=[d[0] for d in drv], drivable_types=[d[1] for d in drv],
                          drivable_holes=[d[2] for d in drv], lanes=[p for _, p in lanes],
                          lane_ids=[i for i, _ in lanes], lane_centers=[],               # BEV: no class 3
                          route_lane_ids=[str(i) for i in mc.route_lane_ids],
                          centerline=np.array([[s.x, s.y, s.heading] for s in mc.centerline.discrete_path]))
        return dict(world, reference=world_lib.to_local(ref, pose0))
    return provide


def read_tokens(path) -> set:
    """Tokens of a NAVSIM split YAML (navtrain.yaml / navtest.yaml: the items under `tokens:`) or of a text file."""
    lines = [ln.strip() for ln in Path(path).read_text().splitlines()]
    if not str(path).endswith((".yaml", ".yml")):
        return {ln for ln in lines if ln and not ln.startswith("#")}
    start = lines.index("tokens:") + 1
    stop = next((i for i in range(start, len(lines)) if lines[i] and not lines[i].startswith(("- ", "#"))), len(lines))
    return {ln[2:].strip("'\" ") for ln in lines[start:stop] if ln.startswith("- ")}


def load_navsim(root, split, cfg: DataConfig, maps_root=None, metric_cache=None, tokens=None, sensors=True,
                frame_interval=None, max_scenes=None, provider=None) -> List[Scene]:
    """OpenScene logs of `split` (navsim_logs/<split>/*.pkl under root = $OPENSCENE_DATA_ROOT) -> Scenes. tokens: a
    navtrain/navtest YAML or token file; navtest uses frame_interval 1. Map from `provider`, else metric_cache if
    given, else the nuPlan map API."""
    root = Path(str(root or "") or os.environ.get("OPENSCENE_DATA_ROOT", ""))
    logs = sorted((root / "navsim_logs" / split).glob("*.pkl"))
    if not logs:
        raise FileNotFoundError(f"no OpenScene logs in {root / 'navsim_logs' / split} (set OPENSCENE_DATA_ROOT)")
    provider = provider or (metric_cache_maps(metric_cache) if metric_cache else nuplan_maps(maps_root))
    keep = read_tokens(tokens) if tokens else None
    sensor_root = root / "sensor_blobs" / split if sensors and cfg.image_hw else None
    out = []
    for log in logs:
        for token, w in scene_windows(read_log(log), frame_interval=frame_interval, tokens=keep):
            out.append(scene_from_window(token, w, cfg, provider, sensor_root))
            if max_scenes and len(out) >= max_scenes:
                return out
    return out


# ----------------------------------------------------------------------------- sources and their caches

def load_source(kind, root, split="test", cfg: Optional[DataConfig] = None, **navsim) -> List[Scene]:
    """Scenes of a real source. kind: navsim (root = OPENSCENE_DATA_ROOT, split = navsim_logs/<split>; keyword
    arguments of load_navsim) | av2 | nuscenes | real (= av2 + nuscenes from ../shared/real; split ignored)."""
    cfg = cfg or DataConfig()
    if kind == "navsim":
        return load_navsim(root, split, cfg, **navsim)
    root = Path(root)
    if kind not in ("av2", "nuscenes", "real"):
        raise ValueError(f"unknown source {kind!r}: navsim | av2 | nuscenes | real")
    logs = sorted(d for d in (root / "av2").glob("*") if (d / "annotations.feather").exists()) \
        if kind != "nuscenes" else []
    pkls = sorted((root / "nuscenes_scenarionet").glob("*.pkl")) if kind != "av2" else []
    if not logs and not pkls:
        raise FileNotFoundError(f"no {kind} logs under {root} (expected av2/<log>/ and nuscenes_scenarionet/*.pkl)")
    return [s for d in logs for s in load_av2(d, cfg)] + [s for p in pkls for s in load_scenarionet(p, cfg)]


def navsim_splits(devkit=None):
    """NAVSIM v1.1 splits for build_cache: train = navtrain (trainval logs), test = navtest (test logs, every frame),
    val = the first 500 navtest scenes (validation curves only: the scripts keep the last epoch, nothing selects)."""
    d = Path(devkit or os.environ.get("NAVSIM_DEVKIT_ROOT", "")) \
        / "navsim/planning/script/config/common/train_test_split/scene_filter"
    return {"train": dict(split="trainval", tokens=d / "navtrain.yaml"),
            "val": dict(split="test", tokens=d / "navtest.yaml", frame_interval=1, max_scenes=500),
            "test": dict(split="test", tokens=d / "navtest.yaml", frame_interval=1)}


def build_cache(kind, src_root, cfg: DataConfig, splits=("test",), anchors_root=None, n_anchors=256,
                **navsim) -> Path:
    """The scenes of `splits` (names, or {name: load_source keywords}) as a dataset cache in cfg.root (written by
    data.CacheWriter, read by data.load_scenes / data.SceneDataset). Anchors are copied from anchors_root (e.g. the
    synthetic cache the planners were trained on) when it has them, else fitted on the train split (else the first
    split); S*_sim of the n_anchors anchors on cfg.workers processes. Skips the work when cfg.root already holds
    this source, CONVERSION and config."""
    root, conf = Path(cfg.root), data.cache_config(cfg)
    src_root = src_root or (os.environ.get("OPENSCENE_DATA_ROOT", "") if kind == "navsim" else "")
    splits = splits if isinstance(splits, dict) else {sp: dict(split=sp) for sp in splits}
    source = json.loads(json.dumps(dict(kind=kind, root=str(Path(src_root).resolve()), splits=splits,
                                        conversion=CONVERSION, n_anchors=n_anchors, **navsim), default=str))
    if data.is_cache(root):
        meta = json.loads((root / "meta.json").read_text())
        if meta.get("config") == conf and meta.get("source") == source and meta.get("format") == data.FORMAT_VERSION:
            return root
    t0 = time.time()
    scenes = {sp: load_source(kind, src_root, cfg=cfg, **{**navsim, **kw}) for sp, kw in splits.items()}
    with data.CacheWriter(root, conf, cfg.shard_size) as w:
        experts = np.stack([s.expert for s in scenes.get("train") or next(iter(scenes.values()))])
        anchors = {}
        for n in sorted(set(cfg.anchor_sizes) | {n_anchors}):
            src = Path(anchors_root) / f"anchors_{n}.npy" if anchors_root else None
            anchors[n] = np.load(src) if src and src.exists() else data.fit_anchors(experts, n, cfg.heading_scale,
                                                                                    cfg.seed)
            w.save_anchors(n, anchors[n])
        # forkserver, not fork: cv2 may already run threads in this process (camera images)
        with data.worker_pool(cfg.workers, start="forkserver") as pool:
            for split, sc in scenes.items():
                jobs = [(s.metric_cache, anchors[n_anchors], cfg.ep_mode) for s in sc]
                S = data.pool_map(pool, data.targets_job, jobs, f"S_star {split} N={n_anchors}")
                w.add(split, sc, {n_anchors: S})
        return w.close(counts={k: len(v) for k, v in scenes.items()}, redraws={},
                       time_s={"total": round(time.time() - t0, 1)}, workers=1, source=source)
