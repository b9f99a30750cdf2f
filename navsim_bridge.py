"""The bridge between a NAVSIM v1.1 environment and this project: plain arrays out, an agent and a submission in.

NAVSIM v1.1 pins Python 3.9, torch 2.0.1 and numpy 1.23; this project runs on torch 2.13 and numpy 2. Pickles do not
cross that line (numpy 2 pickles name `numpy._core`, which numpy 1.23 lacks), so the two environments exchange only
npz files written with allow_pickle=False, JSON, and torch state dicts that load with weights_only=True. This file
runs INSIDE the NAVSIM environment and imports nothing of ours (numpy, torch, the standard library and NAVSIM only).

    # NAVSIM v1.1 + nuplan-devkit v1.2 sources on PYTHONPATH, with this repository's root on it too
    export PYTHONPATH=$NAVSIM_DEVKIT_ROOT:$NUPLAN_DEVKIT_ROOT:$(pwd)

    # 1. per-token plain arrays for real.py (resumable: tokens already written are skipped)
    SPLITS=$NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/train_test_split
    python navsim_bridge.py export --navsim-logs $OPENSCENE_DATA_ROOT/navsim_logs/test \
        --sensor-blobs $OPENSCENE_DATA_ROOT/sensor_blobs/test --metric-cache $NAVSIM_EXP_ROOT/metric_cache \
        --scene-filter $SPLITS/scene_filter/navtest.yaml \
        --out exports/navtest

    # 2. our plans (npz: tokens (N,), plans (N, 8, 3)) -> NAVSIM's submission pickle, checked against the split
    python navsim_bridge.py submission --plans plans.npz --out submission.pkl --split navtest.yaml \
        --team-name EMPlan --authors "A. One, B. Two" --email a@b.c --institution X --country Y

    # 3. NAVSIM's own scripts running EMPlanAgent (the command prints the exact hydra lines)
    python navsim_bridge.py agent-yaml --out navsim_config

Export format: one `<out>/<token>.npz` per scene token (np.load(f, allow_pickle=False) reads it), written atomically.
Frames: "global" = the nuPlan map frame (m, rad, heading CCW from +x); "local" = the current (frame 3) rear-axle frame,
x forward, y left. Poses are rear-axle poses (x, y, heading). Strings are numpy unicode arrays.

    meta                 () str   JSON: format, token, log_name, map_location, scene_token, roadblock_ids, agent_key
                                  (the AgentInput fingerprint EMPlanAgent looks plans up by), frame_tokens,
                                  cameras (per history frame {CAM_*: path relative to sensor_blobs}), red_light_ids
    timestamps           (F,)     int64 us of the F = 4 + num_future_frames frames (index 3 = now)
    ego_poses            (F, 3)   global poses of every frame (from ego2global, heading = quaternion yaw)
    history              (4, 3)   local poses at -1.5, -1.0, -0.5, 0 s (NAVSIM get_history_trajectory)
    future               (F-4, 3) local human poses at 0.5 .. 5.0 s (get_future_trajectory; the first 8 = the expert)
    ego_velocity         (4, 2)   body-frame vx, vy of the history frames (ego_dynamic_state[:2]; last = now)
    ego_acceleration     (4, 2)   body-frame ax, ay (ego_dynamic_state[2:])
    driving_command      (4, 4)   one-hot (left, straight, right, unknown) of the history frames
    camera               (H, W, 3) uint8, only with --image-hw: TransFuser's L0[28:-28, 416:-416] | F0[28:-28] |
                                  R0[28:-28, 416:-416] strip of frame 3, resized (cv2 INTER_AREA)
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

Besides the npz files: index.tsv (token, log_name, agent_key), skipped.tsv (log_name, token, reason) of the latest
run, summary.json (counts). A token is skipped and counted, never aborting the run, when it has no metric cache
entry, its metric cache does not load, its window has a frame gap (not 0.5 s apart) or a requested camera blob is
missing; an unreadable log is skipped as a whole.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import lzma
import os
import pickle
import sys
import tempfile
from collections import Counter
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch
from tqdm import tqdm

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

FORMAT = "emplan-navsim-export/1"
KEYFRAMES = 11                            # 0..5 s at 2 Hz: the metric cache's observation frames 0, 5, .., 50
TYPE_NAMES = {v: k for k, v in tracked_object_types.items()}
TRANSFUSER_CAMS = ("CAM_L0", "CAM_F0", "CAM_R0")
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


def agent_key(agent_input: AgentInput) -> str:
    """Fingerprint of what an agent sees without sensors (the 4 ego statuses as float32 bytes): AgentInput carries no
    token, so a plan table reaches the right scene through this key."""
    h = hashlib.sha1()
    for s in agent_input.ego_statuses:
        for a in (s.ego_pose, s.ego_velocity, s.ego_acceleration, s.driving_command):
            h.update(np.asarray(a, np.float32).tobytes())
    return h.hexdigest()[:16]


def frame_gap(frames) -> Optional[float]:
    """The first spacing (s) of a window's frames that is not 0.5 s (+-0.1 s), or None."""
    dt = np.diff([int(f["timestamp"]) for f in frames]) / 1e6
    bad = np.flatnonzero(np.abs(dt - 0.5) > 0.1)
    return float(dt[bad[0]]) if len(bad) else None


def missing_blobs(frames, sensor_root, cameras, history) -> List[str]:
    """Relative paths of the requested camera blobs of the history frames that are not on disk."""
    out = []
    for f in frames[:history]:
        for cam in cameras:
            rel = f["cams"].get(cam, {}).get("data_path")
            if rel is None or not (Path(sensor_root) / rel).is_file():
                out.append(str(rel or f"{cam} (not in the log)"))
    return out


def stitch_cameras(frame, sensor_root, hw):
    """TransFuser's camera strip of one frame, as real.stitch_cameras builds it: uint8 (H, W, 3) RGB."""
    import cv2
    imgs = []
    for cam, cols in zip(TRANSFUSER_CAMS, (slice(416, -416), slice(None), slice(416, -416))):
        img = cv2.imread(str(Path(sensor_root) / frame["cams"][cam]["data_path"]), cv2.IMREAD_COLOR)
        imgs.append(cv2.cvtColor(img[28:-28, cols], cv2.COLOR_BGR2RGB))
    return cv2.resize(np.concatenate(imgs, 1), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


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
    agent_input = loader.get_agent_input_from_token(token)
    now = f.num_history_frames - 1
    statuses = agent_input.ego_statuses
    meta = dict(format=FORMAT, token=token, log_name=frames[now]["log_name"], map_location=frames[now]["map_location"],
                scene_token=frames[now]["scene_token"], roadblock_ids=list(map(str, frames[now]["roadblock_ids"])),
                agent_key=agent_key(agent_input), frame_tokens=[fr["token"] for fr in frames],
                cameras=[{c: d["data_path"] for c, d in fr["cams"].items()} for fr in frames[:f.num_history_frames]],
                red_light_ids=[str(i) for i, red in frames[now]["traffic_lights"] if red])
    out = dict(meta=np.array(json.dumps(meta)), timestamps=np.array([int(fr["timestamp"]) for fr in frames], np.int64),
               ego_poses=np.stack([fr.ego_status.ego_pose for fr in scene.frames]).astype(np.float64),
               history=np.asarray(scene.get_history_trajectory().poses, np.float64),
               ego_velocity=np.stack([s.ego_velocity for s in statuses]).astype(np.float64),
               ego_acceleration=np.stack([s.ego_acceleration for s in statuses]).astype(np.float64),
               driving_command=np.stack([np.asarray(s.driving_command, np.float32) for s in statuses]),
               **metric_cache_arrays(mc))
    if f.num_future_frames:
        out["future"] = np.asarray(scene.get_future_trajectory().poses, np.float64)
    if image_hw:
        out["camera"] = stitch_cameras(frames[now], sensor_root, image_hw)
    return out


def save_npz(path: Path, arrays):
    """np.savez without pickles, to a temporary name first, so a killed run never leaves a partial file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def export(navsim_logs, sensor_blobs, metric_cache, scene_filter: SceneFilter, out, cameras=TRANSFUSER_CAMS,
           image_hw=None, max_tokens=None) -> dict:
    """Write <out>/<token>.npz for every token of the filtered logs (module docstring). One log is in memory at a
    time; tokens already in <out> are kept. Returns the counts (also in <out>/summary.json)."""
    navsim_logs, out = Path(navsim_logs), Path(out)
    if not navsim_logs.is_dir():
        raise BridgeError(f"{navsim_logs}: no such folder of OpenScene logs (navsim_logs/<split>)")
    if not (Path(metric_cache) / "metadata").is_dir():
        raise BridgeError(f"{metric_cache}: not a NAVSIM metric cache (no metadata/ folder); run run_metric_caching.py")
    if image_hw and tuple(cameras) != TRANSFUSER_CAMS:
        raise BridgeError("--image-hw stitches CAM_L0, CAM_F0, CAM_R0: keep --cameras at its default")
    out.mkdir(parents=True, exist_ok=True)
    cache = MetricCacheLoader(Path(metric_cache))
    cached = set(cache.tokens)
    logs = sorted(p for p in navsim_logs.iterdir() if p.suffix == ".pkl")
    if scene_filter.log_names is not None:
        logs = [p for p in logs if p.stem in set(scene_filter.log_names)]
    index_path = out / "index.tsv"
    if not index_path.exists():
        index_path.write_text("token\tlog_name\tagent_key\n")
    indexed = {line.split("\t")[0] for line in index_path.read_text().splitlines()[1:]}
    counts, skipped, done = Counter(), [], 0
    with open(index_path, "a") as index:
        for log in tqdm(logs, desc="logs", unit="log"):
            try:                              # NAVSIM's own loader, one log at a time (bounded memory)
                loader = SceneLoader(navsim_logs, Path(sensor_blobs), dataclasses.replace(scene_filter,
                                     log_names=[log.stem]), SensorConfig.build_no_sensors())
            except Exception as e:            # noqa: BLE001 (a damaged pickle raises almost anything)
                counts["unreadable_log"] += 1
                skipped.append((log.stem, "-", f"unreadable_log: {type(e).__name__}"))
                continue
            for token in tqdm(loader.tokens, desc=log.stem[:40], leave=False, unit="token"):
                path = out / f"{token}.npz"
                if path.exists():
                    counts["resumed"] += 1
                    if token not in indexed:      # written, but the run died before its index line
                        m = json.loads(str(np.load(path, allow_pickle=False)["meta"]))
                        index.write(f"{token}\t{m['log_name']}\t{m['agent_key']}\n")
                    continue
                frames = loader.scene_frames_dicts[token]
                gap = frame_gap(frames)
                lost = missing_blobs(frames, sensor_blobs, cameras, scene_filter.num_history_frames)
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
                arrays = export_token(loader, token, mc, sensor_blobs, image_hw)
                save_npz(path, arrays)
                index.write(f"{token}\t{log.stem}\t{json.loads(str(arrays['meta']))['agent_key']}\n")
                index.flush()
                counts["written"] += 1
                done += 1
                if max_tokens and done >= max_tokens:
                    break
            del loader
            if max_tokens and done >= max_tokens:
                break
    with open(out / "skipped.tsv", "w") as fh:
        fh.write("log_name\ttoken\treason\n" + "".join("\t".join(row) + "\n" for row in skipped))
    summary = dict(format=FORMAT, written=counts.pop("written", 0), resumed=counts.pop("resumed", 0),
                   skipped=dict(sorted(counts.items())), logs=len(logs))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


# ------------------------------------------------------------------------------------------------ agent
class EMPlanAgent(AbstractAgent):
    """EMPlan as a NAVSIM agent, for run_pdm_score.py and run_create_submission_pickle.py.

    Two plan sources:
    - plans_path + index_path: a table of precomputed plans (npz: tokens (N,), plans (N, 8, 3)) and the export's
      index.tsv (token -> agent_key); a scene is found by the fingerprint of its AgentInput (agent_key), since NAVSIM
      hands an agent no token. This is the testable stand-in for the network.
    - checkpoint_path: the export of the trained planner (torch.load(weights_only=True): state_dict, anchors (N, 8, 3),
      config JSON). Running the network is the hook `_run_network` below.
    """

    requires_scene = False

    def __init__(self, checkpoint_path: Optional[str] = None, plans_path: Optional[str] = None,
                 index_path: Optional[str] = None):
        super().__init__(requires_scene=False)
        if (checkpoint_path is None) == (plans_path is None):
            raise BridgeError("EMPlanAgent needs exactly one of checkpoint_path and plans_path")
        if plans_path is not None and index_path is None:
            raise BridgeError("EMPlanAgent: plans_path needs index_path (the export's index.tsv)")
        self._checkpoint_path, self._plans_path, self._index_path = checkpoint_path, plans_path, index_path
        self._plans: Dict[str, np.ndarray] = {}
        self._checkpoint = None

    def name(self) -> str:
        return self.__class__.__name__

    def get_sensor_config(self) -> SensorConfig:
        if self._checkpoint_path is None:
            return SensorConfig.build_no_sensors()
        # the camera planner sees the L0 | F0 | R0 strip of the current frame (history index 3)
        cams = {f"cam_{c[4:].lower()}": [3] for c in TRANSFUSER_CAMS}
        return SensorConfig(**{**dataclasses.asdict(SensorConfig.build_no_sensors()), **cams})

    def initialize(self) -> None:
        if self._plans_path is not None:
            self._plans = plan_table(self._plans_path, self._index_path)
        else:
            self._checkpoint = load_checkpoint(self._checkpoint_path)

    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        if self._plans_path is not None:
            key = agent_key(agent_input)
            if key not in self._plans:
                raise BridgeError(f"no plan for agent_key {key} in {self._plans_path}")
            poses = self._plans[key]
        else:
            poses = self._run_network(agent_input)
        return Trajectory(np.asarray(poses, np.float32), SAMPLING)

    def _run_network(self, agent_input: AgentInput) -> np.ndarray:
        # HOOK: build model.py's network from self._checkpoint["config"], load its state_dict, turn agent_input into
        # the model's inputs (status = command, velocity, acceleration of ego_statuses[-1]; camera = the stitched
        # strip of cameras[-1]) and return the chosen anchor + offset as (8, 3) float32 local poses.
        raise NotImplementedError("EMPlanAgent: running the network is not integrated yet; pass plans_path")


def plan_table(plans_path, index_path) -> Dict[str, np.ndarray]:
    """agent_key -> (8, 3) plan, from a plans npz and an export index; refuses keys shared by differing plans."""
    tokens, plans = read_plans(plans_path)
    keys = {}
    for line in Path(index_path).read_text().splitlines()[1:]:
        token, _, key = line.split("\t")
        keys[token] = key
    table = {}
    for token, plan in zip(tokens, plans):
        if token not in keys:
            raise BridgeError(f"token {token} of {plans_path} is not in {index_path}")
        key = keys[token]
        if key in table and not np.array_equal(table[key], plan):
            raise BridgeError(f"two tokens share agent_key {key} but have different plans (identical ego status)")
        table[key] = plan
    return table


def load_checkpoint(path) -> dict:
    """The planner export: {state_dict, anchors (N, 8, 3), config (JSON str)}; a BEV-ground-truth input is refused."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:                    # noqa: BLE001 (torch raises many types for a bad file)
        raise BridgeError(f"{path}: not a weights-only planner export ({type(e).__name__})") from None
    if not isinstance(ck, dict) or not {"state_dict", "anchors", "config"} <= set(ck):
        raise BridgeError(f"{path}: expected keys state_dict, anchors, config")
    anchors, config = ck["anchors"], json.loads(ck["config"])
    if anchors.ndim != 3 or tuple(anchors.shape[1:]) != (8, 3):
        raise BridgeError(f"{path}: anchors of shape {tuple(anchors.shape)}, expected (N, 8, 3)")
    mode = config.get("model", config).get("input_mode")
    if mode == "bev":
        raise BridgeError(f"{path}: input_mode 'bev' reads the ground-truth BEV, a privileged input: not a valid "
                          "NAVSIM agent")
    return dict(state_dict=ck["state_dict"], anchors=anchors, config=config)


AGENT_YAML = """\
# EMPlan in NAVSIM v1.1 (navsim_bridge.EMPlanAgent); this repository's root must be on PYTHONPATH.
_target_: navsim_bridge.EMPlanAgent
_convert_: 'all'
checkpoint_path: null   # the planner export (torch.load weights_only=True), or
plans_path: null        # npz of precomputed plans (tokens, plans) ...
index_path: null        # ... with the export's index.tsv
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
    if plans.shape != (len(tokens), 8, 3):
        raise BridgeError(f"{path}: plans of shape {plans.shape} for {len(tokens)} tokens, "
                          f"expected ({len(tokens)}, 8, 3)")
    if len(set(tokens)) != len(tokens):
        raise BridgeError(f"{path}: {len(tokens) - len(set(tokens))} duplicate tokens")
    bad = np.flatnonzero(~np.isfinite(plans.reshape(len(plans), -1)).all(1))
    if len(bad):
        raise BridgeError(f"{path}: {len(bad)} plans with NaN or inf (first: token {tokens[bad[0]]})")
    return tokens, plans.astype(np.float32)


def split_tokens(split=None, navsim_logs=None) -> List[str]:
    """The tokens a submission must cover: NAVSIM's SceneLoader over navsim_logs with the scene-filter YAML `split`
    (what run_create_submission_pickle.py iterates), or, without logs, the YAML's tokens list / a text file's lines."""
    if navsim_logs is not None:
        return list(SceneLoader(Path(navsim_logs), None, load_scene_filter(split)).tokens)
    text = Path(split).read_text()
    if str(split).endswith((".yaml", ".yml")):
        import yaml
        return [str(t) for t in (yaml.safe_load(text) or {}).get("tokens") or []]
    return [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]


def write_submission(path, tokens, plans, team_name, authors, email, institution, country, expected=None) -> Path:
    """NAVSIM v1.1's submission pickle {team_name, authors, email, institution, country / region, predictions:
    [{token: Trajectory}]}, as run_create_submission_pickle.py writes it. expected: the split's tokens (must match)."""
    plans = np.asarray(plans, np.float32)
    if plans.shape != (len(tokens), 8, 3) or not np.isfinite(plans).all():
        raise BridgeError(f"plans: expected finite ({len(tokens)}, 8, 3), got {plans.shape}")
    if expected is not None and set(tokens) != set(expected):
        missing, extra = sorted(set(expected) - set(tokens)), sorted(set(tokens) - set(expected))
        raise BridgeError(f"token set differs from the split's: {len(missing)} missing (e.g. {missing[:2]}), "
                          f"{len(extra)} not in the split (e.g. {extra[:2]})")
    if not isinstance(authors, str):      # a list of names, however it arrived
        authors = ", ".join(map(str, authors))
    sub = {"team_name": team_name, "authors": authors, "email": email, "institution": institution,
           "country / region": country,
           "predictions": [{str(t): Trajectory(p, SAMPLING) for t, p in zip(tokens, plans)}]}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(sub, fh)              # NAVSIM's script: pickle.dump with the default protocol
    os.replace(tmp, path)
    return path


# ------------------------------------------------------------------------------------------------ CLI
SCORE_HINT = """score it before uploading (NAVSIM v1.1, needs the split's metric cache):
  python $NAVSIM_DEVKIT_ROOT/navsim/planning/script/run_pdm_score_from_submission.py train_test_split=navtest \\
      submission_file_path={sub} metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache output_dir=$NAVSIM_EXP_ROOT/emplan_sub
(every metric-cache token must have a plan, or that script stops at its average row)"""

HYDRA_HINT = """NAVSIM's scripts with this agent (this repository's root on PYTHONPATH):
  S=$NAVSIM_DEVKIT_ROOT/navsim/planning/script
  SP='hydra.searchpath=[pkg://navsim.planning.script.config.common,file://{folder}]'
  python $S/run_pdm_score.py "$SP" agent=emplan_agent agent.checkpoint_path=emplan_navsim.pt worker=sequential \\
      train_test_split=navtest experiment_name=emplan metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache
  python $S/run_create_submission_pickle.py "$SP" agent=emplan_agent agent.checkpoint_path=emplan_navsim.pt \\
      train_test_split=navtest experiment_name=emplan_sub team_name=EMPlan "authors='A. One, B. Two'" \\
      email=a@b.c institution=X country=Y
  (agent.plans_path=plans.npz agent.index_path=<export>/index.tsv replaces the checkpoint with a plan table)"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="logs + sensor blobs + metric cache -> per-token npz")
    ex.add_argument("--navsim-logs", required=True, help="navsim_logs/<split> folder of OpenScene log pickles")
    ex.add_argument("--sensor-blobs", required=True, help="sensor_blobs/<split> folder")
    ex.add_argument("--metric-cache", required=True, help="NAVSIM metric cache folder (with metadata/)")
    ex.add_argument("--scene-filter", required=True, help="scene-filter YAML (navtrain.yaml: frame_interval 1)")
    ex.add_argument("--out", required=True, help="output folder")
    ex.add_argument("--cameras", default=",".join(TRANSFUSER_CAMS), help="blobs that must exist ('' = none)")
    ex.add_argument("--image-hw", type=int, nargs=2, default=None, help="also write the stitched camera strip (H W)")
    ex.add_argument("--max-tokens", type=int, default=None, help="stop after this many written tokens")
    sm = sub.add_parser("submission", help="plans npz -> NAVSIM submission pickle")
    sm.add_argument("--plans", required=True, help="npz with tokens (N,) and plans (N, 8, 3)")
    sm.add_argument("--out", required=True, help="submission pickle to write")
    sm.add_argument("--split", required=True, help="scene-filter YAML or token file of the split")
    sm.add_argument("--navsim-logs", default=None, help="take the split's tokens from these logs (SceneLoader)")
    for name in ("team-name", "authors", "email", "institution", "country"):
        sm.add_argument(f"--{name}", required=True)
    ay = sub.add_parser("agent-yaml", help="write agent/emplan_agent.yaml for NAVSIM's hydra scripts")
    ay.add_argument("--out", required=True, help="hydra search-path folder")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "export":
            s = export(a.navsim_logs, a.sensor_blobs, a.metric_cache, load_scene_filter(a.scene_filter), a.out,
                       [c for c in a.cameras.split(",") if c], a.image_hw, a.max_tokens)
            skipped = ", ".join(f"{k} {v}" for k, v in s["skipped"].items()) or "none"
            print(f"export: {s['written']} written, {s['resumed']} already there, skipped {sum(s['skipped'].values())}"
                  f" ({skipped}) -> {a.out}/skipped.tsv")
        elif a.cmd == "submission":
            tokens, plans = read_plans(a.plans)
            path = write_submission(a.out, tokens, plans, a.team_name, a.authors, a.email, a.institution, a.country,
                                    split_tokens(a.split, a.navsim_logs))
            print(f"submission: {len(tokens)} plans -> {path}\n" + SCORE_HINT.format(sub=path))
        else:
            print(f"wrote {write_agent_yaml(a.out)}\n" + HYDRA_HINT.format(folder=Path(a.out).resolve()))
    except (BridgeError, FileNotFoundError) as e:
        sys.exit(f"navsim_bridge {a.cmd}: {e}")


if __name__ == "__main__":
    main()
