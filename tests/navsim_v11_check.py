"""Verify the project against a real NAVSIM v1.1 environment; writes tests/fixtures/navsim_v11_check.json.

Three steps, two environments (plain JSON / npz between them, never pickles):

    python tests/navsim_v11_check.py make --work /tmp/nv          # project env: synthetic scenes, plans, our scores
    PYTHONPATH=$NAVSIM:$NUPLAN:. $NAVSIM_PY tests/navsim_v11_check.py navsim --work /tmp/nv   # NAVSIM v1.1 env
    python tests/navsim_v11_check.py fixture --work /tmp/nv       # project env: compare, write the fixture

`make` builds a tiny synthetic cache (data.build_cache), takes its 20 test scenes and 32 of its 256 anchors, places
each scene at its own global pose and writes inputs.json (global frame, coordinates rounded to 1e-4 m and headings
to 1e-6 rad, so that the fixture holds exactly what both scorers read) and ours.json (scorer.score on those inputs).
`navsim` writes the scenes as OpenScene logs (every key OpenScene's log generator writes, pickle protocol 5) and
fake sensor blobs, reads them with NAVSIM's SceneLoader, builds real NAVSIM MetricCache objects (the observation
through NAVSIM's MetricCacheProcessor from the logs; map, route, centerline and PDM-Closed from the inputs), dumps
and reloads them with MetricCacheLoader, scores every candidate with NAVSIM's pdm_score, runs navsim_bridge export
(also with broken inputs) and compares NAVSIM's run_create_submission_pickle.py with EMPlanAgent to our submission
writer. `fixture` checks the agreement and writes the JSON fixture that tests/test_navsim_bridge.py reads.
"""
import argparse
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO / "tests" / "fixtures" / "navsim_v11_check.json"
FORMAT = "emplan-navsim-v11-check/1"
KEYS = ("nc", "dac", "ep", "ttc", "c", "ddc", "score")
DISCRETE = ("nc", "dac", "ttc", "c", "ddc")
LOG_SCENES = 5                    # scenes per synthetic log (14 frames each, back to back)
CAMS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
wrap = lambda a: np.arctan2(np.sin(a), np.cos(a))
amax = lambda a: float(np.max(np.abs(a), initial=0.0))   # 0 for an empty array


def to_global(xyh, pose):
    """Local (..., 3) poses in the frame of pose (x, y, heading) -> global."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    x, y = xyh[..., 0], xyh[..., 1]
    return np.stack([pose[0] + c * x - s * y, pose[1] + s * x + c * y, wrap(xyh[..., 2] + pose[2])], -1)


def to_local(xyh, pose):
    """Global (..., 3) poses -> the frame of pose."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = xyh[..., 0] - pose[0], xyh[..., 1] - pose[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(xyh[..., 2] - pose[2])], -1)


def rot(v, a):
    """2-vectors (..., 2) rotated by a."""
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def rounded_pose(a):
    """x, y to 1e-4 m, heading to 1e-6 rad: short JSON and exactly the numbers both scorers read."""
    a = np.asarray(a, np.float64)
    return np.concatenate([np.round(a[..., :2], 4), np.round(a[..., 2:3], 6)], -1)


# ------------------------------------------------------------------------------------------------ inputs <-> caches
def scene_cache(sc, frame="global"):
    """One inputs.json scene -> scorer.MetricCache (global frame, candidates relative to the ego, as golden.py does;
    or the project's local frame) and the candidates (K, 8, 3)."""
    import scorer
    ego = np.asarray(sc["ego"], np.float64)
    objs = sc["objects"]
    boxes, present = np.zeros((len(objs), 11, 7)), np.zeros((len(objs), 11), bool)
    for i, o in enumerate(objs):
        for k, kf in enumerate(o["keyframes"]):
            if kf is not None:
                boxes[i, k] = (kf[0], kf[1], kf[2], o["length"], o["width"], kf[3], kf[4])
                present[i, k] = True
    polys = sc["map"]["polygons"]
    lanes = [p for p in polys if p["type"] in ("LANE", "LANE_CONNECTOR")]
    drivable = [p for p in polys if p["type"] not in ("LANE", "LANE_CONNECTOR")]
    ring = lambda p: np.asarray(p["exterior"], np.float64)
    cache = scorer.MetricCache(
        ego=ego, obj_tokens=[o["token"] for o in objs], obj_types=[o["type"] for o in objs], obj_boxes=boxes,
        obj_present=present, drivable_polygons=[ring(p) for p in drivable],
        drivable_types=[p["type"] for p in drivable],
        lane_polygons=[ring(p) for p in lanes], lane_ids=[p["id"] for p in lanes],
        route_lane_ids=list(sc["map"]["route_lane_ids"]), centerline=np.asarray(sc["map"]["centerline"], np.float64),
        reference=np.asarray(sc["reference"], np.float64))
    if frame == "local":                  # the same scene in its rear-axle frame, as real.py / data.py hold it
        p0, pts = ego[:3], lambda a: to_local(np.c_[a, np.zeros(len(a))], ego[:3])[:, :2]
        b = boxes.copy()
        b[..., :3] = to_local(boxes[..., :3], p0)
        b[..., 5:7] = rot(boxes[..., 5:7], -p0[2])
        cache.ego = np.r_[0.0, 0.0, 0.0, ego[3:]]
        cache.obj_boxes = b * present[..., None]
        cache.drivable_polygons = [pts(p) for p in cache.drivable_polygons]
        cache.lane_polygons = [pts(p) for p in cache.lane_polygons]
        cache.centerline = to_local(cache.centerline, p0)
    return cache.validate()


def tokens_all(scenes):
    return [sc["token"] for sc in scenes]


def candidates(sc, anchors):
    """(K, 8, 3) candidates of a scene: human, constant velocity, then the shared anchors."""
    return np.concatenate([np.asarray(sc["human"], np.float64)[None], np.asarray(sc["constant_velocity"])[None],
                           np.asarray(anchors, np.float64)])


def results_dict(r):
    """scorer.PDMResults (K,) -> {key: list}."""
    names = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
             "comfort", "driving_direction_compliance", "score")
    return {k: [float(x) for x in getattr(r, n)] for k, n in zip(KEYS, names)}


# ------------------------------------------------------------------------------------------------ step 1: make
def make(work: Path, n_scenes=20):
    sys.path.insert(0, str(REPO))
    import data
    import scorer
    cfg = data.DataConfig(root=str(work / "tiny"), n_train=24, n_val=6, n_test=n_scenes, anchor_sizes=(256,), workers=1)
    root = data.build_cache(cfg)
    scenes = data.load_scenes(root, "test")[:n_scenes]
    anchors = np.round(np.load(root / "anchors_256.npy").astype(np.float64)[::8], 4)     # 32 of the 256
    out = []
    for n, s in enumerate(scenes):
        c = s.metric_cache
        # each scene at its own global pose: large coordinates and headings all round the circle, as in nuPlan
        p0 = rounded_pose([664000.0 + 500.0 * n, 3997000.0 - 70.0 * n, wrap(0.3 + 2.1 * n)])
        # NAVSIM keeps ego velocity / acceleration as float32 (EgoStatus): float32-representable values here, so
        # both scorers start from the same state
        dyn = np.round(np.r_[s.velocity, s.acceleration], 4).astype(np.float32).astype(np.float64)
        ego = np.r_[p0, dyn]
        objects = []
        for i, token in enumerate(c.obj_tokens):
            g = rounded_pose(to_global(c.obj_boxes[i, :, :3], p0))
            v = np.round(rot(c.obj_boxes[i, :, 5:7], p0[2]), 4)
            kfs = [[*g[k], *v[k]] if c.obj_present[i, k] else None for k in range(11)]
            first = int(np.flatnonzero(c.obj_present[i])[0])
            objects.append(dict(token=str(token), type=c.obj_types[i], length=round(float(c.obj_boxes[i, first, 3]), 4),
                                width=round(float(c.obj_boxes[i, first, 4]), 4), keyframes=kfs))
        ring = lambda p: np.round(to_global(np.c_[p, np.zeros(len(p))], p0)[:, :2], 4).tolist()
        polys = [dict(id=f"drivable_{j}", type=t, exterior=ring(p))
                 for j, (p, t) in enumerate(zip(c.drivable_polygons, c.drivable_types))]
        polys += [dict(id=str(i), type="LANE", exterior=ring(p)) for i, p in zip(c.lane_ids, c.lane_polygons)]
        ref = c.reference if c.reference is not None else scorer.pdm_closed(c)
        v = float(np.hypot(*dyn[:2]))
        cv = np.stack([np.arange(1, 9) * 0.5 * v, np.zeros(8), np.zeros(8)], 1)
        out.append(dict(token=s.token, family=s.family, ego=ego.tolist(), command=np.asarray(s.command).tolist(),
                        history=np.round(s.ego_history, 4).tolist(), human=np.round(s.expert, 4).tolist(),
                        constant_velocity=np.round(cv, 4).tolist(), reference=np.round(ref, 4).tolist(),
                        objects=objects, map=dict(polygons=polys, route_lane_ids=[str(i) for i in c.route_lane_ids],
                                                  centerline=rounded_pose(to_global(c.centerline, p0)).tolist())))
    inputs = dict(format=FORMAT, anchors=anchors.tolist(), scenes=out)
    (work / "inputs.json").write_text(json.dumps(inputs))
    ours = {}
    for sc in out:
        cands = candidates(sc, anchors)
        ours[sc["token"]] = dict(global_frame=results_dict(scorer.score(scene_cache(sc), cands)),
                                 local_frame=results_dict(scorer.score(scene_cache(sc, "local"), cands)))
    (work / "ours.json").write_text(json.dumps(ours))
    print(f"make: {len(out)} scenes, {len(anchors) + 2} candidates each -> {work}/inputs.json, ours.json")


# ------------------------------------------------------------------------------------------------ step 2: navsim
def openscene_frames(sc, log_name, n, t0_us):
    """One scene -> its 14 OpenScene frame dicts with every key create_openscene_metadata.py writes (types as there:
    numpy arrays for can_bus, translations, boxes; lists for rotations, ego_dynamic_state, tokens)."""
    from pyquaternion import Quaternion
    ego, p0 = np.asarray(sc["ego"]), np.asarray(sc["ego"][:3])
    human = np.asarray(sc["human"])
    local = np.concatenate([np.asarray(sc["history"]), human, human[-1] + np.outer([1, 2], human[-1] - human[-2])])
    poses = to_global(local, p0)                                    # frames 0..13, frame 3 = now
    objects = sc["objects"]
    l2e_t, l2e_q = np.array([1.5, 0.0, 1.8]), Quaternion(axis=[0, 0, 1], angle=0.0)
    frames = []
    for k in range(14):
        pose, j = poses[k], k - 3
        q = Quaternion(axis=[0, 0, 1], angle=float(pose[2]))
        dyn = [float(x) for x in ego[3:7]] if j == 0 else [0.0, 0.0, 0.0, 0.0]
        can_bus = np.array([pose[0], pose[1], 0.0, q.w, q.x, q.y, q.z, dyn[2], dyn[3], 0.0, dyn[0], dyn[1], 0.0,
                            0.0, 0.0, 0.0, 0.0, 0.0])
        e2g, l2e = np.eye(4), np.eye(4)
        e2g[:3, :3], e2g[:3, 3] = q.rotation_matrix, can_bus[:3]
        l2e[:3, :3], l2e[:3, 3] = l2e_q.rotation_matrix, l2e_t
        rows = [(o, o["keyframes"][j]) for o in objects if 0 <= j < 11 and o["keyframes"][j] is not None]
        g = np.array([kf[:3] for _, kf in rows]).reshape(-1, 3)
        v = np.array([kf[3:5] for _, kf in rows]).reshape(-1, 2)
        lb = to_local(g, pose)                                      # boxes in this frame's ego frame
        yaw = g[:, 2] - pose[2]                                     # OpenScene: box yaw - ego yaw, not wrapped
        token = sc["token"] if j == 0 else f"{sc['token']}_f{k}"
        intrinsic = np.array([[1545.0, 0, 960], [0, 1545.0, 560], [0, 0, 1]])
        cams = {c: dict(data_path=f"{log_name}/{c}/{token}.jpg", sensor2lidar_rotation=np.eye(3),
                        sensor2lidar_translation=np.zeros(3), cam_intrinsic=intrinsic, distortion=np.zeros(5))
                for c in CAMS}
        sizes = np.array([[o["length"], o["width"], 1.6] for o, _ in rows]).reshape(-1, 3)
        anns = dict(gt_boxes=np.c_[lb[:, :2], np.full(len(rows), 0.8), sizes, yaw],
                    gt_names=np.array([o["type"] for o, _ in rows], dtype=str),
                    gt_velocity_3d=np.c_[rot(v, -pose[2]), np.zeros(len(rows))],
                    instance_tokens=[f"{o['token']}_{k}" for o, _ in rows],
                    track_tokens=[o["token"] for o, _ in rows])
        frames.append({
            "token": token,
            "frame_idx": k,
            "timestamp": t0_us + 500_000 * (14 * n + k),
            "log_name": log_name,
            "log_token": f"{log_name}_token",
            "scene_name": f"log-0001-scene-{n:04d}",
            "scene_token": f"scene_{sc['token']}",
            "map_location": "las_vegas",
            "roadblock_ids": ["rb_0", "rb_1"],
            "vehicle_name": "synthetic",
            "can_bus": can_bus,
            "lidar_path": f"{log_name}/MergedPointCloud/{token}.pcd",
            "lidar2ego_translation": l2e_t,
            "lidar2ego_rotation": [l2e_q.w, l2e_q.x, l2e_q.y, l2e_q.z],
            "ego2global_translation": can_bus[:3],
            "ego2global_rotation": can_bus[3:7],
            "ego_dynamic_state": dyn,
            "traffic_lights": [(1234, False), (1235, True)],
            "driving_command": np.asarray(sc["command"]).astype(int),
            "cams": cams,
            "sample_prev": None,
            "sample_next": None,
            "ego2global": e2g,
            "lidar2ego": l2e,
            "lidar2global": e2g @ l2e,
            "anns": anns,
        })
    for a, b in zip(frames[:-1], frames[1:]):
        a["sample_next"], b["sample_prev"] = b["token"], a["token"]
    return frames


def write_logs(scenes, logs_dir: Path, blobs_dir: Path, jpeg: bytes):
    """Scenes -> OpenScene logs of LOG_SCENES scenes each (pickle.HIGHEST_PROTOCOL) and one JPEG per camera blob."""
    logs_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for a in range(0, len(scenes), LOG_SCENES):
        name = f"2021.01.01.00.00.00_veh-00_{a:05d}_{a + LOG_SCENES:05d}"
        frames = [f for n, sc in enumerate(scenes[a:a + LOG_SCENES]) for f in openscene_frames(sc, name, n,
                                                                                               1_600_000_000_000_000)]
        (logs_dir / f"{name}.pkl").write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
        for f in frames:
            for c in f["cams"].values():
                (blobs_dir / c["data_path"]).parent.mkdir(parents=True, exist_ok=True)
                (blobs_dir / c["data_path"]).write_bytes(jpeg)
        names.append(name)
    return names


def navsim_metric_cache(scene, sc, path: Path):
    """A real NAVSIM MetricCache of one scene: ego state and observation through NAVSIM's NavSimScenario and
    MetricCacheProcessor from the logged frames; drivable map, route, centerline and PDM-Closed from the inputs."""
    from nuplan.common.actor_state.state_representation import StateSE2
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from shapely.geometry import Polygon
    from navsim.common.dataclasses import Trajectory
    from navsim.evaluate.pdm_score import transform_trajectory
    from navsim.planning.metric_caching.metric_cache import MetricCache
    from navsim.planning.metric_caching.metric_cache_processor import MetricCacheProcessor
    from navsim.planning.scenario_builder.navsim_scenario import NavSimScenario
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import PDMDrivableMap
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_path import PDMPath
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    scenario = NavSimScenario(scene, map_root="unused", map_version="nuplan-maps-v1.0")
    ego_state = scenario.initial_ego_state
    observation = MetricCacheProcessor(None, False)._interpolate_gt_observation(scenario)
    polys = sc["map"]["polygons"]
    drivable = PDMDrivableMap([p["id"] for p in polys], [SemanticMapLayer[p["type"]] for p in polys],
                              np.array([Polygon(p["exterior"]) for p in polys], dtype=object))
    centerline = PDMPath([StateSE2(*p) for p in sc["map"]["centerline"]])
    ref = Trajectory(np.asarray(sc["reference"], np.float64), TrajectorySampling(time_horizon=4, interval_length=0.5))
    return MetricCache(path, transform_trajectory(ref, ego_state), ego_state, observation, centerline,
                       list(sc["map"]["route_lane_ids"]), drivable)


class RecordingUnpickler(pickle.Unpickler):
    """Unpickles as usual and records every (module, name) global it resolves."""
    def __init__(self, f):
        super().__init__(f)
        self.seen = set()

    def find_class(self, module, name):
        self.seen.add((module, name))
        return super().find_class(module, name)


def run(cmd, env, log):
    """Run a NAVSIM script; its output goes to log; returns the exit code."""
    with open(log, "w") as fh:
        return subprocess.run(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT).returncode


def navsim_step(work: Path):
    import dataclasses
    import lzma
    import cv2
    import hydra
    import numpy
    import pytorch_lightning
    import scipy
    import shapely
    import torch
    from hydra.utils import instantiate
    from omegaconf import OmegaConf
    from tqdm import tqdm
    from navsim.common.dataclasses import SceneFilter, SensorConfig, Trajectory
    from navsim.common.dataloader import MetricCacheLoader, SceneLoader
    from navsim.evaluate.pdm_score import pdm_score
    sys.path.insert(0, str(REPO))
    import navsim_bridge as nb

    inputs = json.loads((work / "inputs.json").read_text())
    scenes, anchors = inputs["scenes"], np.asarray(inputs["anchors"])
    root = work / "navsim"
    shutil.rmtree(root, ignore_errors=True)
    logs, blobs = root / "navsim_logs" / "synthetic", root / "sensor_blobs" / "synthetic"
    cache_dir = root / "metric_cache"
    ok, jpeg = cv2.imencode(".jpg", np.full((1080, 1920, 3), 90, np.uint8))
    log_names = write_logs(scenes, logs, blobs, jpeg.tobytes())
    res = dict(versions=dict(python=sys.version.split()[0], numpy=numpy.__version__, shapely=shapely.__version__,
                             scipy=scipy.__version__, torch=torch.__version__, hydra=hydra.__version__,
                             pytorch_lightning=pytorch_lightning.__version__,
                             navsim=os.environ.get("NAVSIM_COMMIT", ""),
                             nuplan_devkit=os.environ.get("NUPLAN_COMMIT", "")))

    # (a) the logs: protocol, the globals their numpy arrays need here, NAVSIM's SceneLoader
    r = RecordingUnpickler(open(logs / f"{log_names[0]}.pkl", "rb"))
    frames0 = r.load()
    res["logs"] = dict(protocol=pickle.HIGHEST_PROTOCOL, names=log_names, frame_keys=sorted(frames0[0]),
                       ann_keys=sorted(frames0[0]["anns"]), cam_keys=sorted(frames0[0]["cams"]["CAM_F0"]),
                       globals_numpy_1_23=sorted(".".join(g) for g in r.seen))
    t = time.time()
    filt = SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=None, has_route=True)
    loader = SceneLoader(logs, blobs, filt)
    cams = dict(dataclasses.asdict(SensorConfig.build_all_sensors([3])), lidar_pc=False)   # 8 cameras of frame 3
    with_cams = SceneLoader(logs, blobs, dataclasses.replace(filt, tokens=tokens_all(scenes)[:1]), SensorConfig(**cams))
    navtrain_like = SceneLoader(logs, blobs, dataclasses.replace(filt, frame_interval=1))
    tokens = tokens_all(scenes)
    diffs = dict(history=0.0, human=0.0, velocity=0.0, command=0.0)
    for sc in scenes:
        scene = nb.scene_without_map(loader, sc["token"])
        hist, fut = scene.get_history_trajectory().poses, scene.get_future_trajectory(8).poses
        d = lambda a, b: amax(np.c_[np.asarray(a)[:, :2] - np.asarray(b)[:, :2], wrap(np.subtract(a, b)[:, 2])])
        diffs["history"] = max(diffs["history"], d(hist, sc["history"]))
        diffs["human"] = max(diffs["human"], d(fut, sc["human"]))
        ai = loader.get_agent_input_from_token(sc["token"])
        diffs["velocity"] = max(diffs["velocity"], float(np.abs(np.r_[ai.ego_statuses[-1].ego_velocity,
                                                                     ai.ego_statuses[-1].ego_acceleration] -
                                                               np.asarray(sc["ego"][3:7])).max()))
        diffs["command"] = max(diffs["command"], amax(ai.ego_statuses[-1].driving_command - np.asarray(sc["command"])))
    img = with_cams.get_agent_input_from_token(tokens[0]).cameras[3].cam_f0.image
    res["scene_loader"] = dict(tokens_equal=sorted(loader.tokens) == sorted(tokens), n_tokens=len(loader.tokens),
                               windows_frame_interval_1=len(navtrain_like.tokens), windows_default=len(loader.tokens),
                               frames_per_log=14 * LOG_SCENES, max_abs_diff=diffs, camera_image_shape=list(img.shape),
                               seconds=round(time.time() - t, 1))

    # (b) real NAVSIM metric caches, dumped and reloaded, and pdm_score on every candidate
    paths = []
    for sc in tqdm(scenes, desc="metric caches"):
        scene = nb.scene_without_map(loader, sc["token"])
        path = cache_dir / scene.scene_metadata.log_name / "unknown" / sc["token"] / "metric_cache.pkl"
        navsim_metric_cache(scene, sc, path).dump()
        paths.append(str(path))
    (cache_dir / "metadata").mkdir(parents=True, exist_ok=True)
    (cache_dir / "metadata" / "metric_cache_metadata_node_0.csv").write_text("file_name\n" + "\n".join(paths) + "\n")
    cfg = OmegaConf.load(Path(os.environ["NAVSIM_DEVKIT_ROOT"]) / "navsim/planning/script/config/pdm_scoring/"
                         "default_scoring_parameters.yaml")
    simulator, scorer = instantiate(cfg.simulator), instantiate(cfg.scorer)
    mc_loader, scores, t = MetricCacheLoader(cache_dir), {}, time.time()
    for sc in tqdm(scenes, desc="pdm_score"):
        mc = mc_loader.get_from_token(sc["token"])
        rows = []
        for cand in candidates(sc, anchors):
            r = pdm_score(mc, Trajectory(cand), simulator.proposal_sampling, simulator, scorer)
            rows.append([float(x) for x in dataclasses.astuple(r)])
        scores[sc["token"]] = {k: [row[i] for row in rows] for i, k in enumerate(KEYS)}
    res["pdm_score"] = dict(scores=scores, seconds=round(time.time() - t, 1),
                            observation_frames=len(mc_loader.get_from_token(tokens[0]).observation._occupancy_maps))

    # navsim_bridge export: the full set, a resumed run, then broken inputs (skip-and-count)
    out = root / "export"
    s1 = nb.export(logs, blobs, cache_dir, filt, out, image_hw=(64, 256))
    s2 = nb.export(logs, blobs, cache_dir, filt, out)
    broken = root / "broken"
    shutil.copytree(logs, broken / "logs")
    shutil.copytree(cache_dir / "metadata", broken / "metadata")
    (broken / "logs" / "2021.99.99.truncated.pkl").write_bytes((logs / f"{log_names[0]}.pkl").read_bytes()[:5000])
    csv = (broken / "metadata" / "metric_cache_metadata_node_0.csv")
    csv.write_text("\n".join(l for l in csv.read_text().splitlines() if f"/{tokens[1]}/" not in l) + "\n")
    frames = pickle.load(open(logs / f"{log_names[1]}.pkl", "rb"))
    cut = [f["token"] for f in frames].index(f"{tokens[LOG_SCENES + 1]}_f5")
    for f in frames[cut:]:                    # a 2 Hz frame lost before this one: a 1 s gap, the log goes on
        f["timestamp"] += 500_000
    (broken / "logs" / f"{log_names[1]}.pkl").write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
    shutil.copytree(blobs, broken / "blobs")
    lost = next(f for f in frames if f["token"] == tokens[LOG_SCENES + 3])["cams"]["CAM_L0"]["data_path"]
    (broken / "blobs" / lost).unlink()
    s3 = nb.export(broken / "logs", broken / "blobs", broken, filt, root / "export_broken")
    res["export"] = dict(first=s1, resumed=s2, broken=s3, skipped_tsv=(root / "export_broken" / "skipped.tsv")
                         .read_text().splitlines(), folder=str(out))

    # (c) run_create_submission_pickle.py with EMPlanAgent vs our submission writer, on the same plans
    plans = np.stack([np.asarray(sc["constant_velocity"], np.float32) for sc in scenes])
    plans[:, :, 1] += np.linspace(-0.5, 0.5, len(scenes), dtype=np.float32)[:, None]   # one distinct plan per token
    np.savez(root / "plans.npz", tokens=np.array(tokens), plans=plans)
    hyd = root / "hydra"
    nb.write_agent_yaml(hyd)
    (hyd / "train_test_split" / "scene_filter").mkdir(parents=True)
    (hyd / "train_test_split" / "synthetic.yaml").write_text("defaults:\n  - scene_filter: synthetic\n\n"
                                                             "data_split: synthetic\n")
    (hyd / "train_test_split" / "scene_filter" / "synthetic.yaml").write_text(
        "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\nnum_history_frames: 4\n"
        "num_future_frames: 10\nframe_interval: null\nhas_route: true\nmax_scenes: null\nlog_names: null\n"
        "tokens:\n" + "".join(f"  - '{t}'\n" for t in tokens))
    authors = "A. One, B. Two"
    ours = nb.write_submission(root / "ours" / "submission.pkl", tokens, plans, "EMPlan", authors, "a@b.c", "Inst",
                               "Here", expected=nb.split_tokens(hyd / "train_test_split/scene_filter/synthetic.yaml",
                                                                logs))
    env = dict(os.environ, PYTHONPATH=os.environ["PYTHONPATH"] + os.pathsep + str(REPO), OPENSCENE_DATA_ROOT=str(root),
               NAVSIM_EXP_ROOT=str(root / "exp"), HYDRA_FULL_ERROR="1")
    script = Path(os.environ["NAVSIM_DEVKIT_ROOT"]) / "navsim/planning/script"
    common = [f"hydra.searchpath=[pkg://navsim.planning.script.config.common,file://{hyd}]", "agent=emplan_agent",
              f"agent.plans_path={root / 'plans.npz'}", f"agent.index_path={out / 'index.tsv'}",
              "train_test_split=synthetic", "experiment_name=check"]
    (root / "theirs").mkdir()
    rc_sub = run([sys.executable, str(script / "run_create_submission_pickle.py"), *common,
                  f"output_dir={root / 'theirs'}", "team_name=EMPlan", f"authors='{authors}'", "email=a@b.c",
                  "institution=Inst", "country=Here"],
                 env, root / "run_create_submission_pickle.log")
    a = pickle.load(open(ours, "rb"))
    b = pickle.load(open(root / "theirs" / "submission.pkl", "rb")) if rc_sub == 0 else {}
    pa, pb = a["predictions"][0], (b.get("predictions") or [{}])[0]
    same_plans = set(pa) == set(pb) and all(np.array_equal(pa[t].poses, pb[t].poses) and pa[t].poses.dtype ==
                                            pb[t].poses.dtype and pa[t].trajectory_sampling == pb[t].trajectory_sampling
                                            for t in pa)
    ordered = pickle.dumps({**a, "predictions": [{t: pa[t] for t in pb}]})
    res["submission"] = dict(rc=rc_sub, metadata_equal={k: a[k] == b.get(k) for k in a if k != "predictions"},
                             authors=b.get("authors"), tokens=len(pb), plans_equal=same_plans,
                             bytes_equal_in_navsim_order=ordered == (root / "theirs" / "submission.pkl").read_bytes()
                             if rc_sub == 0 else False)
    # the same agent through run_pdm_score.py, and our pickle through run_pdm_score_from_submission.py
    rc_pdm = run([sys.executable, str(script / "run_pdm_score.py"), *common, "worker=sequential",
                  f"metric_cache_path={cache_dir}", f"output_dir={root / 'pdm'}"], env, root / "run_pdm_score.log")
    rc_from = run([sys.executable, str(script / "run_pdm_score_from_submission.py"), "train_test_split=synthetic",
                   f"hydra.searchpath=[pkg://navsim.planning.script.config.common,file://{hyd}]",
                   f"submission_file_path={ours}", f"metric_cache_path={cache_dir}", f"output_dir={root / 'from_sub'}"],
                  env, root / "run_pdm_score_from_submission.log")
    direct = {}
    for sc, plan in zip(scenes, plans):
        r = pdm_score(mc_loader.get_from_token(sc["token"]), Trajectory(plan), simulator.proposal_sampling, simulator,
                      scorer)
        direct[sc["token"]] = float(r.score)
    import pandas as pd
    def csv_scores(folder):
        files = sorted(Path(folder).glob("*.csv"))
        if not files:
            return {}
        df = pd.read_csv(files[-1])
        return {str(t): float(s) for t, s in zip(df["token"], df["score"]) if t != "average"}
    res["scripts"] = dict(run_pdm_score=dict(rc=rc_pdm, scores=csv_scores(root / "pdm")),
                          run_pdm_score_from_submission=dict(rc=rc_from, scores=csv_scores(root / "from_sub")),
                          direct_pdm_score=direct)
    (work / "navsim.json").write_text(json.dumps(res))
    print(f"navsim: SceneLoader {res['scene_loader']['n_tokens']} tokens, {len(scores)} scenes scored in "
          f"{res['pdm_score']['seconds']} s; export {s1}; submission rc {rc_sub}, plans equal {same_plans}; "
          f"run_pdm_score rc {rc_pdm}, from_submission rc {rc_from} -> {work}/navsim.json")


# ------------------------------------------------------------------------------------------------ step 3: fixture
def agreement(navsim_scores, ours_scores):
    """Max abs differences per key and exact-match counts of the discrete keys over all candidates."""
    out = dict(max_abs_diff={}, discrete_exact={}, n=0)
    for token, nv in navsim_scores.items():
        ou = ours_scores[token]
        out["n"] += len(nv["score"])
        for k in KEYS:
            d = np.abs(np.asarray(nv[k]) - np.asarray(ou[k]))
            out["max_abs_diff"][k] = max(out["max_abs_diff"].get(k, 0.0), float(d.max()))
            if k in DISCRETE:
                out["discrete_exact"][k] = out["discrete_exact"].get(k, 0) + int((d == 0).sum())
    return out


def fixture(work: Path):
    sys.path.insert(0, str(REPO))
    import real
    inputs, ours, nv = (json.loads((work / f).read_text()) for f in ("inputs.json", "ours.json", "navsim.json"))
    scenes = inputs["scenes"]
    # the logs NAVSIM read, unpickled here (numpy 2): globals, and what real.py's restricted unpickler says
    log = work / "navsim" / "navsim_logs" / "synthetic" / f"{nv['logs']['names'][0]}.pkl"
    r = RecordingUnpickler(open(log, "rb"))
    r.load()
    try:
        real.read_log(log)
        verdict = "read"
    except real.LogFormatError as e:
        verdict = str(e).split(": ", 1)[-1]
    probe = pickle.dumps([{"a": np.zeros(3), "s": np.float64(1.0), "o": np.array(["x"], dtype=object)}], protocol=5)
    r2 = RecordingUnpickler(__import__("io").BytesIO(probe))
    r2.load()
    nv["logs"].update(globals_numpy_2_reading_them=sorted(".".join(g) for g in r.seen),
                      globals_numpy_2_writing=sorted(".".join(g) for g in r2.seen),
                      real_read_log=verdict[:200])
    # the export, read here with numpy alone, against the inputs
    worst = dict(obj_boxes=0.0, obj_first_velocity=0.0, centerline=0.0, map=0.0, pdm_closed=0.0, human=0.0, mc_ego=0.0)
    for sc in scenes:
        z = np.load(Path(nv["export"]["folder"]) / f"{sc['token']}.npz", allow_pickle=False)
        cache = scene_cache(sc)
        order = [list(z["obj_tokens"]).index(t) for t in cache.obj_tokens]
        d = z["obj_boxes"][order] - cache.obj_boxes
        d[..., 2] = wrap(d[..., 2])
        assert np.array_equal(z["obj_present"][order], cache.obj_present), sc["token"]
        worst["obj_boxes"] = max(worst["obj_boxes"], amax(d[..., :5]))
        first = cache.obj_present.argmax(1)                 # velocity: the first appearance's, as the scorer reads it
        m = np.arange(len(first))
        worst["obj_first_velocity"] = max(worst["obj_first_velocity"], amax(d[m, first, 5:7]))
        worst["centerline"] = max(worst["centerline"], float(np.abs(z["centerline"] - cache.centerline).max()))
        exteriors = np.split(z["ring_xy"], np.cumsum(z["ring_sizes"])[:-1])
        want = [np.asarray(p["exterior"]) for p in sc["map"]["polygons"]]
        worst["map"] = max(worst["map"], max(float(np.abs(a - b).max()) for a, b in zip(exteriors, want)))
        worst["pdm_closed"] = max(worst["pdm_closed"], float(np.abs(z["pdm_closed"] - cache.reference).max()))
        worst["human"] = max(worst["human"], float(np.abs(z["future"][:8] - np.asarray(sc["human"])).max()))
        worst["mc_ego"] = max(worst["mc_ego"], float(np.abs(z["mc_ego"] - cache.ego).max()))
    nv["export"]["max_abs_diff_vs_inputs"] = worst
    nv["export"]["keys"] = sorted(z.files)
    fx = dict(format=FORMAT, about=__doc__.split("\n\n")[0], versions=nv["versions"], anchors=inputs["anchors"],
              scenes=[dict(sc, navsim=nv["pdm_score"]["scores"][sc["token"]], ours=ours[sc["token"]]["global_frame"],
                           ours_local_frame=ours[sc["token"]]["local_frame"]) for sc in scenes],
              agreement=dict(global_frame=agreement(nv["pdm_score"]["scores"], {t: o["global_frame"] for t, o in
                                                                                ours.items()}),
                             local_frame=agreement(nv["pdm_score"]["scores"], {t: o["local_frame"] for t, o in
                                                                               ours.items()})),
              logs=nv["logs"], scene_loader=nv["scene_loader"], export={k: v for k, v in nv["export"].items()
                                                                         if k != "folder"},
              submission=nv["submission"], scripts=nv["scripts"],
              pdm_score=dict(seconds=nv["pdm_score"]["seconds"],
                             observation_frames=nv["pdm_score"]["observation_frames"]))
    FIXTURE.write_text(json.dumps(fx, separators=(",", ":")))
    g = fx["agreement"]["global_frame"]
    print(f"fixture: {FIXTURE} ({FIXTURE.stat().st_size / 1e3:.0f} kB); {g['n']} candidates, "
          f"discrete exact {g['discrete_exact']}, max |d| {g['max_abs_diff']}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("step", choices=("make", "navsim", "fixture"))
    ap.add_argument("--work", default="/tmp/navsim_v11_check", help="scratch folder shared by the three steps")
    a = ap.parse_args()
    Path(a.work).mkdir(parents=True, exist_ok=True)
    {"make": make, "navsim": navsim_step, "fixture": fixture}[a.step](Path(a.work))
