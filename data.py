"""NAVSIM-shaped scenes: the scene format, k-means anchors, anchor targets S*_sim and the sharded dataset cache.

    python data.py                          # build ./data/synthetic (and S*_sim of N = 256) if missing, print the time
    python data.py --stats                  # test split: families, commands, PDMS of Human / PDM-Closed / CV
    python data.py --show 8                 # PNGs (camera strip, BEV map, expert) of 8 test scenes
    python data.py --data.n_train 4000      # another size (into another --data.root, or the old cache is rebuilt)
    python data.py --data.metric v2 --data.root data/synthetic_v2   # S*_sim from NAVSIM v2's sub-scores

Every scene follows NAVSIM conventions (navsim/common/dataclasses.py): the local frame sits at the current rear axle,
x forward, y left, heading CCW in radians; 4 history poses (-1.5..0 s) and 8 future poses (0.5..4.0 s) at 2 Hz.
The scenes come from world.py (a lane graph with ten scenario families, IDM agents, a privileged expert, cameras
and BEV; for NAVSIM v2 traffic lights, the ego's past and, in the test split, each scene 0.5 s earlier); this file
samples them into train / val / test, fits the anchors, scores them with scorer.py and caches it all. The files on
disk and their one writer (`CacheWriter`, for synthetic caches and those converted from real logs alike: it builds
beside the target folder and swaps the result in only when complete) are store/cache.py's; the readers here
(`load_*`, `SceneDataset`) never write.
"""
import contextlib
import ctypes
import hashlib
import json
import multiprocessing
import os
import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import List, Optional, Tuple

import cv2
import numpy as np
import torch
from tqdm import tqdm

import scorer
import world
from config import arg, nested, parse_config
from scorer import MetricCache
from store.cache import FORMAT_VERSION, CacheError, CacheWriter, is_cache, read_meta, read_npz, write_targets
from world import FAMILIES

SPLITS = {"train": 1, "val": 2, "test": 3}               # disjoint seed streams
ANCHOR_POOL_STREAM = 4                                                 # the seed stream of the anchors' pool of expert futures
BEV_CLASSES = ("background", "road", "walkways", "centerline", "static_objects", "vehicles", "pedestrians")


@dataclass
class DataConfig:
    root: str = arg("data/synthetic", "cache folder")
    n_train: int = arg(1200, "training scenes (sized for the 3-min build on 2 cores; navtrain: 103k)", lo=1)
    n_val: int = arg(100, "validation scenes", lo=1)
    n_test: int = arg(400, "test scenes (NAVSIM navtest has 12k)", lo=1)
    seed: int = arg(0, "master seed; splits use disjoint seed streams", lo=0)
    image_hw: Tuple[int, int] = arg((64, 256), "stitched L0|F0|R0 strip (paper and TransFuser: 256 x 1024, --preset "
                                               "paper; CPU sizes: 64 x 256)", lo=8)
    bev_hw: Tuple[int, int] = arg((64, 128), "BEV rows (forward) x cols (left); TransFuser: 128 x 256", lo=8)
    bev_res: float = arg(0.5, "m per BEV pixel (TransFuser: 0.25)", positive=True)
    anchor_sizes: Tuple[int, ...] = arg((128, 256, 512), "anchor vocabularies fitted with the data (others, e.g. "
                                                         "8192, when a run first asks for them)", lo=1)
    anchor_pool: int = arg(0, "ours (--recipe ours: 4096): fit the anchors on this many expert futures of their own "
                              "seed stream (drawn without cameras or scoring; the same pool for every N); 0 = the "
                              "paper's k-means over the training split's experts (real logs always use their own "
                              "training experts)", lo=0)
    heading_scale: float = arg(1.0, "k-means feature = (x, y, heading * scale); 1.0 = raw radians, as WoTE",
                               positive=True)
    ep_mode: str = arg("pairwise", "EP of each anchor normalised by PDM-Closed, as NAVSIM scores a token",
                       choices=("pairwise", "batch"))
    metric: str = arg("v1.1", "the score of the anchor targets S*_sim: v1.1 PDMS (the paper's) | v2 EPDMS sub-scores "
                              "(human filter with the expert, no previous frame) mapped onto the five heads: NC, "
                              "DAC * DDC * TLC, EP, TTC, (LK + HC) / 2", choices=("v1.1", "v2"))
    past_frame: bool = arg(False, "also keep every sample's camera strip and BEV 0.5 s earlier, seen from the ego's "
                                  "pose then; a model trained on it reads both frames (ours: the paper and TransFuser "
                                  "see the current frame only; NAVSIM keeps 4 past frames)")
    shard_size: int = arg(256, "scenes per shard file", lo=1)
    workers: int = arg(0, "processes (0 = all cores); does not change the data", lo=0)


@dataclass
class Scene:
    token: str
    family: str                  # scenario family name
    ego_history: np.ndarray      # (4, 3) poses at -1.5,-1.0,-0.5,0 s in the current rear-axle frame (last = 0,0,0)
    velocity: np.ndarray         # (2,) body frame vx, vy
    acceleration: np.ndarray     # (2,) body frame ax, ay
    command: np.ndarray          # (4,) one-hot left, straight, right, unknown
    expert: np.ndarray           # (8, 3) human future
    camera: Optional[np.ndarray] # (H, W, 3) uint8 stitched L0|F0|R0 (None for bev-only data)
    bev: np.ndarray              # (Hb, Wb) uint8 TransFuser 7 classes, row = forward, col = left(+)
    metric_cache: MetricCache
    sensor_dependent: bool       # expert behaviour depends on something only sensors show
    previous: Optional["Scene"] = None   # the same scene 0.5 s earlier, in its own frame (test split; NAVSIM v2's EC)
    past_camera: Optional[np.ndarray] = None   # (H, W, 3) the camera strip 0.5 s earlier (--data.past_frame)
    past_bev: Optional[np.ndarray] = None      # (Hb, Wb) the BEV 0.5 s earlier, in the ego's frame then


def build_scene(cfg, rng, token, previous=False) -> Scene:
    """One scene of the synthetic world (world.build_scene) in the Scene format; previous: with the scene 0.5 s
    earlier as its own Scene (its ego, in the current frame, is the current metric cache's past_ego_states[-1]).
    cfg.past_frame: with the sensors 0.5 s before each frame (Scene.past_camera, past_bev)."""
    parts = world.build_scene(cfg, rng, token, previous=previous, past_frame=cfg.past_frame)
    if previous:
        parts["previous"] = Scene(**parts["previous"])
    return Scene(**parts)


# ----------------------------------------------------------------------------- anchors: k-means++ over expert futures

def kmeans(X, k, seed=0, iters=60):
    """k-means with k-means++ initialisation (fixed seed); X (n, d) -> centres (k, d)."""
    rng = np.random.default_rng(seed)

    def sq_dist(A, C):                                                      # (a, k) squared distances
        return np.maximum((A ** 2).sum(1)[:, None] - 2 * A @ C.T + (C ** 2).sum(1)[None], 0)

    C = np.empty((k, X.shape[1]))
    C[0] = X[rng.integers(len(X))]
    d2 = ((X - C[0]) ** 2).sum(1)
    for j in range(1, k):
        C[j] = X[rng.choice(len(X), p=d2 / d2.sum())] if d2.sum() > 0 else X[rng.integers(len(X))]
        d2 = np.minimum(d2, ((X - C[j]) ** 2).sum(1))
    for _ in range(iters):
        lab = np.concatenate([sq_dist(X[a:a + 4096], C).argmin(1) for a in range(0, len(X), 4096)])
        cnt = np.bincount(lab, minlength=k)
        new = np.zeros_like(C)
        np.add.at(new, lab, X)
        new = np.where(cnt[:, None] > 0, new / np.maximum(cnt, 1)[:, None], C)   # empty clusters keep their centre
        if np.allclose(new, C):
            break
        C = new
    return C


def fit_anchors(experts, n, heading_scale=1.0, seed=0):
    """(n, 8, 3) anchors; feature = flattened (x, y, heading * heading_scale). A vocabulary larger than a quarter of
    the experts (e.g. 8192) clusters an augmented pool of >= 4n: experts mirrored left/right and scaled in space by
    0.7..1.3 (same shape, other speed)."""
    X = np.asarray(experts, float)
    if n * 4 > len(X):
        mir = X * np.array([1, -1, -1])
        scales = np.linspace(0.7, 1.3, max(3, int(np.ceil(2 * n / len(X)))) | 1)
        X = np.concatenate([B * np.array([f, f, 1.0]) for B in (X, mir) for f in scales])
    F = X.reshape(len(X), 8, 3) * np.array([1, 1, heading_scale])
    C = kmeans(F.reshape(len(F), -1), n, seed)
    return (C.reshape(n, 8, 3) / np.array([1, 1, heading_scale])).astype(np.float32)


# ----------------------------------------------------------------------------- scenes and their anchor targets

def anchor_targets(cache, anchors, ep_mode="pairwise", metric="v1.1", human=None):
    """S*_sim (N, 5): NC, DAC, EP, TTC, C of every anchor, scored like a NAVSIM token (scorer.score). metric="v2":
    NAVSIM v2's sub-scores with the human filter (human: the expert's future; no previous frame, so no EC) in the
    model's five heads (heads_from_v2)."""
    if metric == "v1.1":
        return scorer.score(cache, anchors, ep_mode).subscores().astype(np.float32)
    return heads_from_v2(scorer.score(cache, anchors, ep_mode, version="v2", human=human).subscores())


def heads_from_v2(S):
    """(K, 9) v2 sub-scores (scorer.METRICS_V2) -> (K, 5) targets of the heads NC, DAC, EP, TTC, C, following how
    EPDMS aggregates them: the other multiplicative metrics join DAC (DAC * DDC * TLC, so log S_DAC of Eq. (6) adds
    their logs, as the product does), EP and TTC stay, and the comfort head takes the two weighted 0/1 terms LK and
    HC, which EPDMS weighs equally ((LK + HC) / 2; EPDMS gives them 4 of 14 where Eq. (6) gives C 2 of 12)."""
    nc, dac, ddc, tlc, ep, ttc, lk, hc = (S[:, j] for j in range(8))
    return np.stack([nc, dac * ddc * tlc, ep, ttc, (lk + hc) / 2], -1).astype(np.float32)


def targets_job(job):
    """anchor_targets(*job): the picklable worker function of a pool."""
    return anchor_targets(*job)


def _token(cfg, split, i):
    return hashlib.sha1(f"{cfg.seed}/{split}/{i}".encode()).hexdigest()[:16]


def pool_expert(job):
    """Worker: expert future i of the anchors' pool, (8, 3), from the world without sensors or checks."""
    cfg, i = job
    return world.build_scene(cfg, np.random.default_rng([cfg.seed, ANCHOR_POOL_STREAM, i]), "", expert_only=True)


def anchor_experts(cfg, train_experts, pool=None):
    """The expert futures the anchors are fitted on: the pool (cfg.anchor_pool > 0) or the training experts."""
    if not cfg.anchor_pool:
        return train_experts
    return np.stack(pool_map(pool, pool_expert, [(cfg, i) for i in range(cfg.anchor_pool)], "anchor pool"))


def make_scene(job):
    """Worker: scene i of a split with its PDM-Closed reference and, when anchors are given, its anchor targets
    S*_sim (scored here, where the scorer's per-scene precomputation from the expert check is still warm). Like
    navtest's filtering, a draw whose expert does not score NC = DAC = 1 is replaced by the next sub-seed."""
    cfg, split, i, anchors = job
    for attempt in range(50):
        sc = build_scene(cfg, np.random.default_rng([cfg.seed, SPLITS[split], i, attempt]), _token(cfg, split, i),
                         previous=split == "test")                           # the test split's previous frames
        sc.metric_cache.reference = scorer.pdm_closed(sc.metric_cache)
        r = scorer.score(sc.metric_cache, sc.expert[None])
        if r.no_at_fault_collisions[0] == 1 and r.drivable_area_compliance[0] == 1:
            if sc.previous is not None:                                      # PDM-Closed's plan 0.5 s earlier
                sc.previous.metric_cache.reference = scorer.pdm_closed(sc.previous.metric_cache)
            S = None if anchors is None else anchor_targets(sc.metric_cache, anchors, cfg.ep_mode, cfg.metric,
                                                            sc.expert)
            return sc, attempt, S
    raise RuntimeError(f"scene {split}/{i}: no valid expert in 50 draws")


def init_worker():
    """One cv2 and one BLAS thread per worker process. The scorer's many tiny least-squares fits (scipy savgol_filter
    edges) run ~3-4x slower when OpenBLAS spreads them over threads competing for the same cores. Sets every loaded
    OpenBLAS copy (numpy's, scipy's) through its C API, as threadpoolctl does; Linux only (/proc/self/maps)."""
    cv2.setNumThreads(1)
    try:
        with open("/proc/self/maps") as fh:
            libs = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ln.split()[-1][0] == "/"}
    except OSError:
        return
    for path in sorted(libs):
        lib = ctypes.CDLL(path)
        for name in ("openblas_set_num_threads", "scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_"):
            if hasattr(lib, name):
                getattr(lib, name)(1)


@contextlib.contextmanager
def worker_pool(workers, start="fork"):
    """One process pool for a whole build (None for one worker: everything runs in this process). start="forkserver"
    where this process may already run cv2 threads (real/openscene.py reads camera images): a fork may hang (seen)."""
    n = workers or os.cpu_count() or 1
    if n == 1:
        yield None
        return
    with multiprocessing.get_context(start).Pool(n, initializer=init_worker) as pool:
        yield pool


def pool_map(pool, fn, jobs, desc):
    """fn over jobs, in order, on the pool (or here), with a progress bar."""
    it = pool.imap(fn, jobs, chunksize=4) if pool else map(fn, jobs)
    return list(tqdm(it, total=len(jobs), desc=desc, leave=False))


# ----------------------------------------------------------------------------- the cache's config

def cache_config(cfg: DataConfig) -> dict:
    """The config that identifies a cache (its content does not depend on the number of workers)."""
    return json.loads(json.dumps({k: v for k, v in asdict(cfg).items() if k != "workers"}))


def config_changes(old: dict, new: dict) -> List[str]:
    """The fields (but root: a cache may be moved or copied) where a cache's config `old` and `new` differ, as
    "field old -> new". A field that `old` lacks counts at its default, so a cache written before the field existed
    stays valid at the default."""
    default = cache_config(DataConfig())
    return [f"{k} {old.get(k, default.get(k))} -> {new.get(k)}" for k in sorted(set(old) | set(new))
            if k != "root" and old.get(k, default.get(k)) != new.get(k, default.get(k))]


def check_cache(root, cfg: DataConfig) -> Path:
    """A reader's check: root holds one of our caches, built with this data config (the root itself may differ: a
    cache may be moved or copied). Returns the root; CacheError naming the differing fields otherwise."""
    meta = read_meta(root)
    diff = config_changes(meta.get("config") or {}, cache_config(cfg))
    if diff:
        raise CacheError(f"{root} was built with another data config ({'; '.join(diff[:4])}); nothing was changed: "
                         "pass the --data.* flags it was built with, or another --data.root")
    return Path(root)


# ----------------------------------------------------------------------------- building the synthetic cache

def build_cache(cfg: DataConfig, n_anchors: Optional[int] = 256, targets: bool = True) -> Path:
    """Make sure cfg.root holds the synthetic cache of this config with anchors_<n_anchors>.npy and, if `targets`,
    S*_sim of those anchors for every split; returns the root. A complete cache of the same config is kept (only
    missing anchors / targets are added to it); one of another config is rebuilt beside it and swapped in.
    Train scenes first (the anchors are fitted on their experts), then train S*_sim, then val and test scenes with
    their S*_sim in the same worker call, all on one pool."""
    root = Path(cfg.root)
    if is_cache(root):
        meta = json.loads((root / "meta.json").read_text())
        if meta.get("source") is not None:                                 # converted from logs: never replaced here
            kind = (meta["source"] or {}).get("kind", "real") if isinstance(meta["source"], dict) else "real"
            use = "pass --source navsim to train on it" if kind == "navsim" else \
                "`python evaluate.py --source real` reads it"
            raise CacheError(f"{root} holds a {kind} cache converted from logs, not a synthetic one; nothing was "
                             f"changed: {use}, or choose another --data.root")
        diff = config_changes(meta.get("config") or {}, cache_config(cfg))
        if meta.get("format") == FORMAT_VERSION and not diff and meta.get("source") is None:
            add_missing(root, n_anchors, targets, cfg.workers)
            return root
        print(f"{root}: config or format changed ({'; '.join(diff[:3]) or 'format'}), regenerating (the old cache "
              "stays until the new one is complete)")
    sizes = {"train": cfg.n_train, "val": cfg.n_val, "test": cfg.n_test}
    t0, times, redraws = time.time(), {}, {}
    sizes_n = sorted(set(cfg.anchor_sizes) | ({n_anchors} if n_anchors else set()))
    with CacheWriter(root, cache_config(cfg), cfg.shard_size) as w, worker_pool(cfg.workers) as pool:
        t = time.time()
        res = pool_map(pool, make_scene, [(cfg, "train", i, None) for i in range(cfg.n_train)], "scenes train")
        train = [s for s, _, _ in res]
        redraws["train"] = int(sum(a for _, a, _ in res))
        times["scenes_train"], t = round(time.time() - t, 1), time.time()
        experts = anchor_experts(cfg, np.stack([s.expert for s in train]), pool)
        w.save_experts(experts)
        anchors = {n: fit_anchors(experts, n, cfg.heading_scale, cfg.seed) for n in sizes_n}
        for n, A in anchors.items():
            w.save_anchors(n, A)
        A = anchors[n_anchors] if targets and n_anchors else None
        times["anchors"], t = round(time.time() - t, 1), time.time()
        S = {}
        if A is not None:
            S = {n_anchors: pool_map(pool, targets_job, [(s.metric_cache, A, cfg.ep_mode, cfg.metric, s.expert)
                                                         for s in train], f"S_star train N={n_anchors}")}
        w.add("train", train, S)
        times["S_star_train"] = round(time.time() - t, 1)
        for split in ("val", "test"):
            t = time.time()
            res = pool_map(pool, make_scene, [(cfg, split, i, A) for i in range(sizes[split])],
                           f"scenes + S_star {split}" if A is not None else f"scenes {split}")
            w.add(split, [s for s, _, _ in res], {n_anchors: [S for _, _, S in res]} if A is not None else None)
            redraws[split], times[f"scenes_S_star_{split}"] = int(sum(a for _, a, _ in res)), round(time.time() - t, 1)
        times["total"] = round(time.time() - t0, 1)
        return w.close(counts=sizes, redraws=redraws, time_s=times, workers=cfg.workers or os.cpu_count())


def add_missing(root, n_anchors, targets, workers):
    """Into a complete cache: anchors_<n_anchors>.npy if missing (fitted on the train experts), and S*_sim of them
    for every split that lacks it. Targets are never added for anchors that are not the cache's own."""
    root, meta = Path(root), read_meta(root)
    if not n_anchors:
        return
    cfg = meta["config"]
    a = root / f"anchors_{n_anchors}.npy"
    have = [sp for sp in SPLITS if (root / sp / f"S_star_{n_anchors}.npz").exists()]
    dense = sorted(root.glob(f"dense_targets_{n_anchors}_*.npz"))             # pretrain.py --variant dense's targets
    if not a.exists():
        if have or dense:
            held = f"{have[0]}/S_star_{n_anchors}.npz" if have else dense[0].name
            raise CacheError(f"{root}: {held} exists but anchors_{n_anchors}.npy is missing (its targets belong to "
                             "anchors that are gone); delete the folder and rebuild it")
        if not (root / "anchor_experts.npy").is_file():                       # a cache built before it was kept
            raise CacheError(f"{root}/anchor_experts.npy is missing, so anchors of N = {n_anchors} cannot be fitted "
                             "like the others; delete the folder and rebuild it with `python data.py`")
        experts = np.load(root / "anchor_experts.npy")
        tmp = f"{a}.{os.getpid()}.tmp.npy"
        np.save(tmp, fit_anchors(experts, n_anchors, cfg["heading_scale"], cfg["seed"]))
        os.replace(tmp, a)
    if not targets:
        return
    A = load_anchors(root, n_anchors)
    with worker_pool(workers) as pool:
        for split in SPLITS:
            if split in have:
                continue
            jobs = [(s.metric_cache, A, cfg["ep_mode"], cfg.get("metric", "v1.1"), s.expert)
                    for s in load_scenes(root, split)]
            print(f"{root}/{split}: computing anchor targets for N={n_anchors} (once)")
            write_targets(root, split, n_anchors, np.stack(pool_map(pool, targets_job, jobs,
                                                                    f"S_star {split} N={n_anchors}")), cfg)


# ----------------------------------------------------------------------------- readers (they never write)

def load_anchors(root, n_anchors=256) -> np.ndarray:
    """(N, 8, 3) anchors saved with the data."""
    p = Path(root) / f"anchors_{n_anchors}.npy"
    if not p.is_file():
        raise CacheError(f"{p} is missing: anchors of N = {n_anchors} were never fitted for this cache; "
                         f"`python pretrain.py --data.root {root} --model.n_anchors {n_anchors}` fits them")
    try:
        A = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise CacheError(f"{p}: corrupt or truncated anchor file ({e}); delete the folder and rebuild it") from None
    if A.shape != (n_anchors, 8, 3):
        raise CacheError(f"{p}: expected shape ({n_anchors}, 8, 3), got {A.shape}")
    return A


def _shards(root, split, files=False):
    if split not in SPLITS:
        raise ValueError(f"split must be one of {tuple(SPLITS)}, got {split!r}")
    meta = read_meta(root)
    paths = sorted((Path(root) / split).glob("shard_*.npz"))
    if not paths:
        raise CacheError(f"{Path(root) / split}: no shards; rebuild it with `python data.py`")
    shards = [read_npz(f, meta) for f in paths]
    want, have = (meta.get("counts") or {}).get(split), sum(len(z["bev"]) for z in shards)
    if want is not None and have != want:                              # e.g. a shard file deleted
        raise CacheError(f"{Path(root) / split}: {have} scenes in {len(paths)} shards, but meta.json counts {want} (a "
                         f"shard missing?); delete the folder {root} and rebuild it with `python data.py`")
    return (meta, paths, shards) if files else (meta, shards)


def load_scenes(root, split) -> List[Scene]:
    """Full Scene objects (metric caches included) of a split, in order."""
    out = []
    for f, z in zip(*_shards(root, split, files=True)[1:]):
        try:
            light = pickle.loads(z["scenes"].tobytes())
        except Exception as e:  # noqa: BLE001 (a damaged pickle raises almost anything)
            raise CacheError(f"{f}: corrupt scene records ({type(e).__name__}); delete the folder {root} and rebuild "
                             "it with `python data.py`") from None
        def images(pre, j):                                                  # the arrays of one frame
            get = {k: z[pre + k][j] if pre + k in z else None for k in ("camera", "past_camera", "past_bev")}
            return dict(get, bev=z[pre + "bev"][j])
        for j, d in enumerate(light):
            prev = d.get("previous")
            if prev is not None:
                prev = Scene(**{**prev, **images("prev_", j)})
            out.append(Scene(**{**d, **images("", j), "previous": prev}))
    return out


def load_targets(root, split, n_anchors=256) -> np.ndarray:
    """S*_sim (n, N, 5) of a split."""
    root, meta = Path(root), read_meta(root)
    p = root / split / f"S_star_{n_anchors}.npz"
    if not p.is_file():
        raise CacheError(f"{p} is missing: no anchor targets for N = {n_anchors}; `python pretrain.py --data.root "
                         f"{root} --model.n_anchors {n_anchors}` computes them")
    return read_npz(p, meta)["S_star"]


class SceneDataset(torch.utils.data.Dataset):
    """Tensors of one split for the model: camera (3, H, W) in [0, 1] (if the cache has cameras), bev (Hb, Wb) int64,
    status (8,) = command, velocity, acceleration, expert (8, 3), index; S_star (N, 5) when n_anchors is given;
    past_camera, past_bev (the frame 0.5 s earlier) when the cache has them (--data.past_frame).
    previous=True: the same scenes 0.5 s earlier (camera, bev, status, expert of the previous frame; the test split
    of a synthetic cache), so a planner can plan there too (NAVSIM v2's extended comfort)."""

    def __init__(self, root, split, n_anchors: Optional[int] = None, previous: bool = False):
        meta, shards = _shards(root, split)
        if previous and "prev_bev" not in shards[0]:
            raise CacheError(f"{root}/{split}: no scenes 0.5 s earlier in this cache (only the test split of a "
                             "synthetic cache has them)")
        pre = "prev_" if previous else ""

        def cat(k):
            return np.concatenate([z[k] for z in shards]) if k in shards[0] else None
        self.camera, self.bev, self.status = cat(pre + "camera"), cat(pre + "bev"), cat(pre + "status")
        self.past_camera, self.past_bev = cat(pre + "past_camera"), cat(pre + "past_bev")
        self.expert = cat(pre + "expert")
        self.family = cat("family")
        self.S_star = load_targets(root, split, n_anchors) if n_anchors else None
        if self.S_star is not None and self.S_star.shape != (len(self.bev), n_anchors, 5):
            raise CacheError(f"{root}/{split}: targets of shape {self.S_star.shape} for {len(self.bev)} scenes x "
                             f"{n_anchors} anchors; delete the folder and rebuild it with `python data.py`")

    def __len__(self):
        return len(self.bev)

    def __getitem__(self, i):
        out = {"bev": torch.from_numpy(self.bev[i].astype(np.int64)), "status": torch.from_numpy(self.status[i]),
               "expert": torch.from_numpy(self.expert[i]), "index": torch.tensor(i, dtype=torch.int64)}
        if self.S_star is not None:
            out["S_star"] = torch.from_numpy(self.S_star[i])
        if self.camera is not None:
            out["camera"] = torch.from_numpy(self.camera[i]).permute(2, 0, 1).float() / 255.0
        if self.past_bev is not None:
            out["past_bev"] = torch.from_numpy(self.past_bev[i].astype(np.int64))
        if self.past_camera is not None:
            out["past_camera"] = torch.from_numpy(self.past_camera[i]).permute(2, 0, 1).float() / 255.0
        return out


# ----------------------------------------------------------------------------- figures and statistics

BEV_RGB = np.array([(40, 40, 40), (120, 120, 120), (200, 180, 140), (255, 255, 255), (255, 140, 0), (60, 120, 255),
                    (230, 40, 200)], np.uint8)


def show(scenes, out, res):
    """Camera strip, BEV map (forward up, left on the left) and the expert's future per scene."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out.mkdir(parents=True, exist_ok=True)
    for sc in scenes:
        fig, ax = plt.subplots(1, 2, figsize=(13, 3.6), gridspec_kw=dict(width_ratios=[2.4, 1]))
        if sc.camera is not None:
            ax[0].imshow(sc.camera)
            W = sc.camera.shape[1]
            ws = (W - int(round(W * 1920 / 4096))) // 2                     # the side cameras' share of the strip
            for x in (ws, W - ws):
                ax[0].axvline(x - 0.5, color="k", lw=0.6)
        ax[0].set_title(f"{sc.token}  {sc.family}   L0 | F0 | R0")
        ax[0].axis("off")
        Hb, Wb = sc.bev.shape
        extent = (Wb / 2 * res, -Wb / 2 * res, -res / 2, (Hb - 0.5) * res)
        ax[1].imshow(BEV_RGB[sc.bev[:, ::-1]], origin="lower", extent=extent)
        ax[1].plot(sc.expert[:, 1], sc.expert[:, 0], "o-", color="lime", ms=3)
        ax[1].plot(sc.metric_cache.centerline[:, 1], sc.metric_cache.centerline[:, 0], "--", color="yellow", lw=0.8)
        ax[1].set_xlim(Wb / 2 * res, -Wb / 2 * res)
        ax[1].set_ylim(-res / 2, (Hb - 0.5) * res)
        cmd = ["left", "straight", "right", "unknown"][int(np.argmax(sc.command))]
        ax[1].set_title(f"v={sc.velocity[0]:.1f} m/s  cmd={cmd}  sensor-dep={sc.sensor_dependent}", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / f"{sc.token}.png", dpi=90)
        plt.close(fig)


def pdms_table(scenes):
    """Mean NC, DAC, EP, TTC, C, PDMS (%) of Human, PDM-Closed and Constant Velocity over the scenes."""
    rows = []
    for s in scenes:
        cv = np.stack([np.arange(1, 9) * 0.5 * np.hypot(*s.velocity), np.zeros(8), np.zeros(8)], 1)  # NAVSIM CV agent
        r = scorer.score(s.metric_cache, np.stack([s.expert, s.metric_cache.reference, cv]))
        rows.append(np.c_[r.subscores(), r.score])
    return 100 * np.nanmean(np.array(rows), 0)                                   # (3, 6)


def stats(root):
    meta, scenes = read_meta(root), load_scenes(root, "test")
    n = len(scenes)
    print(f"test split: {n} scenes (all splits: {meta['counts']}); generation + scoring took "
          f"{meta['time_s']['total']:.0f} s on {meta['workers']} workers; expert redraws {meta.get('redraws')}")
    fam = {f: sum(s.family == f for s in scenes) for f in FAMILIES}
    print("\n| family | scenes | share |\n|---|---|---|")
    for f, c in fam.items():
        print(f"| {f} | {c} | {100 * c / n:.1f}% |")
    cmd = 100 * np.mean([s.command for s in scenes], 0)
    print(f"\ncommands: left {cmd[0]:.1f}%, straight {cmd[1]:.1f}%, right {cmd[2]:.1f}%, unknown {cmd[3]:.1f}%; "
          f"sensor-dependent scenes {100 * np.mean([s.sensor_dependent for s in scenes]):.1f}%\n")
    print("| agent | " + " | ".join(scorer.METRICS) + " | PDMS |\n|---|---|---|---|---|---|---|")
    for name, r in zip(("Human (expert)", "PDM-Closed", "Constant Velocity"), pdms_table(scenes)):
        print(f"| {name} | " + " | ".join(f"{x:.1f}" for x in r) + " |")
    fitted = "the training experts" if not meta["config"].get("anchor_pool") else \
        f"{meta['config']['anchor_pool']} pool experts"
    print(f"\nanchor coverage, mean min-ADE (m) of the expert futures to the nearest anchor (k-means on {fitted}):\n"
          "\n| N | test | train |\n|---|---|---|")
    train = np.stack([s.expert for s in load_scenes(root, "train")])
    for n in sorted(int(p.stem.split("_")[1]) for p in Path(root).glob("anchors_*.npy")):
        A = load_anchors(root, n)
        print(f"| {n} | {min_ade(A, np.stack([s.expert for s in scenes])):.3f} | {min_ade(A, train):.3f} |")


def min_ade(anchors, experts):
    """Mean over the experts (n, 8, 3) of the xy distance, averaged over the 8 poses, to the nearest anchor (N, 8, 3)."""
    d = np.linalg.norm(experts[:, None, :, :2] - anchors[None, :, :, :2], axis=-1).mean(-1)   # (n, N)
    return float(d.min(1).mean())


# ----------------------------------------------------------------------------- main

@dataclass
class Config:
    data: DataConfig = nested(DataConfig)
    n_anchors: int = arg(256, "N whose anchor targets S*_sim are computed with the data (model.n_anchors of the run "
                              "that will read them; paper 256)", lo=1)
    stats: bool = arg(False, "only read the cache: print the test-split statistics and PDMS table")
    show: int = arg(0, "only read the cache: write PNGs of this many test scenes into <root>/show", lo=0)


def main(argv=None):
    cfg = parse_config(Config, argv, __doc__)
    t = time.time()
    try:  # --stats / --show only read: a cache built with another config is an error, never rebuilt
        if cfg.stats or cfg.show:
            root = check_cache(cfg.data.root, cfg.data)
        else:
            root = build_cache(cfg.data, cfg.n_anchors)
            meta = read_meta(root)
            print(f"{root}: {meta['counts']} scenes, anchors {list(cfg.data.anchor_sizes)}, S_star N={cfg.n_anchors} "
                  f"({time.time() - t:.1f} s now; generation took {meta['time_s']})")
        if cfg.stats:
            stats(root)
        if cfg.show:
            show(load_scenes(root, "test")[: cfg.show], root / "show", cfg.data.bev_res)
            print(f"wrote {cfg.show} PNGs to {root / 'show'}")
    except CacheError as e:
        raise SystemExit(str(e)) from None


if __name__ == "__main__":
    main()
