"""NAVSIM v1.1's data: OpenScene log pickles (the scene-filter YAML's windows, token = frame 3; the map from a
provider: the nuPlan map API, NAVSIM's metric cache or given map dicts) and the per-token exports of
real/navsim_bridge.py (NAVSIM's own SceneLoader and metric cache, read here with numpy alone) -> data.Scene.

    from real import openscene
    openscene.scene_windows(openscene.read_log("navsim_logs/test/<log>.pkl"))     # [(token, 14 frames)]
    openscene.scene_from_export("exports/navtest/<log>/<token>.npz", cfg)         # one exported token
"""
import json
import os
from pathlib import Path
from typing import Dict, List, Optional

import cv2
import numpy as np

import scorer
import world
from data import DataConfig, Scene
from real.scene import (FUT, HIST, KEY, NUMPY_GLOBALS, RADIUS, LogFormatError, _map_dict, make_scene, one_line,
                        quat_yaw, render_bev, rotate, safe_load, to_global)
from scorer import MetricCache


INSTALL_NAVSIM = ("NAVSIM v1.1 and nuplan-devkit v1.2 live in their own environment (docs/navsim.md: git sources, "
                  "not pip install navsim); run `python -m real.navsim_bridge export` there and pass the export folder as "
                  "--navsim_root (reading OpenScene logs here needs the nuPlan map API and NUPLAN_MAPS_ROOT)")
# OpenScene logs are pickled with pickle.HIGHEST_PROTOCOL (5): their arrays come back through numpy's _frombuffer
# (numpy refuses object arrays from a buffer, so allowing it runs no code); numpy 2 writes the same names as
# numpy._core.*
OPENSCENE_GLOBALS = NUMPY_GLOBALS | {("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
                                     ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer")}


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
    dyn, road_map = np.asarray(f0["ego_dynamic_state"], np.float64), map_provider(token, window, poses[HIST - 1])
    camera = None
    if sensor_root and cfg.image_hw:
        try:
            camera = stitch_cameras(f0, sensor_root, cfg.image_hw)
        except FileNotFoundError as e:
            raise SkipScene(f"missing_sensor_blob: {e}") from None
    return make_scene(token, f"navsim-{f0['map_location']}", poses, dyn[:2], dyn[2:4], f0["driving_command"],
                      window_objects(window), road_map, cfg, reference=road_map.get("reference"), camera=camera)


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
                         centerline=world.resample(np.concatenate(path)) if path else None,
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
        road_map = _map_dict(drivable=[d[0] for d in drv], drivable_types=[d[1] for d in drv],
                             drivable_holes=[d[2] for d in drv], lanes=[p for _, p in lanes],
                             lane_ids=[i for i, _ in lanes], lane_centers=[],               # BEV: no class 3
                             route_lane_ids=[str(i) for i in mc.route_lane_ids],
                             centerline=np.array([[s.x, s.y, s.heading] for s in mc.centerline.discrete_path]))
        return dict(road_map, reference=world.to_local(ref, pose0))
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


LOCAL_POSES = ("history", "future", "pdm_closed")   # relative to the ego's rear axle
LOCAL_BOUND = 1e3          # m: 5 s of driving stays well within it
HEADING_BOUND = 2 * np.pi + 1e-6   # rad: a quaternion yaw or a wrapped difference of two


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
    for key in LOCAL_POSES:                          # poses relative to the ego: within a km, headings within 2 pi
        v = np.asarray(a[key], np.float64) if key in a else np.zeros((0, 3))
        if v.size and np.abs(v[..., :2]).max() > LOCAL_BOUND:
            raise SkipScene(f"bad_value: token {token}: {key} holds a local pose {np.abs(v[..., :2]).max():.3g} m "
                            f"from the ego, beyond {LOCAL_BOUND:g}")
        if v.size and np.abs(v[..., 2]).max() > HEADING_BOUND:
            raise SkipScene(f"bad_value: token {token}: {key} holds a heading of {np.abs(v[..., 2]).max():.3g} rad")
    heads = np.r_[np.asarray(a["mc_ego"], np.float64)[2:3], np.asarray(a.get("ego_poses", np.zeros((0, 3))))[:, 2]]
    if heads.size and np.abs(heads).max() > HEADING_BOUND:
        raise SkipScene(f"bad_value: token {token}: an ego heading of {np.abs(heads).max():.3g} rad")
    if "driving_command" in a:
        cmd = np.asarray(a["driving_command"], np.float64)
        if cmd.size and (not np.isin(cmd, (0.0, 1.0)).all() or not (cmd.sum(-1) == 1).all()):
            raise SkipScene(f"bad_value: token {token}: driving_command is not one-hot")


def _export_scene(a, meta, cfg, sensor_root) -> Scene:
    check_export_values(a, meta.get("token"))
    p0 = np.asarray(a["mc_ego"], np.float64)[:3]                     # the metric cache's ego: NAVSIM scores from it

    def loc(x):
        return world.to_local(np.asarray(x, np.float64), p0)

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
    road_map = _map_dict(drivable=[ext[i] for i in drv], drivable_types=[types[i] for i in drv],
                         drivable_holes=[holes.get(i, []) for i in drv], lanes=[ext[i] for i in lane],
                         lane_ids=[ids[i] for i in lane], lane_centers=[centerline],    # BEV class 3: the route only
                         intersections=[ext[i] for i, t in enumerate(types) if t == "INTERSECTION"],
                         road_from_drivable=True)
    return Scene(str(meta["token"]), f"navsim-{meta.get('map_location', 'unknown')}",
                 np.asarray(a["history"], np.float64)[-HIST:], np.asarray(a["ego_velocity"], np.float64)[-1],
                 np.asarray(a["ego_acceleration"], np.float64)[-1],
                 np.asarray(a["driving_command"], np.float32)[-1], future[:FUT], camera,
                 render_bev(road_map, p0, cache, cfg), cache, False)
