"""NAVSIM-shaped scenes: the scene format, k-means anchors, anchor targets and the sharded dataset cache.

    python data.py                 # build ./data/synthetic if missing or its config changed, print the time
    python data.py --stats         # test split: families, commands, PDMS of Human / PDM-Closed / Constant Velocity
    python data.py --show 8        # PNGs (camera strip, BEV map, expert) of 8 test scenes into data/synthetic/show

Every scene follows NAVSIM conventions (navsim_pdm_v1.md §2): the local frame sits at the current rear axle, x
forward, y left, heading CCW in radians; 4 history poses (-1.5..0 s) and 8 future poses (0.5..4.0 s) at 2 Hz.
The scenes come from world.py (a lane graph with ten scenario families, IDM agents, a privileged expert, cameras
and BEV); this file samples them into train/val/test, fits the anchors, scores them (scorer.py) and caches it all.
"""
import argparse, contextlib, ctypes, hashlib, json, multiprocessing, os, pickle, shutil, time, zipfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import List, Optional

import cv2
import numpy as np
import torch
from tqdm import tqdm

import scorer
import world
from scorer import MetricCache
# the world's names, kept reachable as data.X for code written against the earlier single-file data.py
from world import FAMILIES

FORMAT_VERSION = 2
SPLITS = {"train": 1, "val": 2, "test": 3}               # disjoint seed streams
BEV_CLASSES = ("background", "road", "walkways", "centerline", "static_objects", "vehicles", "pedestrians")


def arg(default, help):
    """A dataclass field with a one-line help string (the same helper as model.arg; data.py does not import model)."""
    return field(default=default, metadata={"help": help})


@dataclass
class DataConfig:
    root: str = arg("data/synthetic", "cache folder")
    n_train: int = arg(1200, "training scenes (sized for the 3-min build on 2 cores; navtrain: 103k)")
    n_val: int = arg(100, "validation scenes")
    n_test: int = arg(400, "test scenes (NAVSIM navtest has 12k)")
    seed: int = arg(0, "master seed; splits use disjoint seed streams")
    image_hw: tuple = arg((64, 256), "stitched L0|F0|R0 strip (NAVSIM/TransFuser: 256 x 1024)")
    bev_hw: tuple = arg((64, 128), "BEV rows (forward) x cols (left); TransFuser: 128 x 256")
    bev_res: float = arg(0.5, "m per BEV pixel (TransFuser: 0.25)")
    n_anchors: int = arg(256, "anchors whose targets S_star are computed eagerly (paper: 256)")
    anchor_sizes: tuple = arg((128, 256, 512), "anchor vocabularies saved with the data (8192 on demand)")
    heading_scale: float = arg(1.0, "k-means feature = (x, y, heading * scale); 1.0 = raw radians, as WoTE")
    ep_mode: str = arg("pairwise", "EP of each anchor normalised by PDM-Closed, as NAVSIM scores a token")
    shard_size: int = arg(256, "scenes per shard file")
    workers: int = arg(0, "processes (0 = all cores); does not change the data")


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


def build_scene(cfg, rng, token) -> Scene:
    """One scene of the synthetic world (world.build_scene) in the Scene format."""
    return Scene(**world.build_scene(cfg, rng, token))


# ----------------------------------------------------------------------------------------------------------------
# Anchors: k-means++ over the training experts' (8, 3) futures
def kmeans(X, k, seed=0, iters=60):
    """k-means with k-means++ initialisation (fixed seed); X (n, d) -> centres (k, d)."""
    rng = np.random.default_rng(seed)
    sq = lambda A, C: np.maximum((A ** 2).sum(1)[:, None] - 2 * A @ C.T + (C ** 2).sum(1)[None], 0)
    C = np.empty((k, X.shape[1])); C[0] = X[rng.integers(len(X))]
    d2 = ((X - C[0]) ** 2).sum(1)
    for j in range(1, k):
        C[j] = X[rng.choice(len(X), p=d2 / d2.sum())] if d2.sum() > 0 else X[rng.integers(len(X))]
        d2 = np.minimum(d2, ((X - C[j]) ** 2).sum(1))
    for _ in range(iters):
        lab = np.concatenate([sq(X[a:a + 4096], C).argmin(1) for a in range(0, len(X), 4096)])
        cnt = np.bincount(lab, minlength=k)
        new = np.zeros_like(C); np.add.at(new, lab, X)
        new = np.where(cnt[:, None] > 0, new / np.maximum(cnt, 1)[:, None], C)    # empty clusters keep their centre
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


# ----------------------------------------------------------------------------------------------------------------
# Dataset cache: sharded npz files with a format version and the generating config
class CacheError(RuntimeError):
    pass


def _cfg(cfg):
    return json.loads(json.dumps({k: v for k, v in asdict(cfg).items() if k != "workers"}))


def _read(path, root_meta=None):
    """All arrays of an npz file; a corrupt, truncated or foreign file raises CacheError naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
        meta = json.loads(str(out.pop("meta")))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise CacheError(f"{path}: corrupt or truncated cache file ({type(e).__name__}: {e}); delete the folder "
                         f"{Path(path).parent.parent} and rebuild it with `python data.py`") from None
    if meta.get("format") != FORMAT_VERSION or (root_meta is not None and meta.get("config") != root_meta["config"]):
        raise CacheError(f"{path}: written by another format/config than {Path(path).parent.parent}/meta.json; regenerate")
    if len({len(v) for k, v in out.items() if k != "scenes"}) > 1:                # one row per scene in every array
        raise CacheError(f"{path}: arrays of different lengths (damaged file); delete the folder "
                         f"{Path(path).parent.parent} and rebuild it with `python data.py`")
    return out


def _write(path, meta, **arrays):
    tmp = Path(str(path) + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)


def _token(cfg, split, i):
    return hashlib.sha1(f"{cfg.seed}/{split}/{i}".encode()).hexdigest()[:16]


def make_scene(job):
    """Worker: scene i of a split with its PDM-Closed reference and, when anchors are given, its anchor targets
    S*_sim (scored here, where the scorer's per-scene precomputation from the expert check is still warm). Like
    navtest's filtering, a draw whose expert does not score NC = DAC = 1 is replaced by the next sub-seed."""
    cfg, split, i, anchors = job
    for attempt in range(50):
        sc = build_scene(cfg, np.random.default_rng([cfg.seed, SPLITS[split], i, attempt]), _token(cfg, split, i))
        sc.metric_cache.reference = scorer.pdm_closed(sc.metric_cache)
        r = scorer.score(sc.metric_cache, sc.expert[None])
        if r.no_at_fault_collisions[0] == 1 and r.drivable_area_compliance[0] == 1:
            return sc, attempt, None if anchors is None else anchor_targets(sc.metric_cache, anchors, cfg.ep_mode)
    raise RuntimeError(f"scene {split}/{i}: no valid expert in 50 draws")


def anchor_targets(cache, anchors, ep_mode="pairwise"):
    """S*_sim (N, 5): NC, DAC, EP, TTC, C of every anchor, scored like a NAVSIM token (scorer.score)."""
    r = scorer.score(cache, anchors, ep_mode)
    return np.stack([r.no_at_fault_collisions, r.drivable_area_compliance, r.ego_progress,
                     r.time_to_collision_within_bound, r.comfort], 1).astype(np.float32)


def _anchor_job(job):
    return anchor_targets(*job)


def init_worker():
    """One cv2 and one BLAS thread per worker process. The scorer's many tiny least-squares fits (scipy savgol_filter
    edges) run ~3-4x slower when OpenBLAS spreads them over threads competing for the same cores. Sets every loaded
    OpenBLAS copy (numpy's, scipy's) through its C API, as threadpoolctl does; Linux only (/proc/self/maps)."""
    cv2.setNumThreads(1)
    try:
        libs = {ln.split()[-1] for ln in open("/proc/self/maps") if "openblas" in ln.lower() and ln.split()[-1][0] == "/"}
    except OSError:
        return
    for path in sorted(libs):
        lib = ctypes.CDLL(path)
        for name in ("openblas_set_num_threads", "scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_"):
            if hasattr(lib, name):
                getattr(lib, name)(1)


@contextlib.contextmanager
def _workers(cfg):
    """One process pool for a whole build (None for one worker: everything runs in this process)."""
    n = cfg.workers or os.cpu_count() or 1
    if n == 1:
        yield None
        return
    with multiprocessing.Pool(n, initializer=init_worker) as pool:
        yield pool


def _map(pool, fn, jobs, desc):
    it = pool.imap(fn, jobs, chunksize=4) if pool else map(fn, jobs)
    return list(tqdm(it, total=len(jobs), desc=desc, leave=False))


def _write_scenes(cfg, root, split, scenes):
    (root / split).mkdir(exist_ok=True)
    for f in (root / split).glob("*.npz"):
        f.unlink()
    for j, a in enumerate(range(0, len(scenes), cfg.shard_size)):
        part = scenes[a:a + cfg.shard_size]
        arrays = dict(bev=np.stack([s.bev for s in part]), expert=np.stack([s.expert for s in part]).astype(np.float32),
                      status=np.stack([np.r_[s.command, s.velocity, s.acceleration] for s in part]).astype(np.float32),
                      family=np.array([s.family for s in part]), sensor_dependent=np.array([s.sensor_dependent for s in part]))
        if part[0].camera is not None:
            arrays["camera"] = np.stack([s.camera for s in part])
        light = [{**s.__dict__, "camera": None, "bev": None} for s in part]      # plain dicts: no __main__ classes
        arrays["scenes"] = np.frombuffer(pickle.dumps(light, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
        _write(root / split / f"shard_{j:03d}.npz", dict(format=FORMAT_VERSION, config=_cfg(cfg)), **arrays)


def _write_targets(cfg, root, split, S, n):
    _write(root / split / f"S_star_{n}.npz", dict(format=FORMAT_VERSION, config=_cfg(cfg), n_anchors=n), S_star=np.stack(S))


def build_cache(cfg: DataConfig, rebuild=True) -> Path:
    """Generate the splits into cfg.root unless a complete cache with the same config exists; returns the root.
    rebuild=False: a cache built with another config is an error (CacheError) instead, and nothing is written.
    Train scenes first (the anchors are fitted on their experts), then train S_star, then val and test scenes with
    their S_star in the same worker call, all on one pool."""
    root = Path(cfg.root)
    if (root / "meta.json").exists():
        meta = read_meta(root)
        old, new = meta.get("config") or {}, _cfg(cfg)
        diff = [f"{k} {old.get(k)} -> {new.get(k)}" for k in sorted(set(old) | set(new))
                if k != "root" and old.get(k) != new.get(k)]                  # a cache may be moved or copied
        if meta.get("format") == FORMAT_VERSION and not diff:
            return root
        if not rebuild:
            raise CacheError(f"{root} was built with another config ({'; '.join(diff[:4]) or 'format'}); nothing "
                             "was changed: pass the flags it was built with, another --root, or delete the folder")
        print(f"{root}: config or format changed, regenerating (the old cache stays until the new one is complete)")
    elif root.is_dir() and any(root.iterdir()):  # the swap below replaces root: never a folder that is not a cache
        raise CacheError(f"{root} is not empty and holds no dataset cache (no meta.json); nothing was changed: "
                         "choose another --data.root or empty it")
    final, root = root, root.with_name(root.name + ".building")               # built aside, swapped in at the end,
    shutil.rmtree(root, ignore_errors=True)                                   # so a failing build deletes nothing
    root.mkdir(parents=True)
    t0, times, redraws = time.time(), {}, {}
    sizes = {"train": cfg.n_train, "val": cfg.n_val, "test": cfg.n_test}
    with _workers(cfg) as pool:
        t = time.time()
        res = _map(pool, make_scene, [(cfg, "train", i, None) for i in range(cfg.n_train)], "scenes train")
        train, redraws["train"] = [s for s, _, _ in res], int(sum(a for _, a, _ in res))
        _write_scenes(cfg, root, "train", train)
        times["scenes_train"], t = round(time.time() - t, 1), time.time()
        experts = np.stack([s.expert for s in train])
        for n in sorted(set(cfg.anchor_sizes) | {cfg.n_anchors}):
            np.save(root / f"anchors_{n}.npy", fit_anchors(experts, n, cfg.heading_scale, cfg.seed))
        A = np.load(root / f"anchors_{cfg.n_anchors}.npy")
        times["anchors"], t = round(time.time() - t, 1), time.time()
        S = _map(pool, _anchor_job, [(s.metric_cache, A, cfg.ep_mode) for s in train], f"S_star train N={cfg.n_anchors}")
        _write_targets(cfg, root, "train", S, cfg.n_anchors)
        times["S_star_train"] = round(time.time() - t, 1)
        for split in ("val", "test"):
            t = time.time()
            res = _map(pool, make_scene, [(cfg, split, i, A) for i in range(sizes[split])], f"scenes + S_star {split}")
            _write_scenes(cfg, root, split, [s for s, _, _ in res])
            _write_targets(cfg, root, split, [S for _, _, S in res], cfg.n_anchors)
            redraws[split], times[f"scenes_S_star_{split}"] = int(sum(a for _, a, _ in res)), round(time.time() - t, 1)
    times["total"] = round(time.time() - t0, 1)
    meta = dict(format=FORMAT_VERSION, config=_cfg(cfg), counts=sizes, redraws=redraws, time_s=times,
                workers=cfg.workers or os.cpu_count())
    (root / "meta.json").write_text(json.dumps(meta, indent=1))
    if final.exists():
        old = final.with_name(final.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
        root.rename(final)
        shutil.rmtree(old)
    else:
        final.parent.mkdir(parents=True, exist_ok=True)
        root.rename(final)
    return final


def read_meta(root):
    """meta.json of a cache (format, config, counts); a missing or damaged one raises CacheError."""
    p = Path(root) / "meta.json"
    if not p.exists():
        raise CacheError(f"{root}: missing or empty data folder (no meta.json); build it with `python data.py --root "
                         f"{root}` (or `python pretrain.py`)")
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise CacheError(f"{p}: corrupt ({e}); delete the folder {root} and rebuild it with `python data.py`") from None


def load_anchors(root, n_anchors=256) -> np.ndarray:
    """(N, 8, 3) anchors saved with the data; other sizes (e.g. 8192) are fitted on first use and saved."""
    p = Path(root) / f"anchors_{n_anchors}.npy"
    if not p.exists():
        meta = read_meta(root)
        experts = np.concatenate([_read(f, meta)["expert"] for f in sorted((Path(root) / "train").glob("shard_*.npz"))])
        np.save(p, fit_anchors(experts, n_anchors, meta["config"]["heading_scale"], meta["config"]["seed"]))
    try:
        A = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise CacheError(f"{p}: corrupt or truncated anchor file ({e}); delete it to refit") from e
    if A.shape != (n_anchors, 8, 3):
        raise CacheError(f"{p}: expected shape ({n_anchors}, 8, 3), got {A.shape}")
    return A


def _shards(root, split, files=False):
    if split not in SPLITS:
        raise ValueError(f"split must be one of {tuple(SPLITS)}, got {split!r}")
    meta = read_meta(root)
    paths = sorted((Path(root) / split).glob("shard_*.npz"))
    if not paths:
        raise CacheError(f"{Path(root) / split}: no shards; regenerate with `python data.py`")
    return (meta, paths, [_read(f, meta) for f in paths]) if files else (meta, [_read(f, meta) for f in paths])


def load_scenes(root, split) -> List[Scene]:
    """Full Scene objects (metric caches included) of a split, in order."""
    out = []
    for f, z in zip(*_shards(root, split, files=True)[1:]):
        try:
            light = pickle.loads(z["scenes"].tobytes())
        except Exception as e:  # noqa: BLE001 (a damaged pickle raises almost anything)
            raise CacheError(f"{f}: corrupt scene records ({type(e).__name__}); delete the folder {root} and rebuild "
                             "it with `python data.py`") from None
        for j, d in enumerate(light):
            out.append(Scene(**{**d, "camera": z["camera"][j] if "camera" in z else None, "bev": z["bev"][j]}))
    return out


def load_targets(root, split, n_anchors=256) -> np.ndarray:
    """S_star (n, N, 5) of a split; computed (scorer over every anchor of every scene) and saved on first use."""
    root, meta = Path(root), read_meta(root)
    p = root / split / f"S_star_{n_anchors}.npz"
    if not p.exists():
        cfg = DataConfig(**{**meta["config"], "image_hw": tuple(meta["config"]["image_hw"] or ()) or None})
        print(f"{p}: computing anchor targets for N={n_anchors} (once)")
        A, jobs = load_anchors(root, n_anchors), [s.metric_cache for s in load_scenes(root, split)]
        with _workers(cfg) as pool:
            S = _map(pool, _anchor_job, [(c, A, cfg.ep_mode) for c in jobs], f"S_star {split} N={n_anchors}")
        _write_targets(cfg, root, split, S, n_anchors)
        return np.stack(S)
    return _read(p, meta)["S_star"]


class SceneDataset(torch.utils.data.Dataset):
    """Batched tensors of one split for the model (see CONTRACTS.md)."""

    def __init__(self, root, split, n_anchors=256):
        meta, shards = _shards(root, split)
        cat = lambda k: np.concatenate([z[k] for z in shards]) if k in shards[0] else None
        self.camera, self.bev, self.status, self.expert = cat("camera"), cat("bev"), cat("status"), cat("expert")
        self.family = cat("family")
        self.S_star = load_targets(root, split, n_anchors)
        if self.S_star.shape != (len(self.bev), n_anchors, 5):
            raise CacheError(f"{root}/{split}: targets of shape {self.S_star.shape} for {len(self.bev)} scenes x "
                             f"{n_anchors} anchors; delete the folder and rebuild it with `python data.py`")

    def __len__(self):
        return len(self.bev)

    def __getitem__(self, i):
        out = {"bev": torch.from_numpy(self.bev[i].astype(np.int64)), "status": torch.from_numpy(self.status[i]),
               "expert": torch.from_numpy(self.expert[i]), "S_star": torch.from_numpy(self.S_star[i]),
               "index": torch.tensor(i, dtype=torch.int64)}
        if self.camera is not None:
            out["camera"] = torch.from_numpy(self.camera[i]).permute(2, 0, 1).float() / 255.0
        return out


# ----------------------------------------------------------------------------------------------------------------
# Figures for a person to look at
BEV_RGB = np.array([(40, 40, 40), (120, 120, 120), (200, 180, 140), (255, 255, 255), (255, 140, 0), (60, 120, 255), (230, 40, 200)], np.uint8)


def show(scenes, out, res):
    """Camera strip, BEV map (forward up, left on the left) and the expert's future per scene."""
    import matplotlib; matplotlib.use("Agg"); import matplotlib.pyplot as plt
    out.mkdir(parents=True, exist_ok=True)
    for sc in scenes:
        fig, ax = plt.subplots(1, 2, figsize=(13, 3.6), gridspec_kw=dict(width_ratios=[2.4, 1]))
        if sc.camera is not None:
            ax[0].imshow(sc.camera); W = sc.camera.shape[1]; ws = (W - int(round(W * 1920 / 4096))) // 2
            for x in (ws, W - ws):
                ax[0].axvline(x - 0.5, color="k", lw=0.6)
        ax[0].set_title(f"{sc.token}  {sc.family}   L0 | F0 | R0"); ax[0].axis("off")
        Hb, Wb = sc.bev.shape
        ax[1].imshow(BEV_RGB[sc.bev[:, ::-1]], origin="lower", extent=(Wb / 2 * res, -Wb / 2 * res, -res / 2, (Hb - 0.5) * res))
        ax[1].plot(sc.expert[:, 1], sc.expert[:, 0], "o-", color="lime", ms=3)
        ax[1].plot(sc.metric_cache.centerline[:, 1], sc.metric_cache.centerline[:, 0], "--", color="yellow", lw=0.8)
        ax[1].set_xlim(Wb / 2 * res, -Wb / 2 * res); ax[1].set_ylim(-res / 2, (Hb - 0.5) * res)
        cmd = ["left", "straight", "right", "unknown"][int(np.argmax(sc.command))]
        ax[1].set_title(f"v={sc.velocity[0]:.1f} m/s  cmd={cmd}  sensor-dep={sc.sensor_dependent}", fontsize=9)
        fig.tight_layout(); fig.savefig(out / f"{sc.token}.png", dpi=90); plt.close(fig)


# ----------------------------------------------------------------------------------------------------------------
def pdms_table(scenes):
    """Mean NC, DAC, EP, TTC, C, PDMS (%) of Human, PDM-Closed and Constant Velocity over the scenes."""
    rows = []
    for s in scenes:
        cv = np.stack([np.arange(1, 9) * 0.5 * np.hypot(*s.velocity), np.zeros(8), np.zeros(8)], 1)   # NAVSIM CV agent
        r = scorer.score(s.metric_cache, np.stack([s.expert, s.metric_cache.reference, cv]))
        rows.append(np.stack([r.no_at_fault_collisions, r.drivable_area_compliance, r.ego_progress,
                              r.time_to_collision_within_bound, r.comfort, r.score], 1))
    return 100 * np.nanmean(np.array(rows), 0)                                                  # (3, 6)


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
    print("| agent | NC | DAC | EP | TTC | C | PDMS |\n|---|---|---|---|---|---|---|")
    for name, r in zip(("Human (expert)", "PDM-Closed", "Constant Velocity"), pdms_table(scenes)):
        print(f"| {name} | " + " | ".join(f"{x:.1f}" for x in r) + " |")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in fields(DataConfig):
        tup = isinstance(f.default, tuple)
        ap.add_argument(f"--{f.name}", type=type(f.default[0] if tup else f.default), nargs="+" if tup else None, default=f.default,
                        help=f"{f.metadata['help']} [default {f.default}]")
    ap.add_argument("--stats", action="store_true", help="print the test-split statistics and PDMS table")
    ap.add_argument("--show", type=int, default=0, help="write PNGs of this many test scenes")
    a = ap.parse_args()
    cfg = DataConfig(**{f.name: tuple(getattr(a, f.name)) if isinstance(f.default, tuple) else getattr(a, f.name) for f in fields(DataConfig)})
    t = time.time()
    try:  # --stats / --show only read: a cache built with another config is an error, never deleted
        root = build_cache(cfg, rebuild=not (a.stats or a.show))
        meta = read_meta(root)
    except CacheError as e:
        raise SystemExit(str(e)) from None
    print(f"{root}: {meta['counts']} scenes, anchors {list(cfg.anchor_sizes)}, S_star N={cfg.n_anchors} "
          f"({time.time() - t:.1f} s now; generation took {meta['time_s']})")
    if a.stats:
        stats(root)
    if a.show:
        show(load_scenes(root, "test")[: a.show], root / "show", cfg.bev_res)
        print(f"wrote {a.show} PNGs to {root / 'show'}")


if __name__ == "__main__":
    main()
