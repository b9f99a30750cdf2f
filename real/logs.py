"""Readers that turn real logs (NAVSIM v1.1, Argoverse 2, nuScenes via ScenarioNet) into data.Scene, so every later
stage runs on them unchanged. A reader only: the caches are written through data.CacheWriter, and the tables and
figures on these logs come from `python evaluate.py --source real` (or --source navsim).

    from real import logs
    logs.load_source("real", "../shared/real", cfg=data.DataConfig(image_hw=None))   # 178 Scenes (AV2 + nuScenes)
    logs.build_cache("real", "../shared/real", cfg, n_anchors=256)                   # ... as a dataset cache
    logs.build_cache("navsim", "exports", cfg, logs.navsim_splits())     # real/navsim_bridge.py exports

Samples follow NAVSIM (navsim/common/dataclasses.py, navsim/common/dataloader.py): rear-axle frame at the current
pose, 4 history poses (-1.5..0 s), 8 expert poses (0.5..4.0 s), object keyframes at 0..5 s (2 Hz) for
scorer.MetricCache, world.render_bev's BEV raster.
- "navsim": NAVSIM v1.1 needs its own environment (torch 2.0.1, numpy 1.23; docs/navsim.md). There,
  real/navsim_bridge.py export writes per-token plain arrays with NAVSIM's own SceneLoader and metric cache, which this
  file reads with numpy alone (scene_from_export). OpenScene log pickles can be read here too (protocol 5, the
  scene-filter YAML's windows, token = frame 3), but their map then needs the nuPlan map API or NAVSIM's metric
  cache, i.e. the devkits (never a silent fallback).
- "av2", "nuscenes", "real" (both): ../shared/real (its README.md describes the files), bev input only, a sample
  every 0.5 s where 1.5 s of history and 5 s of future exist; no devkit (pyarrow for AV2's feather files).
Conversions skip and count instead of aborting: a log or token that cannot be read (a frame gap, a missing sensor
blob or metric-cache entry, a truncated file) is listed in the cache's skipped.tsv and summed up in one printed
line; the loaders themselves raise LogFormatError naming the file.
"""
import hashlib
import json
import os
import pickle
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import cv2
import numpy as np
from matplotlib.path import Path as MplPath
from tqdm import tqdm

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
# ScenarioNet swaps the ego's length and width, so neither is read (docs/real-data.md, "Quirks handled").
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
CONVERSION = 3              # version of these readers: a cache converted by another version is converted again
INSTALL_NAVSIM = ("NAVSIM v1.1 and nuplan-devkit v1.2 live in their own environment (docs/navsim.md: git sources, "
                  "not pip install navsim); run `python -m real.navsim_bridge export` there and pass the export folder as "
                  "--navsim_root (reading OpenScene logs here needs the nuPlan map API and NUPLAN_MAPS_ROOT)")


class LogFormatError(ValueError):
    """A malformed log or export file; the message (one line) names the file and, where it applies, the frame."""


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

# The per-log annotation table is recognised by what it holds, not by its name: AV2 releases and the tools around
# them call it annotations.feather (the sensor dataset, av2-api av2_sensor_dataloader.py), sm_annotations.feather
# (scenario mining, RefAV dataset_conversion.py) and more. The ego poses are the AV2 file of that one name.
AV2_POSES = "city_SE3_egovehicle.feather"
AV2_COLUMNS = {"annotations": ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "qw", "qx", "qy",
                               "qz", "tx_m", "ty_m", "tz_m"),
               "poses": ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")}


def feather_columns(path) -> Optional[List[str]]:
    """The column names of a feather (Arrow IPC) file, read from its schema alone; None if it is not readable."""
    import pyarrow.ipc
    try:
        with pyarrow.ipc.open_file(path) as f:
            return list(f.schema.names)
    except Exception:  # noqa: BLE001 (pyarrow raises ArrowInvalid, OSError, ... for a damaged file)
        return None


def av2_annotations(log_dir) -> Tuple[Optional[Path], str]:
    """The log's annotation table: the first .feather file of the folder (other than the poses; names holding
    "annotation" first) whose columns include AV2_COLUMNS["annotations"]. Failing that, a file named like one is
    returned all the same, so that reading it names what is wrong with it (missing columns, a damaged file).
    -> (path, "") or (None, why: the columns the nearest table lacks, or that there is no table)."""
    want = AV2_COLUMNS["annotations"]
    files = sorted((p for p in Path(log_dir).glob("*.feather") if p.name != AV2_POSES and p.is_file()),
                   key=lambda p: ("annotation" not in p.name, p.name))
    nearest = None
    for p in files:
        cols = feather_columns(p)
        if cols is not None and set(want) <= set(cols):
            return p, ""
        missing = [c for c in want if cols is None or c not in cols]
        if cols is not None and (nearest is None or len(missing) < len(nearest[1])):
            nearest = (p, missing)
    named = next((p for p in files if "annotation" in p.name), None)
    if named is not None:
        return named, ""
    if nearest is not None:
        return None, f"{nearest[0].name} lacks column(s) {', '.join(nearest[1])}"
    return None, f"no .feather file besides {AV2_POSES}"


def one_line(e) -> str:
    """'Type: first line of the message' of an exception, for one-line errors."""
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0][:200]}" if msg else type(e).__name__


def read_feather(path, columns) -> Dict[str, np.ndarray]:
    """All columns of a feather file as numpy arrays; a missing, truncated, empty or foreign file, a missing column or
    a non-numeric one of `columns` raises LogFormatError naming the file."""
    import pyarrow.feather as feather
    path = Path(path)
    if not path.is_file():
        raise LogFormatError(f"{path}: missing")
    try:
        table = feather.read_table(path)
    except Exception as e:  # noqa: BLE001 (pyarrow raises ArrowInvalid, OSError, ... for a damaged file)
        raise LogFormatError(f"{path}: not a readable feather file ({one_line(e)})") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise LogFormatError(f"{path}: missing column(s) {', '.join(missing)}")
    if table.num_rows == 0:
        raise LogFormatError(f"{path}: no rows")
    try:                                          # a damaged column (e.g. a string column's offsets) fails only here
        out = {k: np.asarray(v) for k, v in table.to_pydict().items()}
    except Exception as e:  # noqa: BLE001 (pyarrow raises ArrowInvalid, IndexError, UnicodeDecodeError, ...)
        raise LogFormatError(f"{path}: a column that cannot be read ({one_line(e)})") from None
    bad = [c for c in columns if c not in ("track_uuid", "category") and out[c].dtype.kind not in "iuf"]
    if bad:
        raise LogFormatError(f"{path}: column(s) {', '.join(bad)} are not numeric")
    return out


def load_av2(log_dir, cfg: DataConfig) -> List[Scene]:
    """One AV2 log (an annotation table of any name, city_SE3_egovehicle.feather, map/log_map_archive_*.json)
    -> Scenes at sweeps 15, 20, ... (0.5 s) while 5 s of future sweeps exist. City frame; pose origin = rear axle.
    A missing or damaged file raises LogFormatError naming it."""
    try:
        import pyarrow.feather  # noqa: F401
    except ImportError:
        raise RuntimeError("reading Argoverse 2 feather files needs pyarrow: pip install pyarrow") from None
    log_dir = Path(log_dir)
    ann_file, why = av2_annotations(log_dir)
    if ann_file is None:
        raise LogFormatError(f"{log_dir}: no annotation table ({why}; it needs {', '.join(AV2_COLUMNS['annotations'])})")
    maps = sorted((log_dir / "map").glob("log_map_archive_*.json"))
    if not maps:
        raise LogFormatError(f"{log_dir / 'map'}: no log_map_archive_*.json (the log's AV2 vector map)")
    ann = read_feather(ann_file, AV2_COLUMNS["annotations"])
    pose = read_feather(log_dir / AV2_POSES, AV2_COLUMNS["poses"])
    if "log_id" in ann:                                          # a file that holds several logs: this one's rows
        ann = {k: v[ann["log_id"] == log_dir.name] for k, v in ann.items()}
        if not len(ann["timestamp_ns"]):
            raise LogFormatError(f"{ann_file}: no rows of log {log_dir.name}")
    rows = {}
    for i, key in enumerate(zip(ann["track_uuid"].tolist(), ann["timestamp_ns"].tolist())):
        rows.setdefault(key, i)
    if len(rows) < len(ann["timestamp_ns"]):                     # a box listed twice (e.g. once per mining prompt)
        keep = np.sort(np.fromiter(rows.values(), np.int64))
        ann = {k: v[keep] for k, v in ann.items()}
    try:
        return _av2_scenes(log_dir, ann_file, ann, pose, maps[0], cfg)
    except LogFormatError:
        raise
    except (KeyError, TypeError, IndexError, ValueError) as e:
        raise LogFormatError(f"{log_dir}: not an AV2 log of the expected layout ({one_line(e)})") from None


def _av2_scenes(log_dir, ann_file, ann, pose, map_path, cfg) -> List[Scene]:
    """load_av2 on read tables."""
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
        raise LogFormatError(f"{ann_file}: a sweep timestamp has no exact row in {log_dir}/city_SE3_egovehicle.feather")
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
    world = av2_map(map_path)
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
    rule; they lie inside the drivable area), centrelines = averaged boundaries. A truncated or foreign file raises
    LogFormatError naming it."""
    try:
        m = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise LogFormatError(f"{path}: not a readable AV2 map archive ({one_line(e)})") from None
    try:
        return _av2_map(m)
    except (KeyError, TypeError, IndexError, ValueError, AttributeError) as e:
        raise LogFormatError(f"{path}: not an AV2 map archive of the expected layout ({one_line(e)})") from None


def _av2_map(m) -> dict:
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
# OpenScene logs are pickled with pickle.HIGHEST_PROTOCOL (5): their arrays come back through numpy's _frombuffer
# (numpy refuses object arrays from a buffer, so allowing it runs no code); numpy 2 writes the same names as
# numpy._core.*
OPENSCENE_GLOBALS = NUMPY_GLOBALS | {("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
                                     ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer")}
NUMPY_2 = int(np.__version__.split(".")[0]) >= 2
SN_INDEX = ("dataset_summary.pkl", "dataset_mapping.pkl")    # a ScenarioNet folder's index files, not scenarios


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


def load_scenarionet(path, cfg: DataConfig) -> List[Scene]:
    """One ScenarioNet scenario pickle (nuScenes converter of May 2023) -> Scenes at steps 15, 20, ... (keyframes,
    the 10 Hz steps at 0 mod 5 are nuScenes' annotated 2 Hz samples, the others interpolated) while 5 s of future
    exist and the ego track is CAN-based. A missing, truncated or foreign file raises LogFormatError naming it."""
    try:
        sd = safe_load(path)
    except Exception as e:  # noqa: BLE001 (a damaged or foreign pickle raises almost anything)
        raise LogFormatError(f"{path}: not a readable ScenarioNet scenario pickle ({one_line(e)})") from None
    try:
        return _scenarionet_scenes(sd, cfg)
    except LogFormatError:
        raise
    except (KeyError, TypeError, IndexError, ValueError, AttributeError) as e:
        raise LogFormatError(f"{path}: not a ScenarioNet scenario of the expected layout ({one_line(e)})") from None


def _scenarionet_scenes(sd, cfg) -> List[Scene]:
    """load_scenarionet on an unpickled scenario dict."""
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


# ----------------------------------------------------------------------------- NAVSIM OpenScene logs

FRAME_KEYS = {"token": None, "timestamp": None, "log_name": None, "map_location": None, "roadblock_ids": None,
              "ego2global_translation": (3,), "ego2global_rotation": (4,), "ego_dynamic_state": (4,),
              "driving_command": (4,)}
FRAME_TYPES = {"token": str, "log_name": str, "map_location": str, "timestamp": (int, np.integer),
               "roadblock_ids": (list, tuple, np.ndarray)}
ANN_KEYS = {"gt_names": (None,), "gt_boxes": (None, 7), "gt_velocity_3d": (None, 3), "track_tokens": (None,)}
NAVSIM_TYPES = set(scorer.OBJECT_TYPES)          # NAVSIM names; "ego" and unknown names are not scored objects
TRANSFUSER_CAMS = (("CAM_L0", slice(416, -416)), ("CAM_F0", slice(None)), ("CAM_R0", slice(416, -416)))
# NAVSIM's SceneFilter fields (navsim/common/dataclasses.py) and their defaults
SCENE_FILTER = dict(num_history_frames=4, num_future_frames=10, frame_interval=None, has_route=True, max_scenes=None,
                    log_names=None, tokens=None)


class SkipScene(Exception):
    """One scene that cannot be converted (a frame gap, a missing sensor blob, no metric-cache entry): the readers
    count it and go on. The message is 'kind: detail'."""


def check_log(frames, log) -> List[dict]:
    """Raise LogFormatError naming the log and frame for a missing key, a wrong type or shape, or non-finite values.
    Frame gaps are not errors: scene_windows skips (and counts) the windows that hold one."""
    if not isinstance(frames, list) or not frames or not all(isinstance(f, dict) for f in frames):
        raise LogFormatError(f"{log}: expected a non-empty list of per-frame dicts")
    for i, f in enumerate(frames):
        where = f"{log} frame {i} (token {f.get('token', '?')})"
        if "anns" in f and not isinstance(f["anns"], dict):
            raise LogFormatError(f"{where}: anns is a {type(f['anns']).__name__}, expected a dict")
        keys = [(k, f, s) for k, s in FRAME_KEYS.items()] + [("anns." + k, f["anns"], s) for k, s in ANN_KEYS.items()
                                                               if isinstance(f.get("anns"), dict)]
        for key, d, shape in keys:
            name = key.split(".")[-1]
            if name not in d:
                raise LogFormatError(f"{where}: missing key {key!r}")
            if name in FRAME_TYPES and not isinstance(d[name], FRAME_TYPES[name]):
                raise LogFormatError(f"{where}: {key} is a {type(d[name]).__name__}")
            if not shape:
                continue
            a = np.asarray(d[name])
            n = len(f["anns"]["gt_names"]) if key.startswith("anns.") else 0
            want = tuple(n if x is None else x for x in shape)
            numeric = key in ("anns.gt_names", "anns.track_tokens") or a.dtype.kind in "iufb"
            if a.shape != want or not numeric or (a.dtype.kind in "fc" and not np.all(np.isfinite(a))):
                raise LogFormatError(f"{where}: {key} has shape {a.shape} and dtype {a.dtype}, expected {want} "
                                     "(finite numbers)")
    return frames


def read_log(path) -> List[dict]:
    """An OpenScene log pickle (list of plain per-frame dicts; protocol 5 as NAVSIM writes it, or older), with the
    restricted unpickler (numpy arrays only); LogFormatError naming the file for anything else."""
    try:
        return check_log(safe_load(path, OPENSCENE_GLOBALS), path)
    except LogFormatError:
        raise
    except Exception as e:  # noqa: BLE001 (a damaged or foreign pickle raises almost anything)
        raise LogFormatError(f"{path}: not a readable OpenScene log ({one_line(e)})") from None


def _yaml_value(text):
    """A scalar of NAVSIM's scene-filter YAMLs: null / true / false (any case), an int, or a (quoted) string."""
    t = text.strip()
    if t.lower() in ("", "null", "~"):
        return None
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    if len(t) > 1 and t[0] == t[-1] and t[0] in "'\"":
        return t[1:-1]
    try:
        return int(t)
    except ValueError:
        return t


def read_scene_filter(path) -> dict:
    """NAVSIM's scene-filter YAML (config/common/train_test_split/scene_filter/*.yaml: navtrain has frame_interval
    1, navtest 1, navmini null) -> SceneFilter's fields (SCENE_FILTER keys; lists for log_names / tokens), read
    without PyYAML: top-level `key: value  # comment` lines and `  - item` lists, as these files are written."""
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise FileNotFoundError(f"{path}: no readable NAVSIM scene filter ({one_line(e)}); set NAVSIM_DEVKIT_ROOT "
                                "(or --navsim_devkit) to the navsim v1.1 repository") from None
    out, key = {}, None
    for ln in lines:
        body = ln.split(" #")[0].rstrip() if not ln.lstrip().startswith("#") else ""
        if not body.strip():
            continue
        if body.lstrip().startswith("- ") and key is not None:
            if not isinstance(out.get(key), list):
                out[key] = []
            out[key].append(str(_yaml_value(body.lstrip()[2:])))
        elif ":" in body and not body[0].isspace():
            key, _, value = body.partition(":")
            key = key.strip()
            out[key] = _yaml_value(value)
        else:
            raise LogFormatError(f"{path}: line {ln!r} is not part of a NAVSIM scene filter")
    if not set(out) & set(SCENE_FILTER):
        raise LogFormatError(f"{path}: not a NAVSIM scene filter (none of {', '.join(SCENE_FILTER)})")
    filt = {**SCENE_FILTER, **{k: v for k, v in out.items() if k in SCENE_FILTER}}
    for k in ("num_history_frames", "num_future_frames", "frame_interval", "max_scenes"):
        if filt[k] is not None and (not isinstance(filt[k], int) or isinstance(filt[k], bool) or filt[k] < 0):
            raise LogFormatError(f"{path}: {k} {filt[k]!r} is not a count")
    return filt


def read_tokens(path) -> set:
    """Tokens of a NAVSIM scene-filter YAML (the items under `tokens:`) or of a text file (one a line)."""
    if str(path).endswith((".yaml", ".yml")):
        return set(read_scene_filter(path)["tokens"] or [])
    lines = [ln.strip() for ln in Path(path).read_text().splitlines()]
    return {ln for ln in lines if ln and not ln.startswith("#")}


def frame_gap(window) -> Optional[float]:
    """The first spacing (s) of a window's frames that is not 0.5 s (+-0.1 s; OpenScene logs are 2 Hz), or None."""
    dt = np.diff([int(f["timestamp"]) for f in window]) / 1e6
    bad = np.flatnonzero(np.abs(dt - 0.5) > 0.1)
    return float(dt[bad[0]]) if len(bad) else None


def scene_windows(frames, num_history=4, num_future=10, frame_interval=None, has_route=True, tokens=None,
                  skipped=None):
    """NAVSIM SceneFilter (dataloader.filter_scenes): windows frames[i:i+14] every frame_interval (default 14), dropped
    if short, without a route at the current frame (index 3) or not in `tokens`. Windows with a frame gap are left
    out too (NAVSIM keeps them; their poses are not 0.5 s apart) and listed in `skipped` as (token, reason).
    Returns [(token, window)]."""
    n, now = num_history + num_future, num_history - 1
    wins = [frames[i:i + n] for i in range(0, len(frames), frame_interval or n)]
    out = []
    for w in wins:
        if len(w) == n and (len(w[now]["roadblock_ids"]) or not has_route) and (tokens is None or
                                                                              w[now]["token"] in tokens):
            gap = frame_gap(w)
            if gap is None:
                out.append((w[now]["token"], w))
            elif skipped is not None:
                skipped.append((w[now]["token"], f"frame_gap: {gap:.2f} s between two frames of the window"))
    return out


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
    from map_provider(token, window, pose0), cameras L0/F0/R0 of frame 3 when sensor_root is given. A missing sensor
    blob or map entry raises SkipScene."""
    poses, f0 = np.stack([frame_pose(f) for f in window[:HIST + FUT]]), window[HIST - 1]
    dyn, world = np.asarray(f0["ego_dynamic_state"], np.float64), map_provider(token, window, poses[HIST - 1])
    camera = None
    if sensor_root and cfg.image_hw:
        try:
            camera = stitch_cameras(f0, sensor_root, cfg.image_hw)
        except FileNotFoundError as e:
            raise SkipScene(f"missing_sensor_blob: {e}") from None
    return make_scene(token, f"navsim-{f0['map_location']}", poses, dyn[:2], dyn[2:4], f0["driving_command"],
                      window_objects(window), world, cfg, reference=world.get("reference"), camera=camera)


def stitch_cameras(frame, sensor_root, hw):
    """TransFuser's camera feature: L0[28:-28, 416:-416] | F0[28:-28] | R0[28:-28, 416:-416], resized to (W, H).
    FileNotFoundError naming the blob when one is missing, unreadable or not in the frame."""
    imgs = []
    for cam, cols in TRANSFUSER_CAMS:
        rel = (frame.get("cams") or {}).get(cam, {}).get("data_path")
        img = cv2.imread(str(Path(sensor_root) / rel), cv2.IMREAD_COLOR) if rel else None
        if img is None:
            raise FileNotFoundError(f"{frame['log_name']} token {frame['token']}: sensor blob "
                                    f"{Path(sensor_root) / rel if rel else cam + ' (not in the log)'} missing or "
                                    "unreadable")
        imgs.append(cv2.cvtColor(img[28:-28, cols], cv2.COLOR_BGR2RGB))
    return cv2.resize(np.concatenate(imgs, 1), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def static_maps(maps: Dict[str, dict]):
    """Map provider from world map dicts keyed by token (tests, user maps); a token without one is skipped."""
    def provide(token, window, pose0):
        if token not in maps:
            raise SkipScene(f"no_map: no map given for token {token}")
        return maps[token]
    return provide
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
    and nuplan-devkit importable (the pickles hold their classes), which NAVSIM's pins keep out of this environment:
    real/navsim_bridge.py export is the way to it (untested here). A token without an entry is skipped."""
    try:
        from navsim.common.dataloader import MetricCacheLoader
    except ImportError:
        raise RuntimeError(f"reading a NAVSIM metric cache needs navsim: {INSTALL_NAVSIM}") from None
    loader = MetricCacheLoader(Path(cache_root))
    cached = set(loader.tokens)

    def provide(token, window, pose0):
        if token not in cached:
            raise SkipScene(f"no_metric_cache: token {token} is not in {cache_root}")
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


# ----------------------------------------------------------------------------- NAVSIM through real/navsim_bridge.py export

EXPORT_FORMAT = "emplan-navsim-export/"          # navsim_bridge.FORMAT's prefix (its version follows)
EXPORT_KEYS = ("meta", "history", "future", "ego_velocity", "ego_acceleration", "driving_command", "mc_ego",
               "obj_tokens", "obj_types", "obj_boxes", "obj_present", "map_ids", "map_types", "ring_xy", "ring_sizes",
               "ring_owner", "ring_is_hole", "centerline", "route_lane_ids", "pdm_closed")


def export_summary(folder) -> Optional[dict]:
    """summary.json of a real/navsim_bridge.py export folder, or None when `folder` is not one."""
    try:
        s = json.loads((Path(folder) / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) and str(s.get("format", "")).startswith(EXPORT_FORMAT) else None


def export_index(folder) -> List[tuple]:
    """(token, log_name, timestamp_us) of every exported token (index.tsv), in log and time order."""
    path = Path(folder) / "index.tsv"
    try:
        rows = [ln.split("\t") for ln in path.read_text().splitlines()[1:] if ln.strip()]
        rows = [(r[0], r[1], int(r[2])) for r in rows]
    except (OSError, ValueError, IndexError) as e:
        raise LogFormatError(f"{path}: not a readable export index ({one_line(e)}); rerun real/navsim_bridge.py export "
                             "(it resumes)") from None
    return sorted(dict.fromkeys(rows), key=lambda r: (r[1], r[2], r[0]))


def scene_from_export(path, cfg: DataConfig, sensor_root=None) -> Scene:
    """One exported token (real/navsim_bridge.py's format: NAVSIM's own SceneLoader and metric cache, global frame) ->
    a data.Scene in the current rear-axle frame of the metric cache's ego. Everything pdm_score reads is kept as it
    is (every object of the observation, every drivable polygon, NAVSIM's centerline and PDM-Closed), so scorer.py
    scores it as NAVSIM does. Camera: the export's strip when it has this size, else stitched from sensor_root (a
    missing blob raises SkipScene). A truncated or foreign file raises LogFormatError naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        meta = json.loads(str(a["meta"]))
    except Exception as e:  # noqa: BLE001 (a damaged zip raises OSError, BadZipFile, ValueError, EOFError, ...)
        raise LogFormatError(f"{path}: not a readable export file ({one_line(e)})") from None
    missing = [k for k in EXPORT_KEYS if k not in a]
    if not isinstance(meta, dict) or not str(meta.get("format", "")).startswith(EXPORT_FORMAT) or missing:
        raise LogFormatError(f"{path}: not a real/navsim_bridge.py export file (missing {', '.join(missing) or 'format'})")
    try:
        return _export_scene(a, meta, cfg, sensor_root)
    except (SkipScene, LogFormatError):
        raise
    except (KeyError, TypeError, IndexError, ValueError) as e:
        raise LogFormatError(f"{path}: an export file with malformed arrays ({one_line(e)})") from None


# what a real value of an export field may be: |x| within these bounds (positions on any nuPlan map, speeds and
# accelerations of a road user); every field finite; present boxes sized (0, 100] m
EXPORT_BOUNDS = {"mc_ego": 1e7, "ego_poses": 1e7, "history": 1e7, "future": 1e7, "centerline": 1e7,
                 "pdm_closed": 1e7, "ring_xy": 1e7, "obj_boxes": 1e7, "ego_velocity": 100.0, "ego_acceleration": 100.0}


def check_export_values(a, token):
    """Raise SkipScene ('bad_value: token, field, what') for a non-finite or absurd number in an export file."""
    for key, bound in EXPORT_BOUNDS.items():
        if key not in a:
            continue
        v = np.asarray(a[key], np.float64)
        if not np.isfinite(v).all():
            raise SkipScene(f"bad_value: token {token}: {key} holds NaN or inf")
        if v.size and np.abs(v).max() > bound:
            raise SkipScene(f"bad_value: token {token}: {key} holds {np.abs(v).max():.3g}, beyond {bound:g}")
    speed = np.abs(np.asarray(a["mc_ego"], np.float64)[3:7])
    boxes, present = np.asarray(a["obj_boxes"], np.float64), np.asarray(a["obj_present"], bool)
    sizes, vel = boxes[..., 3:5][present], boxes[..., 5:7][present]
    if speed.size and speed.max() > 100 or vel.size and np.abs(vel).max() > 100:
        raise SkipScene(f"bad_value: token {token}: a velocity or acceleration beyond 100 (m/s, m/s2)")
    if sizes.size and (sizes.min() <= 0 or sizes.max() > 100):
        raise SkipScene(f"bad_value: token {token}: obj_boxes holds an object sized {sizes.min():.3g} .. "
                        f"{sizes.max():.3g} m")


def _export_scene(a, meta, cfg, sensor_root) -> Scene:
    check_export_values(a, meta.get("token"))
    p0 = np.asarray(a["mc_ego"], np.float64)[:3]                     # the metric cache's ego: NAVSIM scores from it

    def loc(x):
        return world_lib.to_local(np.asarray(x, np.float64), p0)

    rings = np.split(a["ring_xy"], np.cumsum(a["ring_sizes"])[:-1]) if len(a["ring_sizes"]) else []
    ext, holes = {}, {}
    for ring, owner, is_hole in zip(rings, a["ring_owner"].tolist(), a["ring_is_hole"].tolist()):
        (holes.setdefault(owner, []).append(ring) if is_hole else ext.setdefault(owner, ring))
    types, ids = [str(t) for t in a["map_types"]], [str(i) for i in a["map_ids"]]
    lane = [i for i, t in enumerate(types) if t in ("LANE", "LANE_CONNECTOR")]
    drv = [i for i, t in enumerate(types) if t not in ("LANE", "LANE_CONNECTOR")]
    present = np.asarray(a["obj_present"], bool)
    b = np.asarray(a["obj_boxes"], np.float64)
    boxes = np.concatenate([loc(b[..., :3]), b[..., 3:5], rotate(b[..., 5:7], -p0[2])], -1) * present[..., None]
    centerline = np.asarray(a["centerline"], np.float64)
    cache = MetricCache(ego=np.r_[0.0, 0.0, 0.0, np.asarray(a["mc_ego"], np.float64)[3:7]],
                        obj_tokens=[str(t) for t in a["obj_tokens"]], obj_types=[str(t) for t in a["obj_types"]],
                        obj_boxes=boxes.reshape(-1, KEY, 7), obj_present=present.reshape(-1, KEY),
                        drivable_polygons=[loc(ext[i]) for i in drv], drivable_types=[types[i] for i in drv],
                        drivable_holes=[[loc(h) for h in holes.get(i, [])] for i in drv],
                        lane_polygons=[loc(ext[i]) for i in lane], lane_ids=[ids[i] for i in lane],
                        lane_holes=[[loc(h) for h in holes.get(i, [])] for i in lane],
                        route_lane_ids=[str(i) for i in a["route_lane_ids"]], centerline=loc(centerline),
                        reference=np.asarray(a["pdm_closed"], np.float64)).validate()
    future = np.asarray(a["future"], np.float64)
    if future.shape[0] < FUT:
        raise LogFormatError(f"token {meta.get('token')}: {future.shape[0]} future poses, the scorer needs {FUT} "
                             "(a split without human futures, e.g. private_test_e2e, is for submissions only)")
    camera = None
    if cfg.image_hw:
        if "camera" in a and tuple(a["camera"].shape[:2]) == tuple(cfg.image_hw):
            camera = np.asarray(a["camera"], np.uint8)
        else:
            frame = dict(cams={c: {"data_path": p} for c, p in meta["cameras"][HIST - 1].items()},
                         log_name=meta["log_name"], token=meta["token"])
            try:
                camera = stitch_cameras(frame, sensor_root or "", cfg.image_hw)
            except FileNotFoundError as e:
                raise SkipScene(f"missing_sensor_blob: {e}") from None
    world = _map_dict(drivable=[ext[i] for i in drv], drivable_types=[types[i] for i in drv],
                      drivable_holes=[holes.get(i, []) for i in drv], lanes=[ext[i] for i in lane],
                      lane_ids=[ids[i] for i in lane], lane_centers=[centerline],    # BEV class 3: the route only
                      intersections=[ext[i] for i, t in enumerate(types) if t == "INTERSECTION"],
                      road_from_drivable=True)
    return Scene(str(meta["token"]), f"navsim-{meta.get('map_location', 'unknown')}",
                 np.asarray(a["history"], np.float64)[-HIST:], np.asarray(a["ego_velocity"], np.float64)[-1],
                 np.asarray(a["ego_acceleration"], np.float64)[-1],
                 np.asarray(a["driving_command"], np.float32)[-1], future[:FUT], camera,
                 render_bev(world, p0, cache, cfg), cache, False)


# ----------------------------------------------------------------------------- sources, what they skipped, caches

VAL_EVERY = 100          # NAVSIM validation: the navtrain logs with sha1(log name) % 100 == 0 (about 1 %), held out


class Report:
    """What a conversion read and what it skipped, and why. One bad log or token never aborts a conversion: it is
    counted here, listed in the cache's skipped.tsv and summed up in one line."""

    def __init__(self):
        self.read, self.rows = {}, []                 # {(split, log): scenes}; [(split, log, token, reason)]

    def ok(self, split, log, n):
        self.read[(split, str(log))] = self.read.get((split, str(log)), 0) + n

    def skip(self, split, log, token, reason):
        self.rows.append((split, str(log), str(token), " ".join(str(reason).split())))

    def counts(self) -> Dict[str, int]:
        out = {}
        for *_, reason in self.rows:
            out[reason.split(":")[0]] = out.get(reason.split(":")[0], 0) + 1
        return dict(sorted(out.items()))

    def line(self, what) -> str:
        def logs(sp):                              # "7 logs (av2 1, nuscenes_scenarionet 6)" where logs have folders
            names = [log for s, log in self.read if s == sp]
            by = {}
            for log in names:
                by[log.split("/")[0]] = by.get(log.split("/")[0], 0) + 1
            sub = ", ".join(f"{k} {v}" for k, v in by.items()) if all("/" in n for n in names) else ""
            return f"{len(names)} logs" + (f" ({sub})" if sub else "")
        got = ", ".join(f"{sp} {logs(sp)} / {sum(n for (s, _), n in self.read.items() if s == sp)} scenes"
                        for sp in dict.fromkeys(s for s, _ in self.read))
        whole = [f"{log} ({reason.split(':')[0]})" for _, log, tok, reason in self.rows if tok == "-"]
        skipped = ", ".join(f"{k} {v}" for k, v in self.counts().items())
        return (f"{what}: read {got or 'nothing'}; skipped {len(self.rows)} ({skipped or 'none'})"
                + (f"; skipped logs: {', '.join(whole[:4])}{' ...' if len(whole) > 4 else ''}" if whole else ""))

    def tsv(self) -> str:
        return "split\tlog\ttoken\treason\n" + "".join("\t".join(r) + "\n" for r in self.rows)


@dataclass
class Unit:
    """One log of a source: what a conversion converts, reports and writes at a time (bounded memory)."""
    name: str
    load: Callable                # load(skip: set of tokens) -> the log's Scenes, minus `skip`; reports what it skips
    experts: Callable             # () -> (n, 8, 3) the human futures of the log's scenes, cheaply (for the anchors)
    files: List[Path]             # what it reads (the cache's input fingerprint)


def real_units(kind, root, name, cfg, report) -> List[Unit]:
    """The AV2 log folders and ScenarioNet scenario files under root; every other entry is reported as skipped."""
    root, units = Path(root), []

    def unit(fn, path, log):
        memo = {}

        def read():                                   # once per log: experts() keeps the scenes for load()
            if "scenes" not in memo:
                try:
                    memo["scenes"] = fn(path, cfg)
                except LogFormatError as e:
                    report.skip(name, log, "-", f"unreadable_log: {e}")
                    memo["scenes"] = []
                else:
                    if not memo["scenes"]:
                        report.skip(name, log, "-", "too_short: no window of 1.5 s history + 5 s future")
                    report.ok(name, log, len(memo["scenes"]))
            return memo["scenes"]

        def load(skip=()):
            scenes = read()
            memo["scenes"] = []                       # handed over: not held twice
            return [s for s in scenes if s.token not in skip]
        files = sorted(p for p in Path(path).rglob("*") if p.is_file()) if Path(path).is_dir() else [Path(path)]
        return Unit(log, load, lambda: np.array([s.expert for s in read()]).reshape(-1, FUT, 3), files)

    if kind in ("av2", "real"):
        for p in sorted((root / "av2").iterdir()) if (root / "av2").is_dir() else []:
            log = f"av2/{p.name}"
            if not p.is_dir():
                report.skip(name, log, "-", "not_a_log_folder: a file")
            elif av2_annotations(p)[0] is None:
                report.skip(name, log, "-", f"no_annotations: {av2_annotations(p)[1]}")
            else:
                units.append(unit(load_av2, p, log))
    if kind in ("nuscenes", "real"):
        d = root / "nuscenes_scenarionet"
        for p in sorted(d.iterdir()) if d.is_dir() else []:
            log = f"nuscenes_scenarionet/{p.name}"
            if p.name in SN_INDEX:
                report.skip(name, log, "-", "scenarionet_index: an index file, not a scenario")
            elif p.suffix != ".pkl" or not p.is_file():
                report.skip(name, log, "-", "not_a_scenario: not a .pkl file")
            else:
                units.append(unit(load_scenarionet, p, log))
    if not units:
        why = "".join(f"; {log}: {reason}" for _, log, _, reason in report.rows[:3])
        raise FileNotFoundError(f"no {kind} logs under {root} (expected av2/<log>/ with an annotation table, "
                                f"{AV2_POSES} and map/, and nuscenes_scenarionet/*.pkl){why}")
    return units


def held_out(logs, holdout) -> set:
    """The logs of one part of a held-out split: holdout = ("train" | "val", every); val = the logs whose
    sha1(name) % every == 0 (at least one when there are two or more, so a small export validates too), train = the
    others; None keeps every log."""
    logs = sorted(set(map(str, logs)))
    if not holdout:
        return set(logs)
    part, every = holdout
    key = {lg: int(hashlib.sha1(lg.encode()).hexdigest()[:8], 16) for lg in logs}
    val = {lg for lg in logs if key[lg] % every == 0} or ({min(logs, key=key.get)} if len(logs) > 1 else set())
    return val if part == "val" else set(logs) - val


def navsim_units(root, name, cfg, report, split="test", scene_filter=None, tokens=None, frame_interval=None,
                 holdout=None, max_scenes=None, maps_root=None, metric_cache=None, provider=None, sensors=True,
                 sensor_root=None) -> List[Unit]:
    """NAVSIM v1.1 logs of one split, one Unit per log. root holds real/navsim_bridge.py exports (root/<filter name>/, e.g.
    exports/navtrain, or root itself) or OpenScene logs (root/navsim_logs/<split>/*.pkl, root = $OPENSCENE_DATA_ROOT;
    maps from `provider`, else `metric_cache`, else the nuPlan map API). scene_filter: NAVSIM's scene-filter YAML
    (frame interval, history / future frames, route, log names, tokens); tokens / frame_interval override it;
    holdout: ("train" | "val", every) keeps the logs of that part (held_out)."""
    root = Path(str(root or "") or os.environ.get("OPENSCENE_DATA_ROOT", ""))
    cand = [root / Path(scene_filter).stem] if scene_filter else []
    export = next((c for c in cand + [root] if export_summary(c) is not None), None)
    if export is not None:                            # its blobs: where the export read them, else the usual place
        blobs = Path(export_summary(export).get("sensor_blobs") or "/nonexistent")
        fallback = Path(os.environ.get("OPENSCENE_DATA_ROOT", "")) / "sensor_blobs" / split
        return export_units(export, name, cfg, report, holdout,
                            sensor_root or (blobs if blobs.is_dir() else fallback))
    folder = root / "navsim_logs" / split
    logs = sorted(folder.glob("*.pkl")) if folder.is_dir() else []
    if not logs:
        raise FileNotFoundError(f"no OpenScene logs in {folder} and no real/navsim_bridge.py export in "
                                f"{' or '.join(map(str, cand + [root]))} (set --navsim_root / OPENSCENE_DATA_ROOT)")
    filt = dict(SCENE_FILTER, **(read_scene_filter(scene_filter) if scene_filter else {}))
    if frame_interval is not None:
        filt["frame_interval"] = frame_interval
    if tokens is not None:
        filt["tokens"] = sorted(read_tokens(tokens))
    if filt["num_history_frames"] != HIST or (filt["num_future_frames"] or 0) < 10:
        raise LogFormatError(f"{scene_filter}: {filt['num_history_frames']} history / {filt['num_future_frames']} "
                             f"future frames; our scenes need {HIST} / 10 (a split without futures is for "
                             "submissions only: real/navsim_bridge.py submission)")
    if filt["log_names"] is not None:
        logs = [p for p in logs if p.stem in set(filt["log_names"])]
    part = held_out([p.stem for p in logs], holdout)
    logs = [p for p in logs if p.stem in part]
    if not logs:
        raise FileNotFoundError(f"no log of {folder} is in the scene filter {scene_filter} (log_names) or in this "
                                f"part of the split (holdout {holdout})")
    keep = set(filt["tokens"]) if filt["tokens"] is not None else None
    sensor_root = sensor_root or (root / "sensor_blobs" / split if sensors and cfg.image_hw else None)
    maps = {}

    def get_provider():                               # made at the first conversion: a cached build needs no devkit
        if "p" not in maps:
            maps["p"] = provider or (metric_cache_maps(metric_cache) if metric_cache else nuplan_maps(maps_root))
        return maps["p"]

    def windows(log, skipped=None):
        return scene_windows(read_log(log), filt["num_history_frames"], filt["num_future_frames"],
                             filt["frame_interval"], filt["has_route"], keep, skipped)

    def unit(log):
        def load(skip=()):
            skipped = []
            try:
                wins = windows(log, skipped)
            except LogFormatError as e:
                report.skip(name, log.stem, "-", f"unreadable_log: {e}")
                return []
            for token, reason in skipped:
                report.skip(name, log.stem, token, reason)
            out, done = [], 0
            for token, w in wins:
                if token in skip:
                    done += 1
                    continue
                try:
                    out.append(scene_from_window(token, w, cfg, get_provider(), sensor_root))
                except SkipScene as e:
                    report.skip(name, log.stem, token, str(e))
            report.ok(name, log.stem, len(out) + done)
            return out

        def experts():
            try:
                wins = windows(log)
            except LogFormatError:
                return np.zeros((0, FUT, 3))
            return np.array([world_lib.to_local(np.stack([frame_pose(f) for f in w[HIST:HIST + FUT]]),
                                                frame_pose(w[HIST - 1])) for _, w in wins]).reshape(-1, FUT, 3)
        return Unit(log.stem, load, experts, [log])

    return [unit(log) for log in logs]


def export_units(folder, name, cfg, report, holdout=None, sensor_root=None) -> List[Unit]:
    """The tokens of a real/navsim_bridge.py export folder, one Unit per log; what the bridge skipped (its skipped.tsv)
    is reported with what this reader skips."""
    folder = Path(folder)
    index = export_index(folder)
    try:
        rows = [r for r in (ln.split("\t") for ln in (folder / "skipped.tsv").read_text().splitlines()[1:])
                if len(r) == 3]
    except OSError:
        rows = []
    part, by_log = held_out([log for _, log, _ in index] + [r[0] for r in rows], holdout), {}
    first = {}                                   # a token in two logs is read once, from the first (never a leak)
    for token, log, _ in index:
        first.setdefault(token, log)
    for token, log, _ in index:
        if log in part and first[token] != log:
            report.skip(name, log, token, f"duplicate_token: also in log {first[token]}, read there once")
        elif log in part:
            by_log.setdefault(log, []).append(token)
    for log, token, reason in (r for r in rows if r[0] in part):
        kind, _, detail = reason.partition(":")
        report.skip(name, log, token, f"{kind}:{detail} (skipped by real/navsim_bridge.py export)")
    if not by_log:
        raise FileNotFoundError(f"{folder}: the export holds no token of this split (index.tsv; holdout {holdout})")

    def unit(log, tokens):
        def load(skip=()):
            out, done = [], 0
            for token in tokens:
                if token in skip:
                    done += 1
                    continue
                try:
                    out.append(scene_from_export(folder / log / f"{token}.npz", cfg, sensor_root))
                except SkipScene as e:
                    report.skip(name, log, token, str(e))
                except LogFormatError as e:
                    report.skip(name, log, token, f"unreadable_export: {e}")
            report.ok(name, log, len(out) + done)
            return out

        def experts():
            out = []
            for token in tokens:
                try:
                    with np.load(folder / log / f"{token}.npz", allow_pickle=False) as z:
                        out.append(np.asarray(z["future"], np.float64)[:FUT])
                except Exception:  # noqa: BLE001 (load() reports the file)
                    continue
            return np.array([f for f in out if f.shape == (FUT, 3)]).reshape(-1, FUT, 3)
        return Unit(log, load, experts, [folder / log / f"{t}.npz" for t in tokens])

    return [unit(log, tokens) for log, tokens in sorted(by_log.items())]


def source_units(kind, root, name, cfg, report, **kw) -> List[Unit]:
    if kind == "navsim":
        return navsim_units(root, name, cfg, report, **kw)
    if kind not in ("av2", "nuscenes", "real"):
        raise ValueError(f"unknown source {kind!r}: navsim | av2 | nuscenes | real")
    return real_units(kind, root, name, cfg, report)


def load_source(kind, root, split="test", cfg: Optional[DataConfig] = None, report: Optional[Report] = None,
                **navsim) -> List[Scene]:
    """Scenes of a real source, in memory (build_cache streams them into a cache instead). kind: navsim (root =
    exports or OPENSCENE_DATA_ROOT, split = navsim_logs/<split>; keyword arguments of navsim_units) | av2 | nuscenes
    | real (= av2 + nuscenes from ../shared/real; split ignored). What was skipped goes to `report`."""
    cfg, report = cfg or DataConfig(), report if report is not None else Report()
    kw = dict(navsim, split=split) if kind == "navsim" else {}
    units = source_units(kind, root, split, cfg, report, **kw)
    scenes = [s for u in tqdm(units, desc=f"{kind} {split}", unit="log", leave=False) for s in u.load()]
    cap = navsim.get("max_scenes")
    if not scenes:
        raise LogFormatError(f"no scene could be read from {kind} {root}: {report.line(kind)}")
    return scenes[:cap] if cap else scenes


def navsim_splits(devkit=None, val_every=VAL_EVERY):
    """NAVSIM v1.1 splits for build_cache, from NAVSIM's scene-filter YAMLs (navtrain / navtest: every frame,
    frame_interval 1): train = navtrain minus its held-out logs, val = those held-out navtrain logs (validation
    curves), test = navtest. navtest never trains or selects anything."""
    d = Path(devkit or os.environ.get("NAVSIM_DEVKIT_ROOT", "")) \
        / "navsim/planning/script/config/common/train_test_split/scene_filter"
    return {"train": dict(split="trainval", scene_filter=d / "navtrain.yaml", holdout=("train", val_every)),
            "val": dict(split="trainval", scene_filter=d / "navtrain.yaml", holdout=("val", val_every)),
            "test": dict(split="test", scene_filter=d / "navtest.yaml")}


def fingerprint(units) -> str:
    """sha1 of the names and sizes of every input file: a cache of other inputs (a log added, one replaced) is
    converted again."""
    h = hashlib.sha1()
    for u in units:
        for f in u.files:
            h.update(f"{f}\t{f.stat().st_size if f.exists() else -1}\n".encode())
    return h.hexdigest()[:16]


def build_cache(kind, src_root, cfg: DataConfig, splits=("test",), anchors_root=None, n_anchors=256,
                **navsim) -> Path:
    """The scenes of `splits` (names, or {name: load_source keywords}) as a dataset cache in cfg.root (written by
    data.CacheWriter, read by data.load_scenes / data.SceneDataset), streamed log by log: at most one log's scenes
    are in memory, and a killed or stopped conversion continues where it stopped when run again (CacheWriter's
    resume). Anchors are copied from anchors_root (e.g. the synthetic cache the planners were trained on) when it has
    them, else fitted on the train split's experts (else the first split's); S*_sim of the n_anchors anchors on
    cfg.workers processes. What was read and skipped is printed in one line and kept in meta.json and skipped.tsv.
    Skips the work when cfg.root already holds this source, CONVERSION and config."""
    root, conf = Path(cfg.root), data.cache_config(cfg)
    src_root = src_root or (os.environ.get("OPENSCENE_DATA_ROOT", "") if kind == "navsim" else "")
    splits = splits if isinstance(splits, dict) else {sp: dict(split=sp) for sp in splits}
    report = Report()
    units = {sp: source_units(kind, src_root, sp, cfg, report, **({**navsim, **kw} if kind == "navsim" else {}))
             for sp, kw in splits.items()}
    source = json.loads(json.dumps(dict(kind=kind, root=str(Path(src_root).resolve()), splits=splits,
                                        conversion=CONVERSION, n_anchors=n_anchors,
                                        inputs=fingerprint([u for us in units.values() for u in us]), **navsim),
                                   default=str))
    if data.is_cache(root):
        meta = json.loads((root / "meta.json").read_text())
        if meta.get("config") == conf and meta.get("source") == source and meta.get("format") == data.FORMAT_VERSION:
            print((meta.get("report") or {}).get("line", f"{root}: cached"))
            return root
    t0 = time.time()
    sizes = sorted(set(cfg.anchor_sizes) | {n_anchors})
    with data.CacheWriter(root, conf, cfg.shard_size, resume=source) as w:
        if w.done:
            print(f"{root}: continuing an interrupted conversion ({sum(map(len, w.done.values()))} scenes kept)")
        anchors, experts = {}, None
        for n in sizes:
            src = Path(anchors_root) / f"anchors_{n}.npy" if anchors_root else None
            if src and src.exists():
                anchors[n] = np.load(src)
            else:
                if experts is None:                    # the train split's experts (else the first split's)
                    fit = units.get("train") or next(iter(units.values()))
                    experts = np.concatenate([u.experts() for u in tqdm(fit, desc="experts for the anchors",
                                                                        unit="log", leave=False)])
                anchors[n] = data.fit_anchors(experts, n, cfg.heading_scale, cfg.seed)
            w.save_anchors(n, anchors[n])
        counts = {}
        try:
            # forkserver, not fork: cv2 may already run threads in this process (camera images)
            with data.worker_pool(cfg.workers, start="forkserver") as pool:
                for split, us in units.items():
                    done, cap = w.done.get(split, set()), splits[split].get("max_scenes")
                    counts[split] = len(done)
                    for u in tqdm(us, desc=f"{kind} {split}", unit="log"):
                        if cap and counts[split] >= cap:
                            break
                        sc = u.load(done)[:cap - counts[split] if cap else None]
                        if sc:
                            jobs = [(s.metric_cache, anchors[n_anchors], cfg.ep_mode) for s in sc]
                            w.add(split, sc, {n_anchors: data.pool_map(pool, data.targets_job, jobs,
                                                                        f"S_star {u.name[:30]} N={n_anchors}")})
                            counts[split] += len(sc)
        except KeyboardInterrupt:
            raise RuntimeError(f"conversion of {kind} {src_root} interrupted; its complete shards are kept in "
                               f"{w.dir}: run the same command again to continue") from None
        line = report.line(f"{kind} {src_root}") + f"; details in {root / 'skipped.tsv'}"
        print(line)
        empty = [sp for sp, c in counts.items() if not c]
        if empty:
            raise LogFormatError(f"{kind} {src_root}: no scene of split {', '.join(empty)} could be read ({line})")
        w.write_text("skipped.tsv", report.tsv())
        return w.close(counts=counts, redraws={}, time_s={"total": round(time.time() - t0, 1)}, workers=1,
                       source=source, report=dict(line=line, skipped=report.counts(),
                                                  read={f"{s}/{log}": n for (s, log), n in report.read.items()}))
