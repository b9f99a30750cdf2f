"""Verify the project against a real NAVSIM v1.1 environment; writes tests/fixtures/navsim_v11_check.json and the
small export fixture tests/fixtures/navsim_export/.

Three steps, two environments (plain JSON / npz and a weights-only torch file between them, never pickles):

    python tests/navsim_v11_check.py make --work /tmp/nv          # project env: synthetic scenes, planner, our scores
    source $NV/env.sh && $NV/venv/bin/python tests/navsim_v11_check.py navsim --work /tmp/nv   # NAVSIM v1.1 env
    python tests/navsim_v11_check.py fixture --work /tmp/nv       # project env: compare; --write-fixtures replaces
                                                                  # the committed ones

The `navsim` step runs in a NAVSIM v1.1 environment (docs/navsim.md builds one in $NV) and needs, and refuses to run
without:
    PYTHONPATH           NAVSIM's and nuplan-devkit's source folders (this repository is added by the step itself)
    NAVSIM_DEVKIT_ROOT   NAVSIM's source folder (its hydra configs and scripts)
    NAVSIM_COMMIT        the NAVSIM commit of those sources (3e8291b...: tag v1.1's code), recorded in the fixture
    NUPLAN_COMMIT        the nuplan-devkit commit (ce3c323...: tag nuplan-devkit-v1.2), recorded in the fixture
`fixture` compares everything and writes the fixtures into --work; with --write-fixtures it replaces the committed
tests/fixtures/navsim_v11_check.json and tests/fixtures/navsim_export/ too.

`make` builds a tiny synthetic cache (data.build_cache), trains a tiny camera EMPlan for 20 Stage I epochs and writes
its planner export (real.export.export_agent, what `python evaluate.py --export` writes), takes the 20 test scenes and
32 of the 256 anchors, places each scene at its own global pose and writes inputs.json (global frame, coordinates
rounded to 1e-4 m and headings to 1e-6 rad, so that the fixture holds exactly what both scorers read), ours.json
(scorer.score on those inputs; the planner's plans from our data pipeline) and camera blobs: each scene's 64 x 256
strip blown up 16x into 1920 x 1080 PNGs whose TransFuser crop-and-resize gives the strip back exactly.
`navsim` writes the scenes as OpenScene logs (every key OpenScene's log generator writes, pickle protocol 5) with
those blobs, reads them with NAVSIM's SceneLoader, builds real NAVSIM MetricCache objects (the observation through
NAVSIM's MetricCacheProcessor from the logs; map, route, centerline and PDM-Closed from the inputs), dumps and reloads
them with MetricCacheLoader, scores every candidate with NAVSIM's pdm_score, runs navsim_bridge export (also resumed
and with broken inputs), runs EMPlanAgent (our network) over the scenes directly and through NAVSIM's run_pdm_score.py,
run_create_submission_pickle.py and run_pdm_score_from_submission.py, writes our submission for the same plans, and
reads NAVSIM's scene-filter YAMLs with PyYAML. `fixture` reads the logs and the export back with real.py, compares
everything and writes the fixtures that tests/test_navsim_bridge.py checks without NAVSIM.
"""
import argparse
import hashlib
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
FORMAT = "emplan-navsim-v11-check/2"
KEYS = ("nc", "dac", "ep", "ttc", "c", "ddc", "score")
DISCRETE = ("nc", "dac", "ttc", "c", "ddc")
LOG_SCENES = 5                    # scenes per synthetic log (14 frames each, back to back)
CAMS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
STRIP_CAMS = ("CAM_L0", "CAM_F0", "CAM_R0")      # TransFuser's strip: 1088 | 1920 | 1088 columns of rows 28:-28
SPLIT = "synthetic"                               # the scene filter's name: exports/<SPLIT>/ for real.py
MAP_LOCATION = "us-nv-las-vegas-strip"            # a map name NAVSIM's map code accepts (nuPlan's Las Vegas)
NAVSIM_VARIABLES = ("PYTHONPATH", "NAVSIM_DEVKIT_ROOT", "NAVSIM_COMMIT", "NUPLAN_COMMIT")
TINY = ["--data.anchor_pool", "64",
        "--data.n_train", "24", "--data.n_val", "6", "--data.n_test", "20", "--data.anchor_sizes", "256",
        "--model.d_model", "32", "--model.n_heads", "2", "--model.n_layers", "1", "--model.d_ffn", "64",
        "--model.cnn_channels", "8", "16", "16", "32", "--epochs", "20", "--lr", "1e-3", "--batch_size", "8",
        "--workers", "1", "--device", "cpu"]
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
def blow_up(strip):
    """A (64, 256, 3) RGB strip -> L0, F0, R0 images (1080, 1920, 3) whose TransFuser crops (rows 28:-28; columns
    416:-416 of L0 / R0, all of F0), stitched and INTER_AREA-resized back to 64 x 256, give the strip exactly (every
    strip pixel becomes a 16 x 16 block)."""
    big = np.repeat(np.repeat(strip, 16, 0), 16, 1)                  # (1024, 4096, 3)
    out = []
    for cols, (a, b) in zip((slice(416, -416), slice(None), slice(416, -416)), ((0, 1088), (1088, 3008), (3008, 4096))):
        img = np.full((1080, 1920, 3), 255, np.uint8)                # the cropped-away border: white
        img[28:-28, cols] = big[:, a:b]
        out.append(img)
    return out


def make(work: Path, n_scenes=20):
    sys.path.insert(0, str(REPO))
    import cv2
    import torch
    import common
    import data
    import pretrain
    import scorer
    from real import export
    torch.set_num_threads(1)
    cfg = data.DataConfig(root=str(work / "tiny"), n_train=24, n_val=6, n_test=n_scenes, anchor_sizes=(256,), workers=1,
                          anchor_pool=64)
    root = data.build_cache(cfg)
    pretrain.main(["--data.root", str(root), *TINY, "--out", str(work / "ck" / "pretrain.pt"),
                   "--run_dir", str(work / "runs" / "pretrain")])
    src, _ = export.export_agent(work / "ck", work / "emplan_navsim.pt")
    net, _ = common.load_checkpoint(src)
    plans = common.predict(net, data.SceneDataset(root, "test"), torch.device("cpu"))["plan"][:n_scenes]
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
        ring = lambda p: np.round(to_global(np.c_[p, np.zeros(len(p))], p0)[:, :2], 4).tolist()   # noqa: E731
        polys = [dict(id=f"drivable_{j}", type=t, exterior=ring(p))
                 for j, (p, t) in enumerate(zip(c.drivable_polygons, c.drivable_types))]
        polys += [dict(id=str(i), type="LANE", exterior=ring(p)) for i, p in zip(c.lane_ids, c.lane_polygons)]
        ref = c.reference if c.reference is not None else scorer.pdm_closed(c)
        v = float(np.hypot(*dyn[:2]))
        cv = np.stack([np.arange(1, 9) * 0.5 * v, np.zeros(8), np.zeros(8)], 1)
        blobs = {}
        for cam, img in zip(STRIP_CAMS, blow_up(s.camera)):
            blobs[cam] = f"blobs/{s.token}/{cam}.png"
            (work / blobs[cam]).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(work / blobs[cam]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        out.append(dict(token=s.token, family=s.family, ego=ego.tolist(), command=np.asarray(s.command).tolist(),
                        history=np.round(s.ego_history, 4).tolist(), human=np.round(s.expert, 4).tolist(),
                        constant_velocity=np.round(cv, 4).tolist(), reference=np.round(ref, 4).tolist(),
                        objects=objects, blobs=blobs,
                        map=dict(polygons=polys, route_lane_ids=[str(i) for i in c.route_lane_ids],
                                 centerline=rounded_pose(to_global(c.centerline, p0)).tolist())))
    inputs = dict(format=FORMAT, anchors=anchors.tolist(), scenes=out)
    (work / "inputs.json").write_text(json.dumps(inputs))
    np.savez(work / "project.npz", tokens=np.array([s.token for s in scenes]), plans=plans,
             cameras=np.stack([s.camera for s in scenes]))
    ours = {}
    for sc in out:
        cands = candidates(sc, anchors)
        ours[sc["token"]] = dict(global_frame=results_dict(scorer.score(scene_cache(sc), cands)),
                                 local_frame=results_dict(scorer.score(scene_cache(sc, "local"), cands)))
    (work / "ours.json").write_text(json.dumps(ours))
    print(f"make: {len(out)} scenes, {len(anchors) + 2} candidates each, planner export {work}/emplan_navsim.pt -> "
          f"{work}/inputs.json, ours.json, project.npz, blobs/")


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
        ext = lambda c: "png" if j == 0 and c in STRIP_CAMS else "jpg"       # noqa: E731 (frame 3: our strip)
        cams = {c: dict(data_path=f"{log_name}/{c}/{token}.{ext(c)}", sensor2lidar_rotation=np.eye(3),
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
            "map_location": MAP_LOCATION,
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


def write_logs(scenes, logs_dir: Path, blobs_dir: Path, jpeg: bytes, work: Path):
    """Scenes -> OpenScene logs of LOG_SCENES scenes each (pickle.HIGHEST_PROTOCOL); the current frame's L0, F0, R0
    blobs are the scene's PNGs from `make`, every other camera blob a small JPEG."""
    logs_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for a in range(0, len(scenes), LOG_SCENES):
        name = f"2021.01.01.00.00.00_veh-00_{a:05d}_{a + LOG_SCENES:05d}"
        frames = [f for n, sc in enumerate(scenes[a:a + LOG_SCENES]) for f in openscene_frames(sc, name, n,
                                                                                               1_600_000_000_000_000)]
        (logs_dir / f"{name}.pkl").write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
        own = {(sc["token"], cam): work / rel for sc in scenes for cam, rel in sc["blobs"].items()}
        for f in frames:
            for cam, c in f["cams"].items():
                (blobs_dir / c["data_path"]).parent.mkdir(parents=True, exist_ok=True)
                src = own.get((f["token"], cam))
                (blobs_dir / c["data_path"]).write_bytes(src.read_bytes() if src else jpeg)
        names.append(name)
    return names


def csv_scores(folder):
    """token -> score of the newest CSV a NAVSIM script wrote in folder."""
    import pandas as pd
    files = sorted(Path(folder).glob("*.csv"))
    if not files:
        return {}
    df = pd.read_csv(files[-1])
    return {str(t): float(s) for t, s in zip(df["token"], df["score"]) if t != "average"}


def navsim_step(work: Path):
    missing = [v for v in NAVSIM_VARIABLES if not os.environ.get(v)]
    if missing:
        sys.exit(f"navsim_v11_check navsim: set {', '.join(missing)} (the module docstring says what each is); "
                 "nothing was run")
    import dataclasses
    import cv2
    import hydra
    import numpy
    import pytorch_lightning
    import scipy
    import shapely
    import torch
    import yaml
    from hydra.utils import instantiate
    from omegaconf import OmegaConf
    from tqdm import tqdm
    from navsim.common.dataclasses import SceneFilter, SensorConfig, Trajectory
    from navsim.common.dataloader import MetricCacheLoader, SceneLoader
    from navsim.evaluate.pdm_score import pdm_score
    sys.path.insert(0, str(REPO))
    from real import navsim_bridge as nb
    torch.set_num_threads(1)

    inputs = json.loads((work / "inputs.json").read_text())
    scenes, anchors = inputs["scenes"], np.asarray(inputs["anchors"])
    tokens = tokens_all(scenes)
    root = work / "navsim"
    shutil.rmtree(root, ignore_errors=True)
    logs, blobs = root / "navsim_logs" / SPLIT, root / "sensor_blobs" / SPLIT
    cache_dir = root / "metric_cache"
    ok, jpeg = cv2.imencode(".jpg", np.full((1080, 1920, 3), 90, np.uint8))
    log_names = write_logs(scenes, logs, blobs, jpeg.tobytes(), work)
    devkit = Path(os.environ["NAVSIM_DEVKIT_ROOT"])
    res = dict(versions=dict(python=sys.version.split()[0], numpy=numpy.__version__, shapely=shapely.__version__,
                             scipy=scipy.__version__, torch=torch.__version__, hydra=hydra.__version__,
                             pytorch_lightning=pytorch_lightning.__version__, opencv=cv2.__version__,
                             navsim=os.environ.get("NAVSIM_COMMIT", ""),
                             nuplan_devkit=os.environ.get("NUPLAN_COMMIT", "")))

    # (a) the logs: protocol, the globals their numpy arrays need here, NAVSIM's SceneLoader
    r = RecordingUnpickler(open(logs / f"{log_names[0]}.pkl", "rb"))
    frames0 = r.load()
    res["logs"] = dict(protocol=pickle.HIGHEST_PROTOCOL, names=log_names, frame_keys=sorted(frames0[0]),
                       ann_keys=sorted(frames0[0]["anns"]), cam_keys=sorted(frames0[0]["cams"]["CAM_F0"]),
                       globals_numpy_1_23=sorted(".".join(g) for g in r.seen), folder=str(logs))
    t = time.time()
    filt = SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=None, has_route=True)
    loader = SceneLoader(logs, blobs, filt)
    cams = dict(dataclasses.asdict(SensorConfig.build_all_sensors([3])), lidar_pc=False)   # 8 cameras of frame 3
    with_cams = SceneLoader(logs, blobs, dataclasses.replace(filt, tokens=tokens[:1]), SensorConfig(**cams))
    navtrain_like = SceneLoader(logs, blobs, dataclasses.replace(filt, frame_interval=1))
    diffs = dict(history=0.0, human=0.0, velocity=0.0, command=0.0)
    for sc in scenes:
        scene = nb.scene_without_map(loader, sc["token"])
        hist, fut = scene.get_history_trajectory().poses, scene.get_future_trajectory(8).poses
        d = lambda a, b: amax(np.c_[np.asarray(a)[:, :2] - np.asarray(b)[:, :2], wrap(np.subtract(a, b)[:, 2])])  # noqa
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
                               tokens_frame_interval_1=sorted(navtrain_like.tokens),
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
    cfg = OmegaConf.load(devkit / "navsim/planning/script/config/pdm_scoring/default_scoring_parameters.yaml")
    simulator, scorer = instantiate(cfg.simulator), instantiate(cfg.scorer)
    mc_loader, scores, t = MetricCacheLoader(cache_dir), {}, time.time()

    def navsim_scores(token, trajectories):
        mc = mc_loader.get_from_token(token)
        rows = [[float(x) for x in dataclasses.astuple(pdm_score(mc, Trajectory(np.asarray(c)),
                                                                  simulator.proposal_sampling, simulator, scorer))]
                for c in trajectories]
        return {k: [row[i] for row in rows] for i, k in enumerate(KEYS)}

    for sc in tqdm(scenes, desc="pdm_score"):
        scores[sc["token"]] = navsim_scores(sc["token"], candidates(sc, anchors))
    res["pdm_score"] = dict(scores=scores, seconds=round(time.time() - t, 1),
                            observation_frames=len(mc_loader.get_from_token(tokens[0]).observation._occupancy_maps))

    # (c) navsim_bridge export (as real.py reads it: exports/<filter name>/), resumed, with the strip, then broken
    hyd = root / "hydra"
    nb.write_agent_yaml(hyd)
    (hyd / "train_test_split" / "scene_filter").mkdir(parents=True)
    (hyd / "train_test_split" / f"{SPLIT}.yaml").write_text(f"defaults:\n  - scene_filter: {SPLIT}\n\n"
                                                            f"data_split: {SPLIT}\n")
    filter_yaml = hyd / "train_test_split" / "scene_filter" / f"{SPLIT}.yaml"
    filter_yaml.write_text("_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\nnum_history_frames: 4\n"
                           "num_future_frames: 10\nframe_interval: null\nhas_route: true\nmax_scenes: null\n"
                           "log_names: null\ntokens:\n" + "".join(f"  - '{t}'\n" for t in tokens))
    out = root / "exports" / SPLIT
    t = time.time()
    s1 = nb.export(logs, blobs, cache_dir, nb.load_scene_filter(filter_yaml), out)
    export_seconds = round(time.time() - t, 1)
    s2 = nb.export(logs, blobs, cache_dir, nb.load_scene_filter(filter_yaml), out)
    s_cam = nb.export(logs, blobs, cache_dir, nb.load_scene_filter(filter_yaml), root / "exports_strip" / SPLIT,
                      image_hw=(64, 256))
    broken = root / "broken"
    shutil.copytree(logs, broken / "logs")
    shutil.copytree(cache_dir / "metadata", broken / "metadata")
    (broken / "logs" / "2021.99.99.truncated.pkl").write_bytes((logs / f"{log_names[0]}.pkl").read_bytes()[:5000])
    csv = broken / "metadata" / "metric_cache_metadata_node_0.csv"
    csv.write_text("\n".join(ln for ln in csv.read_text().splitlines() if f"/{tokens[1]}/" not in ln) + "\n")
    frames = pickle.load(open(logs / f"{log_names[1]}.pkl", "rb"))
    cut = [f["token"] for f in frames].index(f"{tokens[LOG_SCENES + 1]}_f5")
    for f in frames[cut:]:                    # a 2 Hz frame lost before this one: a 1 s gap, the log goes on
        f["timestamp"] += 500_000
    (broken / "logs" / f"{log_names[1]}.pkl").write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
    shutil.copytree(blobs, broken / "blobs")
    lost = next(f for f in frames if f["token"] == tokens[LOG_SCENES + 3])["cams"]["CAM_L0"]["data_path"]
    (broken / "blobs" / lost).unlink()
    s3 = nb.export(broken / "logs", broken / "blobs", broken, nb.load_scene_filter(filter_yaml),
                   root / "export_broken")
    res["export"] = dict(first=s1, resumed=s2, strip=s_cam, broken=s3, seconds=export_seconds,
                         skipped_tsv=(root / "export_broken" / "skipped.tsv").read_text().splitlines(),
                         root=str(root / "exports"), strip_root=str(root / "exports_strip"),
                         filter_yaml=str(filter_yaml))

    # (d) EMPlanAgent: our network from the planner export, directly and in NAVSIM's own scripts
    ckpt = work / "emplan_navsim.pt"
    agent = nb.EMPlanAgent(str(ckpt))
    loader_cams = SceneLoader(logs, blobs, nb.load_scene_filter(filter_yaml), agent.get_sensor_config())
    strips = np.stack([nb.stitch([getattr(loader_cams.get_agent_input_from_token(t).cameras[-1], f"cam_{c[4:].lower()}")
                                  .image for c in nb.TRANSFUSER_CAMS], (64, 256)) for t in tokens])
    t = time.time()
    agent_tokens, agent_plans = nb.agent_plans(ckpt, logs, blobs, filter_yaml)
    agent_seconds = round(time.time() - t, 2)
    plans = np.stack([agent_plans[agent_tokens.index(tk)] for tk in tokens])
    np.savez(work / "agent.npz", tokens=np.array(tokens), plans=plans, strips=strips)
    direct = {tk: navsim_scores(tk, [p]) for tk, p in zip(tokens, plans)}
    bev = dict(torch.load(ckpt, weights_only=True))
    bev_cfg = json.loads(bev["config"])
    bev_cfg["model"]["input_mode"] = "bev"
    torch.save(dict(bev, config=json.dumps(bev_cfg)), root / "bev.pt")
    try:
        nb.EMPlanAgent(str(root / "bev.pt"))
        refused = ""
    except nb.BridgeError as e:
        refused = str(e)
    res["agent"] = dict(tokens=tokens, plans=plans.tolist(), scores=direct, seconds=agent_seconds,
                        sensor_config={k: v for k, v in dataclasses.asdict(agent.get_sensor_config()).items() if v},
                        bev_checkpoint_refused=refused, export_loads_weights_only=True,
                        export_keys=sorted(torch.load(ckpt, weights_only=True)))
    authors = "A. One, B. Two"
    ours = nb.write_submission(root / "ours" / "submission.pkl", agent_tokens, agent_plans, "EMPlan", authors,
                               "a@b.c", "Inst", "Here", expected=nb.split_tokens(filter_yaml, logs))
    env = dict(os.environ, PYTHONPATH=os.environ["PYTHONPATH"] + os.pathsep + str(REPO), OPENSCENE_DATA_ROOT=str(root),
               NAVSIM_EXP_ROOT=str(root / "exp"), HYDRA_FULL_ERROR="1")
    script = devkit / "navsim/planning/script"
    common = [f"hydra.searchpath=[pkg://navsim.planning.script.config.common,file://{hyd}]", "agent=emplan_agent",
              f"agent.checkpoint_path={ckpt}", f"train_test_split={SPLIT}", "experiment_name=check"]
    (root / "theirs").mkdir()
    rc_sub = run([sys.executable, str(script / "run_create_submission_pickle.py"), *common,
                  f"output_dir={root / 'theirs'}", "team_name=EMPlan", f"authors='{authors}'", "email=a@b.c",
                  "institution=Inst", "country=Here"], env, root / "run_create_submission_pickle.log")
    rc_cli = run([sys.executable, "-m", "real.navsim_bridge", "submission", "--checkpoint", str(ckpt),
                  "--navsim-logs", str(logs), "--sensor-blobs", str(blobs), "--split", str(filter_yaml),
                  "--out", str(root / "cli" / "submission.pkl"), "--team-name", "EMPlan", "--authors", authors,
                  "--email", "a@b.c", "--institution", "Inst", "--country", "Here"], env, root / "cli.log")
    a = pickle.load(open(ours, "rb"))
    b = pickle.load(open(root / "theirs" / "submission.pkl", "rb")) if rc_sub == 0 else {}
    pa, pb = a["predictions"][0], (b.get("predictions") or [{}])[0]
    same_plans = set(pa) == set(pb) and all(np.array_equal(pa[t].poses, pb[t].poses) and pa[t].poses.dtype ==
                                            pb[t].poses.dtype and pa[t].trajectory_sampling == pb[t].trajectory_sampling
                                            for t in pa)
    theirs = (root / "theirs" / "submission.pkl").read_bytes() if rc_sub == 0 else b""
    res["submission"] = dict(rc=rc_sub, metadata_equal={k: a[k] == b.get(k) for k in a if k != "predictions"},
                             authors=b.get("authors"), tokens=len(pb), plans_equal=same_plans,
                             bytes_equal=ours.read_bytes() == theirs, cli_rc=rc_cli,
                             cli_bytes_equal=rc_cli == 0 and (root / "cli" / "submission.pkl").read_bytes() == theirs)
    rc_pdm = run([sys.executable, str(script / "run_pdm_score.py"), *common, "worker=sequential",
                  f"metric_cache_path={cache_dir}", f"output_dir={root / 'pdm'}"], env, root / "run_pdm_score.log")
    rc_from = run([sys.executable, str(script / "run_pdm_score_from_submission.py"), f"train_test_split={SPLIT}",
                   f"hydra.searchpath=[pkg://navsim.planning.script.config.common,file://{hyd}]",
                   f"submission_file_path={ours}", f"metric_cache_path={cache_dir}", f"output_dir={root / 'from_sub'}"],
                  env, root / "run_pdm_score_from_submission.log")
    res["scripts"] = dict(run_pdm_score=dict(rc=rc_pdm, scores=csv_scores(root / "pdm")),
                          run_pdm_score_from_submission=dict(rc=rc_from, scores=csv_scores(root / "from_sub")),
                          direct_pdm_score={tk: v["score"][0] for tk, v in direct.items()})

    # (e) NAVSIM's scene-filter YAMLs as PyYAML reads them (fixture: real.openscene.read_scene_filter gives the same)
    filters = {}
    for f in sorted((devkit / "navsim/planning/script/config/common/train_test_split/scene_filter").glob("*.yaml")):
        d = yaml.safe_load(f.read_text())
        lists = {k: hashlib.sha1("\n".join(map(str, d.get(k) or [])).encode()).hexdigest() for k in ("log_names",
                                                                                                  "tokens")}
        filters[f.stem] = dict(path=str(f), lengths={k: len(d.get(k) or []) if d.get(k) is not None else None
                                                     for k in ("log_names", "tokens")}, sha1=lists,
                               **{k: d.get(k) for k in ("num_history_frames", "num_future_frames", "frame_interval",
                                                        "has_route", "max_scenes")})
    res["scene_filters"] = filters
    (work / "navsim.json").write_text(json.dumps(res))
    print(f"navsim: SceneLoader {res['scene_loader']['n_tokens']} tokens, {len(scores)} scenes scored in "
          f"{res['pdm_score']['seconds']} s; export {s1}; agent {agent_seconds} s; submission rc {rc_sub}, plans equal "
          f"{same_plans}, bytes equal {res['submission']['bytes_equal']}; run_pdm_score rc {rc_pdm}, from_submission "
          f"rc {rc_from} -> {work}/navsim.json")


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


# ------------------------------------------------------------------------------------------------ step 3: fixture
EXPORT_FIXTURE = REPO / "tests" / "fixtures" / "navsim_export"
EXPORT_TOKENS = 3                                  # scenes of the export committed as a fixture (compressed npz)


def scene_diffs(got, sc, camera=None):
    """Max abs differences of a real.py scene against its inputs.json scene (local frame) -> dict."""
    c, want = got.metric_cache, scene_cache(sc, "local")
    common = [i for i, t in enumerate(want.obj_tokens) if t in c.obj_tokens]
    order = [c.obj_tokens.index(want.obj_tokens[i]) for i in common]
    d = c.obj_boxes[order] - want.obj_boxes[common]
    d[..., 2] = wrap(d[..., 2])
    first = want.obj_present[common].argmax(1)
    pose = lambda a, b: amax(np.c_[np.asarray(a)[:, :2] - np.asarray(b)[:, :2], wrap(np.subtract(a, b)[:, 2])])  # noqa
    out = dict(history=pose(got.ego_history, sc["history"]), expert=pose(got.expert, sc["human"]),
               status=amax(np.r_[got.velocity, got.acceleration] - np.asarray(sc["ego"][3:7])),
               command=amax(np.asarray(got.command) - np.asarray(sc["command"])),
               obj_boxes=amax(d[..., :5] * want.obj_present[common][..., None]),
               obj_first_velocity=amax(d[np.arange(len(first)), first, 5:7]),
               objects_missing=float(len(want.obj_tokens) - len(common)),
               objects_extra=float(len(c.obj_tokens) - len(common)),
               presence_differs=float(not np.array_equal(c.obj_present[order], want.obj_present[common])),
               centerline=amax(np.c_[c.centerline[:, :2] - want.centerline[:, :2],
                                     wrap(c.centerline[:, 2] - want.centerline[:, 2])]),
               map=max(amax(a - b) for a, b in zip(c.drivable_polygons + c.lane_polygons,
                                                   want.drivable_polygons + want.lane_polygons)),
               reference=amax((c.reference if c.reference is not None else np.zeros((8, 3))) - want.reference))
    if camera is not None:
        out["camera"] = amax(got.camera.astype(int) - camera.astype(int)) if got.camera is not None else -1.0
    return out


def worst(rows):
    return {k: max(r[k] for r in rows) for k in rows[0]} if rows else {}


def fixture(work: Path, write=False):
    sys.path.insert(0, str(REPO))
    import io
    import data
    import real.logs
    import real.openscene
    import real.scene
    import scorer
    inputs, ours, nv = (json.loads((work / f).read_text()) for f in ("inputs.json", "ours.json", "navsim.json"))
    scenes, anchors = inputs["scenes"], inputs["anchors"]
    project, agent = np.load(work / "project.npz"), np.load(work / "agent.npz")
    cameras = dict(zip([str(t) for t in project["tokens"]], project["cameras"]))
    # the logs NAVSIM read, unpickled here (numpy 2): globals, and what real.py's restricted unpickler makes of them
    log = Path(nv["logs"]["folder"]) / f"{nv['logs']['names'][0]}.pkl"
    r = RecordingUnpickler(open(log, "rb"))
    r.load()
    try:
        real.openscene.read_log(log)
        verdict = "read"
    except real.scene.LogFormatError as e:
        verdict = str(e)[:200]
    probe = pickle.dumps([{"a": np.zeros(3), "s": np.float64(1.0), "o": np.array(["x"], dtype=object)}], protocol=5)
    r2 = RecordingUnpickler(io.BytesIO(probe))
    r2.load()
    nv["logs"].update(globals_numpy_2_reading_them=sorted(".".join(g) for g in r.seen),
                      globals_numpy_2_writing=sorted(".".join(g) for g in r2.seen), real_read_log=verdict)
    # real.py's own OpenScene path on those logs: NAVSIM's windows (frame interval 1 too), the scenes back
    by_token = {sc["token"]: sc for sc in scenes}
    logs = sorted(Path(nv["logs"]["folder"]).glob("*.pkl"))
    ours_fi1 = sorted(t for p in logs
                      for t, _ in real.openscene.scene_windows(real.openscene.read_log(p), frame_interval=1))
    cfg = data.DataConfig(image_hw=(64, 256))
    maps = {}
    for sc in scenes:
        polys = sc["map"]["polygons"]
        lanes = [p for p in polys if p["type"] == "LANE"]
        drv = [p for p in polys if p["type"] != "LANE"]
        maps[sc["token"]] = real.scene._map_dict(
            drivable=[np.asarray(p["exterior"]) for p in drv], drivable_types=[p["type"] for p in drv],
            lanes=[np.asarray(p["exterior"]) for p in lanes], lane_ids=[p["id"] for p in lanes], lane_centers=[],
            centerline=np.asarray(sc["map"]["centerline"]), route_lane_ids=sc["map"]["route_lane_ids"],
            reference=np.asarray(sc["reference"]))
    from_logs = real.logs.load_source("navsim", Path(nv["logs"]["folder"]).parent.parent, SPLIT, cfg,
                                      provider=real.openscene.static_maps(maps),
                                      sensor_root=Path(nv["logs"]["folder"]).parent.parent / "sensor_blobs" / SPLIT)
    # the export, read with numpy alone: the same scenes, the same scores as NAVSIM's pdm_score
    report = real.logs.Report()
    from_export = real.logs.load_source("navsim", nv["export"]["root"], SPLIT, cfg,
                                        scene_filter=nv["export"]["filter_yaml"], report=report)
    strip_export = real.logs.load_source("navsim", nv["export"]["strip_root"], SPLIT, cfg,
                                         scene_filter=nv["export"]["filter_yaml"], sensor_root="/nonexistent")
    agent_plans = dict(zip([str(t) for t in agent["tokens"]], agent["plans"]))
    res_export = {}
    got_c, got_a = {}, {}
    for s in from_export:
        got_c[s.token] = results_dict(scorer.score(s.metric_cache, candidates(by_token[s.token], anchors)))
        got_a[s.token] = results_dict(scorer.score(s.metric_cache, agent_plans[s.token][None].astype(np.float64)))
    res_export["ours_vs_navsim"] = agreement({t: nv["pdm_score"]["scores"][t] for t in got_c}, got_c)
    res_export["agent_plans_ours_vs_navsim"] = agreement({t: nv["agent"]["scores"][t] for t in got_a}, got_a)
    ours_agent_global = {sc["token"]: results_dict(scorer.score(scene_cache(sc), agent_plans[sc["token"]][None]
                                                                .astype(np.float64))) for sc in scenes}
    project_plans = dict(zip([str(t) for t in project["tokens"]], project["plans"]))
    nv["export"].update(
        read=dict(n=len(from_export), tokens_equal=sorted(s.token for s in from_export) == sorted(by_token),
                  report=report.line("navsim")),
        max_abs_diff_vs_inputs=worst([scene_diffs(s, by_token[s.token], cameras[s.token]) for s in from_export]),
        strip_export_camera=max(amax(s.camera.astype(int) - cameras[s.token].astype(int)) for s in strip_export),
        scores=res_export, keys=sorted(np.load(next(Path(nv["export"]["root"], SPLIT).rglob("*.npz"))).files))
    nv["logs"].update(real_windows_frame_interval_1_equal=ours_fi1 == nv["scene_loader"]["tokens_frame_interval_1"],
                      real_windows_frame_interval_1=len(ours_fi1),
                      real_scenes_max_abs_diff=worst([scene_diffs(s, by_token[s.token], cameras[s.token])
                                                      for s in from_logs]))
    nv["agent"].update(
        plans_max_abs_diff_vs_project_env=max(amax(agent_plans[t] - project_plans[t]) for t in agent_plans),
        strip_max_abs_diff_vs_project_camera=max(amax(a.astype(int) - cameras[str(t)].astype(int))
                                                 for t, a in zip(agent["tokens"], agent["strips"])),
        ours_vs_navsim_global_frame=agreement(nv["agent"]["scores"], ours_agent_global))
    # NAVSIM's scene-filter YAMLs: our reader (no PyYAML) against PyYAML's values
    yaml_check = {}
    for name, f in nv["scene_filters"].items():
        mine = real.openscene.read_scene_filter(f["path"])
        lists = {k: hashlib.sha1("\n".join(map(str, mine.get(k) or [])).encode()).hexdigest()
                 for k in ("log_names", "tokens")}
        yaml_check[name] = all(mine[k] == f[k] for k in ("num_history_frames", "num_future_frames", "frame_interval",
                                                          "has_route", "max_scenes")) and lists == f["sha1"]
    nv["scene_filters_read_by_real_py"] = yaml_check
    # the export fixture: the first EXPORT_TOKENS tokens, compressed, their sensor blobs left out; into --work, and
    # over the committed one only when asked
    fixture_file, export_fixture = (FIXTURE, EXPORT_FIXTURE) if write else (work / FIXTURE.name, work / "navsim_export")
    shutil.rmtree(export_fixture, ignore_errors=True)
    src, dst = Path(nv["export"]["root"]) / SPLIT, export_fixture / SPLIT
    keep = [ln.split("\t") for ln in (src / "index.tsv").read_text().splitlines()[1:]][:EXPORT_TOKENS]
    for token, log_name, _ in keep:
        (dst / log_name).mkdir(parents=True, exist_ok=True)
        with np.load(src / log_name / f"{token}.npz", allow_pickle=False) as z:
            np.savez_compressed(dst / log_name / f"{token}.npz", **{k: z[k] for k in z.files})
    (dst / "index.tsv").write_text("token\tlog_name\ttimestamp_us\n" + "".join("\t".join(r) + "\n" for r in keep))
    (dst / "skipped.tsv").write_text("log_name\ttoken\treason\n")
    (dst / "summary.json").write_text(json.dumps(dict(json.loads((src / "summary.json").read_text()), sensor_blobs="")))
    fx = dict(format=FORMAT, about=__doc__.split("\n\n")[0], versions=nv["versions"], anchors=anchors,
              scenes=[dict(sc, navsim=nv["pdm_score"]["scores"][sc["token"]], ours=ours[sc["token"]]["global_frame"],
                           ours_local_frame=ours[sc["token"]]["local_frame"],
                           agent_plan=np.asarray(agent_plans[sc["token"]]).tolist(),
                           agent_navsim=nv["agent"]["scores"][sc["token"]]) for sc in scenes],
              agreement=dict(global_frame=agreement(nv["pdm_score"]["scores"], {t: o["global_frame"] for t, o in
                                                                                ours.items()}),
                             local_frame=agreement(nv["pdm_score"]["scores"], {t: o["local_frame"] for t, o in
                                                                               ours.items()})),
              logs=nv["logs"], scene_loader={k: v for k, v in nv["scene_loader"].items()
                                             if k != "tokens_frame_interval_1"},
              export={k: v for k, v in nv["export"].items() if not k.endswith(("root", "yaml"))},
              export_fixture=dict(tokens=[r[0] for r in keep], split=SPLIT),
              agent={k: v for k, v in nv["agent"].items() if k not in ("plans", "scores", "tokens")},
              submission=nv["submission"], scripts=nv["scripts"], scene_filters=nv["scene_filters_read_by_real_py"],
              scene_filter_values={k: {kk: vv for kk, vv in v.items() if kk not in ("path", "sha1")}
                                   for k, v in nv["scene_filters"].items()},
              pdm_score=dict(seconds=nv["pdm_score"]["seconds"],
                             observation_frames=nv["pdm_score"]["observation_frames"]))
    fixture_file.write_text(json.dumps(fx, separators=(",", ":")))
    g = fx["agreement"]["global_frame"]
    print(f"fixture: {fixture_file} ({fixture_file.stat().st_size / 1e3:.0f} kB), {export_fixture} "
          f"({sum(p.stat().st_size for p in export_fixture.rglob('*') if p.is_file()) / 1e3:.0f} kB); {g['n']} "
          f"candidates, discrete exact {g['discrete_exact']}, max |d| {g['max_abs_diff']}; export read back "
          f"{nv['export']['read']}, agent {fx['agent']}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("step", choices=("make", "navsim", "fixture"))
    ap.add_argument("--work", default="/tmp/navsim_v11_check", help="scratch folder shared by the three steps")
    ap.add_argument("--write-fixtures", action="store_true", help="fixture step: also replace the committed fixtures")
    a = ap.parse_args()
    Path(a.work).mkdir(parents=True, exist_ok=True)
    if a.step == "fixture":
        fixture(Path(a.work), write=a.write_fixtures)
    else:
        {"make": make, "navsim": navsim_step}[a.step](Path(a.work))
