"""The bridge between a NAVSIM v1.1 environment and this project: plain arrays out, our planner and a submission in.

NAVSIM v1.1 pins Python 3.9, torch 2.0.1 and numpy 1.23; this project runs on torch 2.13 and numpy 2. Pickles do not
cross that line (numpy 2 pickles name `numpy._core`, which numpy 1.23 lacks), so the two environments exchange only
npz files written with allow_pickle=False, JSON, and torch state dicts that load with weights_only=True. This file
runs INSIDE the NAVSIM environment. Of this project it imports model.py and config.py only (torch, the standard
library; Python 3.9 / torch 2.0.1 syntax and APIs); everything else is numpy, cv2 and NAVSIM.

    # NAVSIM v1.1 + nuplan-devkit v1.2 on PYTHONPATH (docs/navsim.md builds that environment), run from this
    # repository's root; everything is written under W, outside the repository
    W=$NAVSIM_EXP_ROOT/emplan
    F=$NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/train_test_split/scene_filter

    # 1. per-token plain arrays for real/openscene.py (NAVSIM's SceneLoader and metric cache; resumable, skip-and-count)
    python -m real.navsim_bridge export --navsim-logs $OPENSCENE_DATA_ROOT/navsim_logs/trainval \
        --sensor-blobs $OPENSCENE_DATA_ROOT/sensor_blobs/trainval --metric-cache $NAVSIM_EXP_ROOT/metric_cache_navtrain \
        --scene-filter $F/navtrain.yaml --out $W/exports/navtrain    # the same for navtest -> $W/exports/navtest
    #    then, in the project's environment: python pretrain.py --source navsim --navsim_root $W/exports

    # 2. EMPlan in NAVSIM's own scripts (the planner: python evaluate.py --export $W/emplan_navsim.pt, project env)
    python -m real.navsim_bridge agent-yaml --out $W/navsim_config --checkpoint $W/emplan_navsim.pt   # prints the
                                                                                         # run_pdm_score.py lines

    # 3. NAVSIM's submission pickle, checked against the split (our planner, or plans npz: tokens, plans (N, 8, 3))
    python -m real.navsim_bridge submission --checkpoint $W/emplan_navsim.pt --split $F/navtest.yaml \
        --out $W/submission.pkl --navsim-logs $OPENSCENE_DATA_ROOT/navsim_logs/test \
        --sensor-blobs $OPENSCENE_DATA_ROOT/sensor_blobs/test \
        --team-name EMPlan --authors "A. One, B. Two" --email a@b.c --institution X --country Y

Export format: `<out>/<log_name>/<token>.npz` per token (np.load(f, allow_pickle=False) reads it), written
atomically, and index.tsv (token, log_name, timestamp_us), skipped.tsv (log_name, token, reason), summary.json
(format, counts, the scene filter, the sensor_blobs folder). Frames: "global" = the nuPlan map frame (m, rad, heading
CCW from +x); "local" = the current (frame 3) rear-axle frame, x forward, y left. Poses are rear-axle poses.

    meta                 () str   JSON: format, token, log_name, map_location, scene_token, roadblock_ids,
                                  frame_tokens, cameras (per history frame {CAM_*: path relative to sensor_blobs})
    timestamps           (F,)     int64 us of the F = 4 + num_future_frames frames (index 3 = now)
    ego_poses            (F, 3)   global poses of every frame (from ego2global, heading = quaternion yaw)
    history              (4, 3)   local poses at -1.5, -1.0, -0.5, 0 s (NAVSIM get_history_trajectory)
    future               (F-4, 3) local human poses at 0.5 .. 5.0 s (get_future_trajectory; the first 8 = the expert)
    ego_velocity         (4, 2)   body-frame vx, vy of the history frames (NAVSIM's float32 EgoStatus; last = now)
    ego_acceleration     (4, 2)   body-frame ax, ay
    driving_command      (4, 4)   one-hot (left, straight, right, unknown) of the history frames
    camera               (H, W, 3) uint8, only with --image-hw: TransFuser's L0[28:-28, 416:-416] | F0[28:-28] |
                                  R0[28:-28, 416:-416] strip of frame 3, resized (cv2 INTER_AREA); without it
                                  real/openscene.py stitches the same strip from the sensor blobs
    -- from NAVSIM's metric cache (what pdm_score scores against), global frame --
    mc_ego               (7,)     x, y, heading, vx, vy, ax, ay of the initial EgoState (rear axle; vel/acc body frame)
    obj_tokens           (M,)     track tokens, in order of first appearance
    obj_types            (M,)     vehicle | pedestrian | bicycle | traffic_cone | barrier | czone_sign | generic_object
    obj_boxes            (M, 11, 7) x, y, heading, length, width, vx, vy at keyframes 0, 0.5, .., 5 s: the box of the
                                  observation's 10 Hz frame 5k (centre, heading from its polygon), length / width and
                                  velocity of the track's first appearance (what the scorer uses); 0 where absent
    obj_present          (M, 11)  bool
    map_ids, map_types   (P,)     drivable-map polygons: ROADBLOCK | LANE | LANE_CONNECTOR | INTERSECTION | CARPARK_AREA
    ring_xy              (V, 2)   all ring vertices, not closed (the first vertex is not repeated)
    ring_sizes           (R,)     vertices per ring; ring_owner (R,) its polygon index; ring_is_hole (R,) bool
    centerline           (C, 3)   the route centerline (PDMPath discrete path: x, y, heading)
    route_lane_ids       (L,)     on-route lane ids
    pdm_closed_states    (41, 3)  PDM-Closed at 0..4 s, 10 Hz, global (as pdm_score samples it)
    pdm_closed           (8, 3)   PDM-Closed at 0.5..4.0 s, local (scorer.MetricCache.reference)

A token is skipped and counted, never aborting the run, when it has no metric cache entry, its metric cache does not
load, its window has a frame gap (not 0.5 s apart) or a camera blob of the current frame is missing; an unreadable log
is skipped as a whole.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import lzma
import os
import pickle
import sys
import tempfile
from collections import Counter
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch
from tqdm import tqdm

ENVIRONMENT = ("real.navsim_bridge runs inside NAVSIM v1.1's own environment: navsim and nuplan-devkit on "
               "PYTHONPATH, numpy 1.23.4 (docs/navsim.md, 'The environment'); this Python lacks")
try:
    from nuplan.common.actor_state.state_representation import StateSE2
    from nuplan.common.actor_state.tracked_objects_types import AGENT_TYPES
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import AgentInput, Scene, SceneFilter, SensorConfig, Trajectory
    from navsim.common.dataloader import MetricCacheLoader, SceneLoader
    from navsim.evaluate.pdm_score import get_trajectory_as_array
    from navsim.planning.scenario_builder.navsim_scenario_utils import tracked_object_types
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_geometry_utils import (
        convert_absolute_to_relative_se2_array,
    )
except ImportError as _e:                     # the project's environment: one line naming the one this file needs
    if __name__ == "__main__":
        sys.exit(f"{ENVIRONMENT} {_e.name or _e}")
    raise ImportError(f"{ENVIRONMENT} {_e.name or _e}") from None


def _our_modules():
    """config.py and model.py of this repository. NAVSIM's scripts run with their own folder first on sys.path, and
    that folder holds a package named `config` (hydra's configs): this repository goes first while they import."""
    repo = str(Path(__file__).resolve().parents[1])
    sys.path.insert(0, repo)
    try:
        import config as our_config
        import model as our_model
    finally:
        sys.path.remove(repo)
    for m in (our_config, our_model):
        if Path(m.__file__).resolve().parent != Path(repo):
            raise ImportError(f"navsim_bridge: `{m.__name__}` resolves to {m.__file__}, not this repository's")
    return our_config, our_model


config_lib, model_lib = _our_modules()

FORMAT = "emplan-navsim-export/2"          # real/openscene.py reads every emplan-navsim-export/ version it knows
AGENT_FORMAT = "emplan-navsim-agent/1"     # evaluate.py --export
KEYFRAMES = 11                            # 0..5 s at 2 Hz: the metric cache's observation frames 0, 5, .., 50
TYPE_NAMES = {v: k for k, v in tracked_object_types.items()}
TRANSFUSER_CAMS = ("CAM_L0", "CAM_F0", "CAM_R0")
CROPS = (slice(416, -416), slice(None), slice(416, -416))   # TransFuser's columns of L0, F0, R0 (rows 28:-28)
SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)   # NAVSIM's 8 poses at 0.5 s


class BridgeError(ValueError):
    """A bad input to the bridge; the message is one line."""


# ------------------------------------------------------------------------------------------------ scenes
class _SceneWithoutMap(Scene):
    """NAVSIM's Scene built from log frames without the nuPlan map database: the metric cache already carries the map
    the scorer uses, so export needs none. Everything else is Scene.from_scene_dict_list unchanged."""

    @classmethod
    def _build_map_api(cls, map_name):
        return None


def scene_without_map(loader: SceneLoader, token: str) -> Scene:
    """loader.get_scene_from_token(token), minus the map API (which needs NUPLAN_MAPS_ROOT and the map files)."""
    f = loader._scene_filter
    return _SceneWithoutMap.from_scene_dict_list(loader.scene_frames_dicts[token], loader._sensor_blobs_path,
                                                 num_history_frames=f.num_history_frames,
                                                 num_future_frames=f.num_future_frames,
                                                 sensor_config=SensorConfig.build_no_sensors())


def load_scene_filter(path, **overrides) -> SceneFilter:
    """A NAVSIM scene-filter YAML (train_test_split/scene_filter/*.yaml) -> SceneFilter, without hydra."""
    import yaml
    try:
        d = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise BridgeError(f"{path}: not a readable scene-filter YAML ({type(e).__name__})") from None
    if not isinstance(d, dict) or "num_history_frames" not in d:
        raise BridgeError(f"{path}: not a NAVSIM scene filter (no num_history_frames)")
    fields = {f.name for f in dataclasses.fields(SceneFilter)}
    return SceneFilter(**{**{k: v for k, v in d.items() if k in fields}, **overrides})


def frame_gap(frames) -> Optional[float]:
    """The first spacing (s) of a window's frames that is not 0.5 s (+-0.1 s), or None."""
    dt = np.diff([int(f["timestamp"]) for f in frames]) / 1e6
    bad = np.flatnonzero(np.abs(dt - 0.5) > 0.1)
    return float(dt[bad[0]]) if len(bad) else None


def missing_blobs(frame, sensor_root, cameras) -> List[str]:
    """Relative paths of the requested camera blobs of one frame (the current one: what our planner sees) that are
    not on disk."""
    out = []
    for cam in cameras:
        rel = (frame.get("cams") or {}).get(cam, {}).get("data_path")
        if rel is None or not (Path(sensor_root) / rel).is_file():
            out.append(str(rel or f"{cam} (not in the log)"))
    return out


def stitch(images: Sequence[np.ndarray], hw) -> np.ndarray:
    """TransFuser's camera strip from the RGB images of L0, F0, R0: uint8 (H, W, 3), as real.stitch_cameras makes it
    from the sensor blobs (crop rows 28:-28 and CROPS columns, concatenate, cv2 INTER_AREA resize)."""
    import cv2
    crops = [np.asarray(img)[28:-28, cols, :3] for img, cols in zip(images, CROPS)]
    return cv2.resize(np.concatenate(crops, 1), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def stitch_blobs(frame, sensor_root, hw) -> np.ndarray:
    """The strip of one frame from its sensor blobs (cv2 decoding, as real.stitch_cameras)."""
    import cv2
    imgs = [cv2.imread(str(Path(sensor_root) / frame["cams"][cam]["data_path"]), cv2.IMREAD_COLOR)
            for cam in TRANSFUSER_CAMS]
    return stitch([cv2.cvtColor(img, cv2.COLOR_BGR2RGB) for img in imgs], hw)


# ------------------------------------------------------------------------------------------------ metric cache


# ------------------------------------------------------------------------------------------------ metric cache
def observation_keyframes(mc):
    """Objects of the metric cache's observation at the 11 keyframes -> tokens, types, boxes (M, 11, 7), present."""
    unique = mc.observation.unique_objects
    tokens, boxes = [], {}
    for k in range(KEYFRAMES):
        occ = mc.observation[5 * k]
        for token in occ.tokens:
            if "red_light" in token:          # v1.1's observation has none; kept out of the object arrays anyway
                continue
            if token not in boxes:
                tokens.append(token)
                boxes[token] = np.zeros((KEYFRAMES, 8))
            c = np.asarray(occ[token].exterior.coords)[:4]        # FL, RL, RR, FR (OrientedBox.all_corners)
            fl, rl = c[0], c[1]
            boxes[token][k, :3] = c.mean(0)[0], c.mean(0)[1], np.arctan2(fl[1] - rl[1], fl[0] - rl[0])
            boxes[token][k, 7] = 1.0
    types, out = [], np.zeros((len(tokens), KEYFRAMES, 7))
    for i, token in enumerate(tokens):
        obj = unique[token]
        moving = obj.tracked_object_type in AGENT_TYPES
        v = (obj.velocity.x, obj.velocity.y) if moving else (0.0, 0.0)
        types.append(TYPE_NAMES[obj.tracked_object_type])
        b = boxes[token]
        out[i, :, :3] = b[:, :3]
        out[i, :, 3:] = (obj.box.length, obj.box.width, v[0], v[1])
        out[i] *= b[:, 7:8]
    present = np.array([boxes[t][:, 7] > 0 for t in tokens], bool).reshape(-1, KEYFRAMES)
    return tokens, types, out, present


def drivable_map_arrays(mc) -> Dict[str, np.ndarray]:
    """PDMDrivableMap (ids, SemanticMapLayer types, shapely polygons) -> ragged ring arrays."""
    dm = mc.drivable_area_map
    ids, types, xy, sizes, owner, hole = [], [], [], [], [], []
    for token, layer, geom in zip(dm._tokens, dm.map_types, dm._geometries):
        for poly in getattr(geom, "geoms", [geom]):             # a MultiPolygon becomes one entry per part
            ids.append(str(token))
            types.append(layer.name)
            for is_hole, ring in [(False, poly.exterior)] + [(True, r) for r in poly.interiors]:
                pts = np.asarray(ring.coords)[:-1, :2]
                xy.append(pts)
                sizes.append(len(pts))
                owner.append(len(ids) - 1)
                hole.append(is_hole)
    return dict(map_ids=np.array(ids, dtype=str), map_types=np.array(types, dtype=str),
                ring_xy=np.concatenate(xy) if xy else np.zeros((0, 2)), ring_sizes=np.array(sizes, np.int64),
                ring_owner=np.array(owner, np.int64), ring_is_hole=np.array(hole, bool))


def metric_cache_arrays(mc) -> Dict[str, np.ndarray]:
    """Everything pdm_score reads from a NAVSIM MetricCache, as plain global-frame arrays (see the module docstring)."""
    ego = mc.ego_state
    rear, dyn = ego.rear_axle, ego.dynamic_car_state
    tokens, types, boxes, present = observation_keyframes(mc)
    states = get_trajectory_as_array(mc.trajectory, TrajectorySampling(num_poses=40, interval_length=0.1),
                                     ego.time_point)[:, :3]      # (41, 3): what pdm_score hands the simulator
    local = convert_absolute_to_relative_se2_array(StateSE2(rear.x, rear.y, rear.heading), states[5::5])
    cl = np.array([[p.x, p.y, p.heading] for p in mc.centerline.discrete_path], np.float64).reshape(-1, 3)
    return dict(mc_ego=np.array([rear.x, rear.y, rear.heading, dyn.rear_axle_velocity_2d.x,
                                 dyn.rear_axle_velocity_2d.y, dyn.rear_axle_acceleration_2d.x,
                                 dyn.rear_axle_acceleration_2d.y], np.float64),
                obj_tokens=np.array(tokens, dtype=str), obj_types=np.array(types, dtype=str), obj_boxes=boxes,
                obj_present=present, centerline=cl,
                route_lane_ids=np.array([str(i) for i in mc.route_lane_ids], dtype=str),
                pdm_closed_states=states, pdm_closed=local, **drivable_map_arrays(mc))



# ------------------------------------------------------------------------------------------------ export
def export_token(loader: SceneLoader, token, mc, sensor_root, image_hw=None) -> Dict[str, np.ndarray]:
    """One token -> the arrays of the export format (module docstring)."""
    frames = loader.scene_frames_dicts[token]
    scene, f = scene_without_map(loader, token), loader._scene_filter
    now, hist = f.num_history_frames - 1, scene.frames[:f.num_history_frames]
    meta = dict(format=FORMAT, token=token, log_name=frames[now]["log_name"], map_location=frames[now]["map_location"],
                scene_token=frames[now]["scene_token"], roadblock_ids=list(map(str, frames[now]["roadblock_ids"])),
                frame_tokens=[fr["token"] for fr in frames],
                cameras=[{c: d["data_path"] for c, d in fr["cams"].items()} for fr in frames[:f.num_history_frames]])
    out = dict(meta=np.array(json.dumps(meta)), timestamps=np.array([int(fr["timestamp"]) for fr in frames], np.int64),
               ego_poses=np.stack([fr.ego_status.ego_pose for fr in scene.frames]).astype(np.float64),
               history=np.asarray(scene.get_history_trajectory().poses, np.float64),
               ego_velocity=np.stack([fr.ego_status.ego_velocity for fr in hist]).astype(np.float64),
               ego_acceleration=np.stack([fr.ego_status.ego_acceleration for fr in hist]).astype(np.float64),
               driving_command=np.stack([np.asarray(fr.ego_status.driving_command, np.float32) for fr in hist]),
               **metric_cache_arrays(mc))
    out["future"] = np.asarray(scene.get_future_trajectory().poses, np.float64).reshape(-1, 3)
    if image_hw:
        out["camera"] = stitch_blobs(frames[now], sensor_root, image_hw)
    return out


def save_npz(path: Path, arrays):
    """np.savez without pickles, to a temporary name first, so a killed run never leaves a partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def export(navsim_logs, sensor_blobs, metric_cache, scene_filter: SceneFilter, out, cameras=TRANSFUSER_CAMS,
           image_hw=None, max_tokens=None, filter_name="the scene filter") -> dict:
    """Write <out>/<log>/<token>.npz for every token of the filtered logs (module docstring). One log is in memory at
    a time; tokens already in <out> are kept (a killed run continues). Returns the counts (also in summary.json). A
    filter that matches no token of the logs is a BridgeError naming it (filter_name) and the folder; nothing stays
    written."""
    navsim_logs, out = Path(navsim_logs), Path(out)
    if not navsim_logs.is_dir():
        raise BridgeError(f"{navsim_logs}: no such folder of OpenScene logs (navsim_logs/<split>)")
    if not (Path(metric_cache) / "metadata").is_dir():
        raise BridgeError(f"{metric_cache}: not a NAVSIM metric cache (no metadata/ folder); build it with run_metric_caching.py (docs/navsim.md)")
    if image_hw and tuple(cameras) != TRANSFUSER_CAMS:
        raise BridgeError("--image-hw stitches CAM_L0, CAM_F0, CAM_R0: keep --cameras at its default")
    if scene_filter.num_history_frames != 4 or scene_filter.num_future_frames < 10:
        raise BridgeError(f"scene filter with {scene_filter.num_history_frames} history / "
                          f"{scene_filter.num_future_frames} future frames: the export needs 4 / 10 (a split without "
                          "futures is for submissions only: use `submission`)")
    new_out = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        cache = MetricCacheLoader(Path(metric_cache))
    except (OSError, IndexError) as e:
        raise BridgeError(f"{metric_cache}/metadata: no readable metric-cache index ({type(e).__name__})") from None
    cached = set(cache.tokens)
    logs = all_logs = sorted(p for p in navsim_logs.iterdir() if p.suffix == ".pkl")
    if scene_filter.log_names is not None:
        logs = [p for p in logs if p.stem in set(scene_filter.log_names)]
    index_path = out / "index.tsv"
    new_index = not index_path.exists()
    if new_index:
        index_path.write_text("token\tlog_name\ttimestamp_us\n")
    indexed = {line.split("\t")[0] for line in index_path.read_text().splitlines()[1:]}
    counts, skipped, done, matched = Counter(), [], 0, 0
    with open(index_path, "a") as index:
        for log in tqdm(logs, desc="logs", unit="log"):
            try:                              # NAVSIM's own loader, one log at a time (bounded memory)
                loader = SceneLoader(navsim_logs, Path(sensor_blobs), dataclasses.replace(scene_filter,
                                     log_names=[log.stem]), SensorConfig.build_no_sensors())
            except Exception as e:            # noqa: BLE001 (a damaged pickle raises almost anything)
                counts["unreadable_log"] += 1
                skipped.append((log.stem, "-", f"unreadable_log: {type(e).__name__}"))
                continue
            matched += len(loader.tokens)
            for token in tqdm(loader.tokens, desc=log.stem[:40], leave=False, unit="token"):
                frames = loader.scene_frames_dicts[token]
                now = frames[scene_filter.num_history_frames - 1]
                path = out / log.stem / f"{token}.npz"
                if path.exists():
                    counts["resumed"] += 1
                    if token not in indexed:      # written, but the run died before its index line
                        index.write(f"{token}\t{log.stem}\t{int(now['timestamp'])}\n")
                    continue
                gap = frame_gap(frames)
                lost = missing_blobs(now, sensor_blobs, cameras)
                reason = ("no_metric_cache" if token not in cached else f"frame_gap: {gap:.2f} s" if gap is not None
                          else f"missing_sensor_blob: {lost[0]}" if lost else None)
                if reason is None:
                    try:
                        mc = cache.get_from_token(token)
                    except (OSError, EOFError, lzma.LZMAError, pickle.UnpicklingError, AttributeError) as e:
                        reason = f"bad_metric_cache: {type(e).__name__}"
                if reason is not None:
                    counts[reason.split(":")[0]] += 1
                    skipped.append((log.stem, token, reason))
                    continue
                save_npz(path, export_token(loader, token, mc, sensor_blobs, image_hw))
                index.write(f"{token}\t{log.stem}\t{int(now['timestamp'])}\n")
                index.flush()
                counts["written"] += 1
                done += 1
                if max_tokens and done >= max_tokens:
                    break
            del loader
            if max_tokens and done >= max_tokens:
                break
    if not matched:                           # nothing to export: leave nothing behind, say what matched nothing
        if new_index:
            index_path.unlink()
        if new_out and not any(out.iterdir()):
            out.rmdir()
        raise BridgeError(no_token(filter_name, scene_filter, all_logs, navsim_logs, counts["unreadable_log"]))
    with open(out / "skipped.tsv", "w") as fh:
        fh.write("log_name\ttoken\treason\n" + "".join("\t".join(row) + "\n" for row in skipped))
    summary = dict(format=FORMAT, written=counts.pop("written", 0), resumed=counts.pop("resumed", 0),
                   skipped=dict(sorted(counts.items())), logs=len(logs), sensor_blobs=str(Path(sensor_blobs).resolve()),
                   scene_filter={k: v for k, v in dataclasses.asdict(scene_filter).items() if k not in ("tokens",
                                                                                                        "log_names")})
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def no_token(filter_name, scene_filter, all_logs, navsim_logs, unreadable=0) -> str:
    """The one line for a scene filter that matches no token: the logs in the folder, those the filter names."""
    named = "" if scene_filter.log_names is None else \
        f", {sum(p.stem in set(scene_filter.log_names) for p in all_logs)} of them named by the filter"
    bad = f", {unreadable} unreadable" if unreadable else ""
    return (f"{filter_name} matches no token of the {len(all_logs)} log(s) in {Path(navsim_logs).resolve()}{named}"
            f"{bad}; nothing was written")


# ------------------------------------------------------------------------------------------------ agent
def load_agent_checkpoint(path):
    """The planner export of `python evaluate.py --export` (torch.load(weights_only=True): state_dict, anchors
    (N, 8, 3), config JSON) -> (model in eval mode, config dict). A BEV-ground-truth-input planner is refused: it
    would read the privileged BEV raster, which a NAVSIM agent is never given."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:                    # noqa: BLE001 (torch raises many types for a bad file)
        raise BridgeError(f"{path}: not a weights-only planner export ({type(e).__name__}); write one with "
                          "`python evaluate.py --export PATH`") from None
    if not isinstance(ck, dict) or not {"state_dict", "anchors", "config"} <= set(ck):
        raise BridgeError(f"{path}: expected keys state_dict, anchors, config (python evaluate.py --export)")
    try:
        config = json.loads(ck["config"])
        mcfg = config_lib.from_dict(model_lib.ModelConfig, config["model"], f"{path}: model")
    except (TypeError, ValueError, KeyError) as e:
        raise BridgeError(f"{path}: its config does not fit this model.py ({e})") from None
    if mcfg.input_mode == "bev" and mcfg.variant != "ego_mlp":
        raise BridgeError(f"{path}: input_mode 'bev' reads the ground-truth BEV raster, a privileged input: not a "
                          "valid NAVSIM agent (train with --model.input_mode camera)")
    if mcfg.past_frame:
        raise BridgeError(f"{path}: reads the camera strip 0.5 s earlier too (--data.past_frame), which this agent "
                          "does not feed yet; export a planner trained without it")
    anchors = ck["anchors"]
    if mcfg.variant == "emplan" and tuple(anchors.shape) != (mcfg.n_anchors, mcfg.T, 3):
        raise BridgeError(f"{path}: anchors of shape {tuple(anchors.shape)}, expected ({mcfg.n_anchors}, 8, 3)")
    net = model_lib.build_model(mcfg, anchors if mcfg.variant == "emplan" else None)
    try:
        net.load_state_dict(ck["state_dict"])
    except RuntimeError as e:
        raise BridgeError(f"{path}: weights do not fit its model config ({str(e).splitlines()[0]})") from None
    return net.eval(), config


class EMPlanAgent(AbstractAgent):
    """EMPlan (or a baseline of model.py) as a NAVSIM agent, for run_pdm_score.py and
    run_create_submission_pickle.py: our network from the planner export, fed what our data feeds it, the stitched
    L0 | F0 | R0 strip of the current frame (real.stitch_cameras) and the status (command, velocity, acceleration)
    of the current EgoStatus."""

    requires_scene = False

    def __init__(self, checkpoint_path: str):
        super().__init__(requires_scene=False)
        self._checkpoint_path = checkpoint_path
        self._net, self._config = load_agent_checkpoint(checkpoint_path)

    def name(self) -> str:
        return self.__class__.__name__

    def uses_camera(self) -> bool:
        return self._net.cfg.input_mode == "camera" and self._net.cfg.variant != "ego_mlp"

    def get_sensor_config(self) -> SensorConfig:
        if not self.uses_camera():
            return SensorConfig.build_no_sensors()
        cams = {f"cam_{c[4:].lower()}": [3] for c in TRANSFUSER_CAMS}      # history index 3: the current frame
        return SensorConfig(**{**dataclasses.asdict(SensorConfig.build_no_sensors()), **cams})

    def initialize(self) -> None:
        self._net.eval()

    def inputs(self, agent_input: AgentInput) -> Dict[str, torch.Tensor]:
        """One scene's batch, as data.SceneDataset makes it: status (1, 8) float32, camera (1, 3, H, W) in [0, 1]."""
        s = agent_input.ego_statuses[-1]
        status = np.r_[np.asarray(s.driving_command, np.float32), np.asarray(s.ego_velocity, np.float32),
                       np.asarray(s.ego_acceleration, np.float32)].astype(np.float32)
        batch = {"status": torch.from_numpy(status)[None]}
        if self.uses_camera():
            cams = agent_input.cameras[-1]
            images = [getattr(cams, f"cam_{c[4:].lower()}").image for c in TRANSFUSER_CAMS]
            if any(img is None for img in images):
                raise BridgeError("EMPlanAgent: a camera image of the current frame is missing")
            strip = stitch(images, self._net.cfg.image_hw)
            batch["camera"] = torch.from_numpy(np.ascontiguousarray(strip)).permute(2, 0, 1).float()[None] / 255.0
        return batch

    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        with torch.no_grad():
            poses = self._net.plan(self.inputs(agent_input))[0].numpy()
        return Trajectory(poses.astype(np.float32), SAMPLING)


AGENT_YAML = """\
# EMPlan in NAVSIM v1.1 (real.navsim_bridge.EMPlanAgent); this repository's root must be on PYTHONPATH.
_target_: real.navsim_bridge.EMPlanAgent
_convert_: 'all'
checkpoint_path: ???   # the planner export: python evaluate.py --export PATH (project environment)
"""


def write_agent_yaml(folder) -> Path:
    """<folder>/agent/emplan_agent.yaml, a hydra search-path folder for NAVSIM's scripts."""
    path = Path(folder) / "agent" / "emplan_agent.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(AGENT_YAML)
    return path


# ------------------------------------------------------------------------------------------------ submission
def read_plans(path):
    """A plans npz (tokens (N,), plans (N, 8, 3)) -> (list of str, float32 array); one-line errors."""
    try:
        z = np.load(path, allow_pickle=False)
        tokens, plans = [str(t) for t in z["tokens"]], np.asarray(z["plans"])
    except (OSError, KeyError, ValueError) as e:
        raise BridgeError(f"{path}: expected an npz with tokens (N,) and plans (N, 8, 3) ({type(e).__name__})") \
            from None
    return tokens, plans


def split_tokens(split, navsim_logs=None) -> List[str]:
    """The tokens a submission must cover: NAVSIM's SceneLoader over navsim_logs with the scene-filter YAML `split`
    (what run_create_submission_pickle.py iterates), or, without logs, the YAML's tokens list / a text file's lines."""
    if navsim_logs is not None:
        scene_filter = load_scene_filter(split)
        try:
            tokens = list(SceneLoader(Path(navsim_logs), None, scene_filter).tokens)
        except ValueError:                    # NAVSIM's loader on a filter that keeps nothing
            tokens = []
        if not tokens:
            all_logs = sorted(p for p in Path(navsim_logs).iterdir() if p.suffix == ".pkl")
            raise BridgeError(no_token(f"split {Path(split).resolve()}", scene_filter, all_logs, navsim_logs))
        return tokens
    try:
        text = Path(split).read_text()
    except OSError as e:
        raise BridgeError(f"{split}: not readable ({type(e).__name__})") from None
    if str(split).endswith((".yaml", ".yml")):
        import yaml
        return [str(t) for t in (yaml.safe_load(text) or {}).get("tokens") or []]
    return [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]


def agent_plans(checkpoint, navsim_logs, sensor_blobs, split) -> tuple:
    """Our agent over the split's scenes, as run_create_submission_pickle.py runs it -> (tokens, plans (N, 8, 3)).
    A scene the agent fails on is an error naming it (NAVSIM's script logs it and leaves the token out)."""
    agent = EMPlanAgent(str(checkpoint))
    scene_filter = load_scene_filter(split)
    all_logs = sorted(p for p in Path(navsim_logs).iterdir() if p.suffix == ".pkl")
    try:
        loader = SceneLoader(Path(navsim_logs), Path(sensor_blobs), scene_filter, agent.get_sensor_config())
        tokens = list(loader.tokens)
    except ValueError:                        # NAVSIM's loader on a filter that keeps nothing
        tokens = []
    if not tokens:
        raise BridgeError(no_token(f"split {Path(split).resolve()}", scene_filter, all_logs, navsim_logs))
    agent.initialize()
    plans = []
    for token in tqdm(tokens, desc="EMPlanAgent", unit="token"):
        try:
            plans.append(agent.compute_trajectory(loader.get_agent_input_from_token(token)).poses)
        except Exception as e:  # noqa: BLE001 (name the token, whatever failed)
            raise BridgeError(f"EMPlanAgent failed on token {token} ({type(e).__name__}: {e})") from None
    return tokens, np.stack(plans)


def write_submission(path, tokens, plans, team_name, authors, email, institution, country, expected=None) -> Path:
    """NAVSIM v1.1's submission pickle {team_name, authors, email, institution, country / region, predictions:
    [{token: Trajectory}]}, as run_create_submission_pickle.py writes it, after the checks that script does not make:
    plans (N, 8, 3) and finite, no duplicate token, the token set equal to the split's (`expected`), every metadata
    field a non-empty string (authors: one string, commas and all, or a list of names joined by ', '). A failed
    check is a one-line BridgeError and nothing is written."""
    tokens, plans = [str(t) for t in tokens], np.asarray(plans)
    if plans.shape != (len(tokens), 8, 3):
        raise BridgeError(f"plans of shape {plans.shape} for {len(tokens)} tokens, expected ({len(tokens)}, 8, 3)")
    if len(set(tokens)) != len(tokens):
        raise BridgeError(f"{len(tokens) - len(set(tokens))} duplicate tokens (e.g. "
                          f"{next(t for t in tokens if tokens.count(t) > 1)})")
    bad = np.flatnonzero(~np.isfinite(plans.reshape(len(plans), -1)).all(1))
    if len(bad):
        raise BridgeError(f"{len(bad)} plans with NaN or inf (first: token {tokens[bad[0]]})")
    if expected is not None and set(tokens) != set(map(str, expected)):
        missing, extra = sorted(set(map(str, expected)) - set(tokens)), sorted(set(tokens) - set(map(str, expected)))
        raise BridgeError(f"token set differs from the split's: {len(missing)} missing (e.g. {missing[:2]}), "
                          f"{len(extra)} not in the split (e.g. {extra[:2]})")
    if not isinstance(authors, str):      # a list of names, however it arrived
        authors = ", ".join(map(str, authors))
    fields = dict(team_name=team_name, authors=authors, email=email, institution=institution, country=country)
    empty = [k for k, v in fields.items() if not isinstance(v, str) or not v.strip()]
    if empty:
        raise BridgeError(f"submission metadata must be non-empty text: {', '.join(empty)}")
    sub = {"team_name": team_name, "authors": authors, "email": email, "institution": institution,
           "country / region": country,
           "predictions": [{t: Trajectory(p.astype(np.float32), SAMPLING) for t, p in zip(tokens, plans)}]}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(sub, fh)              # NAVSIM's script: pickle.dump with the default protocol
    os.replace(tmp, path)
    return path


# ------------------------------------------------------------------------------------------------ CLI
# the lines the commands print next: this interpreter, and every output under $NAVSIM_EXP_ROOT/emplan (as the page)
SCORE_HINT = """score it before uploading (NAVSIM v1.1, needs the split's metric cache):
  {py} $NAVSIM_DEVKIT_ROOT/navsim/planning/script/run_pdm_score_from_submission.py train_test_split=navtest \\
      submission_file_path={sub} metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache_navtest \\
      output_dir=$NAVSIM_EXP_ROOT/emplan/submission_score
(every metric-cache token must have a plan, or that script stops at its average row)"""

HYDRA_HINT = """NAVSIM's scripts with this agent (this repository's root on PYTHONPATH: env.sh puts it there):
  S=$NAVSIM_DEVKIT_ROOT/navsim/planning/script
  SP='hydra.searchpath=[pkg://navsim.planning.script.config.common,file://{folder}]'
  {py} $S/run_pdm_score.py "$SP" agent=emplan_agent agent.checkpoint_path={ckpt} worker=sequential \\
      train_test_split=navtest experiment_name=emplan/pdm_score metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache_navtest
  {py} $S/run_create_submission_pickle.py "$SP" agent=emplan_agent agent.checkpoint_path={ckpt} \\
      train_test_split=navtest experiment_name=emplan/submission team_name=EMPlan "authors='A. One, B. Two'" \\
      email=a@b.c institution=X country=Y
  ({ckpt}: python evaluate.py --export PATH, in the project's environment)"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="logs + sensor blobs + metric cache -> per-token npz")
    ex.add_argument("--navsim-logs", required=True, help="navsim_logs/<split> folder of OpenScene log pickles")
    ex.add_argument("--sensor-blobs", required=True, help="sensor_blobs/<split> folder")
    ex.add_argument("--metric-cache", required=True, help="NAVSIM metric cache folder of the split (with metadata/), e.g. $NAVSIM_EXP_ROOT/metric_cache_navtrain")
    ex.add_argument("--scene-filter", required=True, help="scene-filter YAML (navtrain.yaml: frame_interval 1)")
    ex.add_argument("--out", required=True, help="output folder")
    ex.add_argument("--cameras", default=",".join(TRANSFUSER_CAMS), help="blobs of the current frame that must exist "
                    "('' = none: a BEV- or ego-status-only export)")
    ex.add_argument("--image-hw", type=int, nargs=2, default=None, help="also write the stitched camera strip (H W)")
    ex.add_argument("--max-tokens", type=int, default=None, help="stop after this many written tokens")
    sm = sub.add_parser("submission", help="our planner (or a plans npz) -> NAVSIM submission pickle, checked")
    src = sm.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="planner export (python evaluate.py --export): EMPlanAgent runs it")
    src.add_argument("--plans", help="npz with tokens (N,) and plans (N, 8, 3)")
    sm.add_argument("--out", required=True, help="submission pickle to write")
    sm.add_argument("--split", required=True, help="scene-filter YAML (or token file) of the split")
    sm.add_argument("--navsim-logs", default=None, help="the split's logs (the agent's input; with --plans: take the "
                    "split's tokens from these logs, as NAVSIM's SceneLoader filters them)")
    sm.add_argument("--sensor-blobs", default=None, help="the split's sensor blobs (with --checkpoint)")
    for name in ("team-name", "authors", "email", "institution", "country"):
        sm.add_argument(f"--{name}", required=True)
    ay = sub.add_parser("agent-yaml", help="write agent/emplan_agent.yaml for NAVSIM's hydra scripts")
    ay.add_argument("--out", required=True, help="hydra search-path folder")
    ay.add_argument("--checkpoint", default="emplan_navsim.pt", help="the planner export the printed lines name "
                    "(python evaluate.py --export PATH)")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "export":
            s = export(a.navsim_logs, a.sensor_blobs, a.metric_cache, load_scene_filter(a.scene_filter), a.out,
                       [c for c in a.cameras.split(",") if c], a.image_hw, a.max_tokens,
                       filter_name=f"scene filter {Path(a.scene_filter).resolve()}")
            skipped = ", ".join(f"{k} {v}" for k, v in s["skipped"].items()) or "none"
            print(f"export: {s['written']} written, {s['resumed']} already there, skipped {sum(s['skipped'].values())}"
                  f" ({skipped}) -> {Path(a.out).resolve()} (skipped.tsv)")
        elif a.cmd == "submission":
            if a.checkpoint:
                if not (a.navsim_logs and a.sensor_blobs):
                    raise BridgeError("--checkpoint needs --navsim-logs and --sensor-blobs (the agent's input)")
                tokens, plans = agent_plans(a.checkpoint, a.navsim_logs, a.sensor_blobs, a.split)
            else:
                tokens, plans = read_plans(a.plans)
            path = write_submission(a.out, tokens, plans, a.team_name, a.authors, a.email, a.institution, a.country,
                                    split_tokens(a.split, a.navsim_logs))
            print(f"submission: {len(tokens)} plans -> {path.resolve()}\n" + SCORE_HINT.format(sub=path.resolve(),
                                                                                            py=sys.executable))
        else:
            print(f"wrote {write_agent_yaml(a.out).resolve()}\n" +
                  HYDRA_HINT.format(folder=Path(a.out).resolve(), ckpt=Path(a.checkpoint).resolve(),
                                    py=sys.executable))
    except (BridgeError, FileNotFoundError) as e:
        sys.exit(f"navsim_bridge {a.cmd}: {e}")


if __name__ == "__main__":
    main()
