"""The real-log sources (NAVSIM v1.1, Argoverse 2, nuScenes via ScenarioNet) as data.Scene, what their
conversion skipped, and their caches, so every later stage runs on them unchanged. The caches are written through
store.CacheWriter, and the tables and figures on these logs come from `python evaluate.py --source real` (or
--source navsim).

    from real import logs
    logs.load_source("real", "../shared/real", cfg=data.DataConfig(image_hw=None))   # 178 Scenes (AV2 + nuScenes)
    logs.build_cache("real", "../shared/real", cfg, n_anchors=256)                   # ... as a dataset cache
    logs.build_cache("navsim", "exports", cfg, logs.navsim_splits())     # real/navsim_bridge.py exports

One reader per source, all on real/scene.py (one sample, what the sources share): real/openscene.py (NAVSIM),
real/av2.py (Argoverse 2), real/nuscenes.py (nuScenes via ScenarioNet).
Samples follow NAVSIM (navsim/common/dataclasses.py, navsim/common/dataloader.py): rear-axle frame at the current
pose, 4 history poses (-1.5..0 s), 8 expert poses (0.5..4.0 s), object keyframes at 0..5 s (2 Hz) for
scorer.MetricCache, world.render_bev's BEV raster.
- "navsim": NAVSIM v1.1 needs its own environment (torch 2.0.1, numpy 1.23; docs/navsim.md). There,
  real/navsim_bridge.py export writes per-token plain arrays with NAVSIM's own SceneLoader and metric cache, which
  real/openscene.py reads with numpy alone (scene_from_export). OpenScene log pickles can be read here too (protocol
  5, the scene-filter YAML's windows, token = frame 3), but their map then needs the nuPlan map API or NAVSIM's
  metric cache, i.e. the devkits (never a silent fallback).
- "av2", "nuscenes", "real" (both): ../shared/real (its README.md describes the files), bev input only, a sample
  every 0.5 s where 1.5 s of history and 5 s of future exist; no devkit (pyarrow for AV2's feather files).
Conversions skip and count instead of aborting: a log or token that cannot be read (a frame gap, a missing sensor
blob or metric-cache entry, a truncated file) is listed in the cache's skipped.tsv and summed up in one printed
line; the loaders themselves raise LogFormatError naming the file.
"""
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
from tqdm import tqdm

import data
import world
from data import DataConfig, Scene
from real.av2 import AV2_POSES, av2_annotations, load_av2
from real.nuscenes import SN_INDEX, load_scenarionet
from real.openscene import (LOCAL_BOUND, SCENE_FILTER, SkipScene, check_export_values, export_index, export_summary,
                            frame_pose, metric_cache_maps, nuplan_maps, read_log, read_scene_filter, read_tokens,
                            scene_from_export, scene_from_window, scene_windows)
from real.scene import FUT, HIST, LogFormatError
from store import cache as store


CONVERSION = 3              # version of these readers: a cache converted by another version is converted again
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
            futures = np.array([world.to_local(np.stack([frame_pose(f) for f in w[HIST:HIST + FUT]]),
                                               frame_pose(w[HIST - 1])) for _, w in wins]).reshape(-1, FUT, 3)
            ok = np.isfinite(futures).all((1, 2)) & (np.abs(futures[..., :2]) <= LOCAL_BOUND).all((1, 2))
            return futures[ok]                   # a window load() would skip for its values never fits the anchors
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

        def experts():                    # the futures of the tokens whose values pass, as load() reads them
            out = []
            for token in tokens:
                try:
                    with np.load(folder / log / f"{token}.npz", allow_pickle=False) as z:
                        a = {k: z[k] for k in z.files}
                    check_export_values(a, token)
                    out.append(np.asarray(a["future"], np.float64)[:FUT])
                except Exception:  # noqa: BLE001 (load() reports the file, or the value, it skips)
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
    store.CacheWriter, read by data.load_scenes / data.SceneDataset), streamed log by log: at most one log's scenes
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
        if meta.get("config") == conf and meta.get("source") == source and meta.get("format") == store.FORMAT_VERSION:
            print((meta.get("report") or {}).get("line", f"{root}: cached"))
            return root
    t0 = time.time()
    sizes = sorted(set(cfg.anchor_sizes) | {n_anchors})
    with store.CacheWriter(root, conf, cfg.shard_size, resume=source) as w:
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
