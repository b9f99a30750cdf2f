"""The nuScenes reader, through ScenarioNet: one scenario pickle (nuScenes converter of May 2023), read with the
restricted unpickler -> data.Scene samples every 0.5 s (nuScenes' 2 Hz keyframes) where 1.5 s of history and 5 s of
future exist; bev input only, no devkit.

    from real import nuscenes
    nuscenes.load_scenarionet("../shared/real/nuscenes_scenarionet/<scenario>.pkl", data.DataConfig(image_hw=None))
"""
from typing import List

import numpy as np

from data import DataConfig, Scene
from real.scene import (LogFormatError, _map_dict, ego_status, lane_center, make_scene, one_line, safe_load,
                        track_velocity)


SN_TYPES = {"VEHICLE": "vehicle", "PEDESTRIAN": "pedestrian", "CYCLIST": "bicycle", "TRAFFIC_CONE": "traffic_cone",
            "TRAFFIC_BARRIER": "barrier"}
SN_INDEX = ("dataset_summary.pkl", "dataset_mapping.pkl")    # a ScenarioNet folder's index files, not scenarios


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
    road_map = scenarionet_map(sd["map_features"])
    return [make_scene(f"nus-{sd['id']}-{i:03d}", "nuscenes", ego[i - 15:i + 41:5], *ego_status(*ego[i - 5:i + 6:5]),
                       None, [(tid, typ, b[i:i + 51:5], v[i:i + 51:5]) for tid, typ, b, v in tracks], road_map, cfg,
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
