"""The Argoverse 2 reader: one AV2 log folder (an annotation table of any name, city_SE3_egovehicle.feather,
map/log_map_archive_*.json) -> data.Scene samples every 0.5 s where 1.5 s of history and 5 s of future exist; bev
input only, no devkit (pyarrow for the feather files).

    from real import av2
    av2.load_av2("../shared/real/av2/<log>", data.DataConfig(image_hw=None))
"""
import json
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from data import DataConfig, Scene
from real.scene import (FUT, KEY, LogFormatError, _map_dict, ego_status, lane_center, make_scene, one_line,
                        quat_matrix, quat_yaw, track_velocity, wrap)


# AV2 categories -> NAVSIM object types; other AV2 classes (SIGN, STOP_SIGN, DOG, ANIMAL, ...) -> generic_object
AV2_TYPES = {**{k: "vehicle" for k in ("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "SCHOOL_BUS", "ARTICULATED_BUS",
                                         "TRUCK", "BOX_TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER", "RAILED_VEHICLE")},
             **{k: "pedestrian" for k in ("PEDESTRIAN", "STROLLER", "WHEELCHAIR", "OFFICIAL_SIGNALER")},
             **{k: "bicycle" for k in ("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE",
                                       "WHEELED_RIDER")},
             **{k: "czone_sign" for k in ("MESSAGE_BOARD_TRAILER", "MOBILE_PEDESTRIAN_SIGN", "TRAFFIC_LIGHT_TRAILER")},
             "CONSTRUCTION_CONE": "traffic_cone", "BOLLARD": "barrier", "CONSTRUCTION_BARREL": "barrier"}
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
    road_map = av2_map(map_path)
    route, scenes = at(tp[(tp >= sweeps[0]) & (tp <= sweeps[-1])])[:, :2], []
    for i in range(15, len(sweeps) - 50, 5):
        poses = at(sweeps[i] + 5e8 * np.arange(-3, FUT + 1))          # exact 0.5 s spacing from the pose table
        objects = [(uid, typ, np.array([rows.get(i + 5 * j, np.zeros(7)) for j in range(KEY)]),
                    np.array([i + 5 * j in rows for j in range(KEY)])) for uid, (typ, rows) in tracks.items()]
        scenes.append(make_scene(f"av2-{log_dir.name[:8]}-{i:03d}", "av2", poses, *ego_status(*poses[2:5]), None,
                                 objects, road_map, cfg, route, vehicle="av2"))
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
