"""The dataset cache on disk: its files and their checks, what a build may replace or remove, and the one writer.

    from store.cache import CacheWriter, read_meta
    with CacheWriter(root, config) as w:              # builds in <root>.building, swaps the result in at close()
        w.add("train", scenes, S_star={256: S})
        w.close(counts=...)

A cache folder holds meta.json (kind, format, config, counts), <split>/shard_NNN.npz (the scenes' arrays and their
pickled records), <split>/S_star_<N>.npz (the anchor targets) and anchors_<N>.npy. Every file is written atomically;
only folders provably the project's (PROJECT_FILES, the BUILDING and RETIRED markers) are ever replaced or removed,
and a second build of one root stops in one line naming the first. What the files mean (scenes, anchors, targets)
and how a synthetic cache is built: data.py, which reads them with the helpers here.
"""
import atexit
import fcntl
import fnmatch
import json
import os
import pickle
import time
import zipfile
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

FORMAT_VERSION = 4                                       # of the files below; a cache of another version is refused
# (4: metric caches with traffic lights and the ego's past, the test split's scenes 0.5 s earlier: NAVSIM v2 inputs)
KIND = "emplan dataset cache"                            # meta.json's marker: only a folder holding it is ever replaced
SPLIT_NAMES = ("train", "val", "test")                   # the folders of a cache


# ----------------------------------------------------------------------------- files and their checks

class CacheError(RuntimeError):
    """A missing, damaged, foreign or mismatched cache; the message names the file and the command that fixes it."""

def read_npz(path, root_meta=None):
    """All arrays of an npz file; a corrupt, truncated or foreign file raises CacheError naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
        meta = json.loads(str(out.pop("meta")))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise CacheError(f"{path}: corrupt or truncated cache file ({type(e).__name__}: {e}); delete the folder "
                         f"{Path(path).parent.parent} and rebuild it with `python data.py`") from None
    if meta.get("format") != FORMAT_VERSION or (root_meta is not None and meta.get("config") != root_meta["config"]):
        raise CacheError(f"{path}: written by another format/config than {Path(path).parent.parent}/meta.json; "
                         "delete the folder and rebuild it")
    if len({len(v) for k, v in out.items() if k != "scenes"}) > 1:                # one row per scene in every array
        raise CacheError(f"{path}: arrays of different lengths (damaged file); delete the folder "
                         f"{Path(path).parent.parent} and rebuild it with `python data.py`")
    return out


def write_npz(path, meta, **arrays):
    """One npz file with its meta, written atomically (temporary file, then rename)."""
    tmp = Path(f"{path}.{os.getpid()}.tmp.npz")                             # per process: two writers never share it
    np.savez(tmp, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)


def read_meta(root):
    """meta.json of a cache (kind, format, config, counts); a missing, damaged or foreign one raises CacheError."""
    p = Path(root) / "meta.json"
    if Path(root).exists() and not Path(root).is_dir():
        raise CacheError(f"{root} is a file, not a data folder; pass the folder `python data.py` built")
    if not p.is_file():
        raise CacheError(f"{root}: missing or empty data folder (no meta.json); build it with `python data.py "
                         f"--data.root {root}` (or `python pretrain.py`)")
    try:
        meta = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise CacheError(f"{p}: corrupt ({e}); delete the folder {root} and rebuild it with `python data.py`") from None
    if not isinstance(meta, dict) or meta.get("kind") != KIND:
        raise CacheError(f"{p} is not the meta.json of one of our dataset caches; nothing was changed: choose another "
                         "--data.root")
    if meta.get("format") != FORMAT_VERSION:
        raise CacheError(f"{root}: a cache of format {meta.get('format')}, this code reads format {FORMAT_VERSION}; "
                         "delete the folder and rebuild it (`python data.py`)")
    return meta

def is_cache(root) -> bool:
    """True for a folder holding one of our caches (any format version)."""
    try:
        meta = json.loads((Path(root) / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("kind") == KIND

# ----------------------------------------------------------------------------- what a build may replace or remove

BUILDING = ".emplan-building"        # marker of a <root>.building folder: a build of this project is writing it
RETIRED = ".emplan-retired"          # marker of a <root>.old folder: our cache, retired by a swap, to be removed
# every file our writers put into a cache folder (CacheWriter, add_missing, pretrain's dense targets, --show PNGs,
# the temporary files of their atomic writes); a folder holding anything else is never replaced or removed
PROJECT_FILES = ("meta.json", "anchors_*.npy", "anchor_experts.npy", "dense_targets_*.npz", "*.tmp.npy", "*.tmp.npz",
             "show/*.png", "skipped.tsv", ".emplan-journal", BUILDING, RETIRED,
             *(f"{sp}/{f}" for sp in SPLIT_NAMES for f in ("*.npz", "*.tmp.npz", "S_star_*.part_*.npy")))


def is_project_file(rel: Path) -> bool:
    """Whether a path inside a cache folder matches one of PROJECT_FILES (part by part: a * never crosses a /)."""
    for pattern in PROJECT_FILES:
        parts = pattern.split("/")
        if len(parts) == len(rel.parts) and all(fnmatch.fnmatch(a, b) for a, b in zip(rel.parts, parts)):
            return True
    return False


def foreign_files(folder) -> List[Path]:
    """Files under folder that none of our writers makes (a user's notes, another tool's output)."""
    folder = Path(folder)
    return [p for p in sorted(folder.rglob("*")) if not p.is_dir() and not is_project_file(p.relative_to(folder))]


def side_folders(root) -> Tuple[Path, Path]:
    """<root>.building and <root>.old beside root (absolute, so that a root of "." has a name)."""
    base = Path(os.path.abspath(root))
    return base.with_name(base.name + ".building"), base.with_name(base.name + ".old")


def check_replaceable(root):
    """Raise CacheError, with nothing changed, unless every folder a build of `root` replaces or removes is provably
    the project's: root itself (absent, empty, or a cache of the project holding only its files), <root>.building
    (with the BUILDING marker) and <root>.old (with the RETIRED marker). Called before any work and again before the
    swap."""
    root = Path(root)
    parent = next(p for p in Path(os.path.abspath(root)).parents if p.exists())
    if not parent.is_dir():
        raise CacheError(f"cannot create {root}: {parent} is a file; nothing was changed: choose another --data.root")
    building, old = side_folders(root)
    for folder in (root, building, old):
        if folder.is_symlink():
            raise CacheError(f"{folder} is a symbolic link; nothing was changed: pass the folder it points to")
    if root.exists() and not root.is_dir():
        raise CacheError(f"{root} is a file, not a folder; nothing was changed: choose another --data.root")
    if root.is_dir() and any(root.iterdir()) and not is_cache(root):
        raise CacheError(f"{root} is not empty and holds no dataset cache of this project (no meta.json it wrote); "
                         "nothing was changed: choose another --data.root or empty it")
    for folder, marker in ((building, BUILDING), (old, RETIRED)):
        if folder.exists() and not (folder / marker).is_file():
            raise CacheError(f"{folder} exists and was not made by this project; nothing was changed: move it away "
                             "first")
    for folder in (root, building, old):
        alien = [str(p.relative_to(folder)) for p in foreign_files(folder)] if folder.is_dir() else []
        if alien:
            raise CacheError(f"{folder} holds files this project did not write ({', '.join(alien[:3])}"
                             f"{', ...' if len(alien) > 3 else ''}); nothing was changed: move them away or choose "
                             "another --data.root")


def remove_marked(folder, marker):
    """Remove a folder check_replaceable proved the project's, its marker last: a kill midway leaves it marked."""
    folder = Path(folder)
    if not folder.exists():
        return
    for p in sorted(folder.rglob("*"), key=lambda p: len(p.parts), reverse=True):   # deepest first
        if p == folder / marker:
            continue
        if p.is_dir() and not p.is_symlink():
            p.rmdir()
        else:
            p.unlink()
    (folder / marker).unlink(missing_ok=True)
    folder.rmdir()


# ----------------------------------------------------------------------------- locks

# Every lock is an fcntl.flock on a file: the kernel holds it for the process and drops it when the process ends,
# however it ends (a kill -9 leaves no live lock), and it works across pid namespaces on one file system. An
# output's lock file <out>.lock holds LOCK_MARK and its holder's pid (for the message); a file of that name without
# the marker is a user's and is never taken or removed. A reader of a cache holds a shared lock on its meta.json,
# which a rebuild of that cache must take exclusively before it starts and while it swaps.
LOCK_MARK = "emplan lock"
HELD = []                                                # (path or None, fd) of the locks this process holds


def _try_lock(fd, mode):
    try:
        fcntl.flock(fd, mode | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


def _lock_text(path) -> str:
    try:
        return Path(path).read_text()
    except (OSError, UnicodeDecodeError):
        return "\0"


def _holder(text) -> str:
    try:
        return f"pid {int(json.loads(text)['pid'])}"
    except (ValueError, KeyError, TypeError):
        return "pid unknown"


def claim(path, what="run"):
    """Hold <path>.lock exclusively until release_locks() (or the end of this process), so that a second writer of
    `path` stops at once with one line naming the first. A lock file appears only whole (written, locked, then
    linked into place); one left by a process that ended is taken over, and of two claimers only one wins."""
    lock = Path(f"{path}.lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(20):
        if not lock.exists():                                  # a new lock: whole and held before it is visible
            tmp = lock.with_name(f"{lock.name}.{os.getpid()}.tmp")
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
            fcntl.flock(fd, fcntl.LOCK_EX)
            os.write(fd, json.dumps({"kind": LOCK_MARK, "pid": os.getpid()}).encode())
            try:
                os.link(tmp, lock)                             # atomic: fails if another claimer linked first
            except FileExistsError:
                os.close(fd)
                continue
            finally:
                tmp.unlink(missing_ok=True)
            HELD.append((lock, fd))
            return lock
        text = _lock_text(lock)
        try:
            marked = json.loads(text).get("kind") == LOCK_MARK
        except (ValueError, AttributeError):
            marked = False
        if not marked:
            raise SystemExit(f"{lock} exists and is not a lock this project took; nothing was changed: move it away "
                             f"(or choose another path than {path})")
        try:
            fd = os.open(lock, os.O_RDWR)
        except FileNotFoundError:                              # released this instant
            continue
        if not _try_lock(fd, fcntl.LOCK_EX):
            os.close(fd)
            raise SystemExit(f"{path} is being written by another {what} ({_holder(text)}); nothing was changed: "
                             "wait for it to end, or choose another path")
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if not same:                                           # released and replaced meanwhile: look again
            os.close(fd)
            continue
        os.ftruncate(fd, 0)                                    # a lock whose process ended: taken over
        os.pwrite(fd, json.dumps({"kind": LOCK_MARK, "pid": os.getpid()}).encode(), 0)
        HELD.append((lock, fd))
        return lock
    raise SystemExit(f"{lock}: cannot take the lock of {path} (it keeps changing); nothing was changed")


def reading(root):
    """Mark the cache at root as read by this process (a shared lock on its meta.json) until release_locks(): no
    build replaces it meanwhile. A cache being swapped by a build this instant is a CacheError."""
    read_meta(root)                                            # one of our caches, or a CacheError naming it
    fd = os.open(Path(root) / "meta.json", os.O_RDONLY)
    if not _try_lock(fd, fcntl.LOCK_SH):
        os.close(fd)
        raise CacheError(f"{root} is being replaced by a build right now; nothing was changed: run again when it ends")
    HELD.append((None, fd))


def readers_of(root):
    """None if no process reads the cache at root; else a CacheError to raise. Takes its meta.json exclusively and
    returns that fd in the error-free case (the caller holds it while it swaps, then closes it)."""
    meta = Path(root) / "meta.json"
    if not meta.is_file():
        return None
    fd = os.open(meta, os.O_RDONLY)
    if _try_lock(fd, fcntl.LOCK_EX):
        return fd
    os.close(fd)
    raise CacheError(f"{root} is read by a running run (training or evaluation); nothing was changed: wait for it "
                     "to end, or build into another --data.root")


def release_locks():
    """Give up every lock this process holds (an output's lock file is removed while still held)."""
    while HELD:
        path, fd = HELD.pop()
        if path is not None:
            try:
                if os.stat(path).st_ino == os.fstat(fd).st_ino:
                    os.unlink(path)
            except OSError:
                pass
        os.close(fd)


atexit.register(release_locks)


def alive(pid) -> bool:
    """Whether a process of this pid runs (and is not a zombie)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (OSError, IndexError):
        return True


def builder_pid(folder) -> int:
    """The pid of the build of this project that holds <root>.building (its marker, flock-held by the builder while it
    builds), if that build still runs; else 0."""
    marker = Path(folder) / BUILDING
    try:
        pid = int(json.loads(marker.read_text()).get("pid", 0))
        fd = os.open(marker, os.O_RDONLY)
    except (OSError, ValueError, AttributeError, TypeError):
        return 0
    try:
        free = _try_lock(fd, fcntl.LOCK_SH)
    finally:
        os.close(fd)
    return 0 if free or pid == os.getpid() else (pid or -1)


class CacheWriter:
    """The one writer of every cache (synthetic or converted from logs). It builds in <root>.building and swaps the
    result in at `close()`, so a failing or killed build leaves `root` as it was. Only folders that are provably
    the project's are ever replaced or removed (check_replaceable): `root` if it holds a cache of the project and
    nothing else, a `.building` folder holding the BUILDING marker, an `.old` folder holding the RETIRED marker;
    anything else is refused with CacheError before any work.

        with CacheWriter(root, cache_config(cfg)) as w:
            w.add("train", scenes, S_star={256: S})     # shards of `shard_size` scenes, appended
            w.save_anchors(256, A)
            w.close(counts=..., source=...)             # meta.json last, then the swap

    resume (a JSON-able identity of the input, e.g. real/logs.py's source dict): a long conversion that is killed or
    stopped keeps its `.building` folder, and a new writer with the same config and identity continues it: complete
    shards are kept (`done`: {split: tokens already written}, which the caller skips), each shard's S*_sim rows are
    written beside it as it is flushed (so `add` then takes S_star for every scene) and joined at `close`.
    """
    MARKER = BUILDING
    JOURNAL = ".emplan-journal"                          # resume mode: one JSON line per complete shard (PROJECT_FILES)

    def __init__(self, root, config: dict, shard_size: int = 256, resume=None):
        self.final, self.config, self.shard_size = Path(root), config, shard_size
        self.dir, self.old = side_folders(root)
        check_replaceable(root)
        if pid := builder_pid(self.dir):                                   # two builds of one root: the second stops
            raise CacheError(f"{self.dir} is being written by another build (pid {pid}); nothing was changed: wait "
                             "for it to end, or choose another --data.root")
        fd = readers_of(root)                                              # a cache being read is never replaced
        os.close(fd) if fd is not None else None
        self.buf, self.n_shards, self.targets, self.closed, self.marker_fd = {}, {}, {}, False, None
        self.resume, self.done = resume, {}
        if resume is not None and self._reopen():
            return
        remove_marked(self.dir, BUILDING)                                    # an interrupted build of this project
        try:
            self.dir.mkdir(parents=True)
        except FileExistsError:                                            # another build started this instant
            raise CacheError(f"{self.dir} was just created by another build; nothing was changed: wait for it to "
                             "end, or choose another --data.root") from None
        mark = {"pid": os.getpid(), "started": time.time()}
        (self.dir / BUILDING).write_text(json.dumps(mark if resume is None else
                                                       dict(mark, config=config, resume=resume)))
        self._hold_marker()

    def _hold_marker(self):
        """Hold the BUILDING marker (a flock) while this build runs: a second build sees it, a dead one's is free."""
        self.marker_fd = os.open(self.dir / BUILDING, os.O_RDONLY)
        if not _try_lock(self.marker_fd, fcntl.LOCK_EX):
            self._release_marker()
            raise CacheError(f"{self.dir} is being written by another build; nothing was changed: wait for it to "
                             "end, or choose another --data.root")

    def _reopen(self) -> bool:
        """Resume mode: continue an interrupted build of the same config and input (True), keeping the shards its
        journal lists and removing files written after its last line."""
        try:
            mark = json.loads((self.dir / self.MARKER).read_text())
            lines = (self.dir / self.JOURNAL).read_text().splitlines() if (self.dir / self.JOURNAL).is_file() else []
        except (OSError, ValueError):
            return False
        if not isinstance(mark, dict) or mark.get("config") != self.config or mark.get("resume") != self.resume:
            return False
        self._hold_marker()
        keep = set()
        for line in lines:
            try:
                row = json.loads(line)
            except ValueError:                                             # a line cut by the kill
                break
            keep.add((row["split"], row["shard"]))
            self.n_shards[row["split"]] = max(self.n_shards.get(row["split"], 0), row["shard"] + 1)
            self.done.setdefault(row["split"], set()).update(row["tokens"])
        for f in list(self.dir.glob("*/shard_*")) + list(self.dir.glob("*/S_star_*.part_*")):
            if (f.parent.name, int(f.name.split("_")[-1].split(".")[0])) not in keep:
                f.unlink()
        return True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is not None and not self.closed and (self.resume is None or not self.n_shards):
            remove_marked(self.dir, BUILDING)           # a failed build leaves nothing (resume mode: but its shards)
        self._release_marker()

    def add(self, split, scenes: list, S_star: Optional[Dict[int, np.ndarray]] = None):
        """Append scenes to a split (full shards are written at once), with their S*_sim per N ({N: (n, N, 5)})."""
        (self.dir / split).mkdir(exist_ok=True)
        if self.resume is not None and any(len(S) != len(scenes) for S in (S_star or {}).values()):
            raise ValueError("CacheWriter(resume=...): add() takes S_star rows for every scene it adds")
        self.buf.setdefault(split, []).extend(scenes)
        for n, S in (S_star or {}).items():
            self.targets.setdefault(split, {}).setdefault(n, []).extend(np.asarray(S, np.float32))
        while len(self.buf[split]) >= self.shard_size:
            self._flush(split, self.shard_size)

    def _flush(self, split, k):
        part, self.buf[split] = self.buf[split][:k], self.buf[split][k:]
        j = self.n_shards.get(split, 0)
        self.n_shards[split] = j + 1
        arrays = dict(bev=np.stack([s.bev for s in part]),
                      expert=np.stack([s.expert for s in part]).astype(np.float32),
                      status=np.stack([np.r_[s.command, s.velocity, s.acceleration] for s in part]).astype(np.float32),
                      family=np.array([s.family for s in part]),
                      sensor_dependent=np.array([s.sensor_dependent for s in part]))
        if part[0].camera is not None:
            arrays["camera"] = np.stack([s.camera for s in part])
        arrays.update(sensors_before(part, ""))
        prev = [s.previous for s in part]
        if prev[0] is not None:                                              # the scenes 0.5 s earlier (test split)
            arrays.update(prev_bev=np.stack([p.bev for p in prev]),
                          prev_expert=np.stack([p.expert for p in prev]).astype(np.float32),
                          prev_status=np.stack([np.r_[p.command, p.velocity, p.acceleration] for p in prev])
                          .astype(np.float32))
            if prev[0].camera is not None:
                arrays["prev_camera"] = np.stack([p.camera for p in prev])
            arrays.update(sensors_before(prev, "prev_"))
        no_images = dict(camera=None, bev=None, past_camera=None, past_bev=None)
        light = [{**s.__dict__, **no_images,                                   # plain dicts: no __main__ classes
                  "previous": None if s.previous is None else {**s.previous.__dict__, **no_images}}
                 for s in part]
        arrays["scenes"] = np.frombuffer(pickle.dumps(light, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
        write_npz(self.dir / split / f"shard_{j:03d}.npz", dict(format=FORMAT_VERSION, config=self.config), **arrays)
        if self.resume is not None:                    # this shard's targets beside it, then the journal line
            for n, rows in self.targets.get(split, {}).items():
                np.save(self.dir / split / f"S_star_{n}.part_{j:03d}.npy", np.stack(rows[:k]))
                del rows[:k]
            with open(self.dir / self.JOURNAL, "a") as fh:
                fh.write(json.dumps(dict(split=split, shard=j, tokens=[s.token for s in part])) + "\n")

    def write_text(self, name, text):
        """A text file of the cache (e.g. real/logs.py's skipped.tsv), written with it."""
        (self.dir / name).write_text(text)

    def save_anchors(self, n, anchors):
        np.save(self.dir / f"anchors_{n}.npy", np.asarray(anchors, np.float32))

    def save_experts(self, experts):
        """The expert futures the anchors were fitted on (vocabularies fitted later use the same ones)."""
        np.save(self.dir / "anchor_experts.npy", np.asarray(experts))

    def close(self, **meta) -> Path:
        """Write the last shards, the targets and meta.json (last), then swap the new cache in for the old."""
        for split in self.buf:
            if self.buf[split]:
                self._flush(split, len(self.buf[split]))
        for split, by_n in self.targets.items():
            for n, rows in by_n.items():
                if self.resume is None:
                    write_targets(self.dir, split, n, np.stack(rows), self.config)
        for split in sorted({p.parent.name for p in self.dir.glob("*/S_star_*.part_*.npy")}):  # resume mode
            parts = sorted((self.dir / split).glob("S_star_*.part_*.npy"))
            for n in sorted({int(p.name.split("_")[2].split(".")[0]) for p in parts}):
                mine = sorted((p for p in parts if p.name.startswith(f"S_star_{n}.part_")),
                              key=lambda p: int(p.name.split("_")[-1].split(".")[0]))     # shard order
                write_targets(self.dir, split, n, np.concatenate([np.load(p) for p in mine]), self.config)
                for p in mine:
                    p.unlink()
        meta = dict(kind=KIND, format=FORMAT_VERSION, config=self.config, **meta)
        (self.dir / "meta.json").write_text(json.dumps(meta, indent=1))
        (self.dir / self.JOURNAL).unlink(missing_ok=True)
        check_replaceable(self.final)                                      # again: the build took a while
        remove_marked(self.old, RETIRED)                                     # a swap of this project's that was killed
        if self.final.exists():
            held = readers_of(self.final)                                  # held through the swap: no new reader
            try:
                self.final.rename(self.old)                                # the complete new cache is ready
                (self.old / RETIRED).write_text(json.dumps({"pid": os.getpid(), "retired": time.time()}))
                self.dir.rename(self.final)
                (self.final / BUILDING).unlink()
            finally:
                os.close(held) if held is not None else None
            remove_marked(self.old, RETIRED)
        else:
            self.final.parent.mkdir(parents=True, exist_ok=True)
            self.dir.rename(self.final)
            (self.final / BUILDING).unlink()
        self._release_marker()
        self.closed = True
        return self.final

    def _release_marker(self):
        if self.marker_fd is not None:
            os.close(self.marker_fd)
            self.marker_fd = None


def sensors_before(scenes, prefix):
    """The shard arrays of the frames 0.5 s earlier (--data.past_frame): <prefix>past_bev, <prefix>past_camera."""
    out = {}
    if scenes[0].past_bev is not None:
        out[prefix + "past_bev"] = np.stack([s.past_bev for s in scenes])
    if scenes[0].past_camera is not None:
        out[prefix + "past_camera"] = np.stack([s.past_camera for s in scenes])
    return out


def write_targets(root, split, n_anchors, S, config):
    """<root>/<split>/S_star_<N>.npz: S*_sim (n, N, 5) of every anchor of every scene of the split, atomically."""
    write_npz(Path(root) / split / f"S_star_{n_anchors}.npz", dict(format=FORMAT_VERSION, config=config,
                                                                n_anchors=n_anchors), S_star=np.asarray(S))
