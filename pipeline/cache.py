"""The on-disk cache: ``cache/<stage>/<key>/`` artifact folders, locks, refs, leases, logs.

::

    cache/
      <stage>/<key>/            a complete artifact: the stage's files + meta.json + log.txt;
                                meta.json["outputs"] = {file: {"size", "sha256"}} of every file
      <stage>/.tmp-<key>-<pid>  a task being written (invisible; renamed into <key> when done)
      <stage>/.locks/<key>.lock one flock per key: two runs never write the same key at once
      refs/<dataset>.json       per sample and stage, the key (+ key parts) a run of the dataset
                                last used; written atomically by each task *before* its artifact
                                is renamed into place, so every visible artifact is named by a ref
      leases/<pid>-<id>.lock    held (flock) by a live `run` and its workers, released by the OS
                                when they die, even by SIGKILL
      leases/<pid>-<id>.json    that run's pid, dataset and the (stage, key) pairs it plans to
                                read or write
      .gc.lock                  `gc` holds it exclusively; a run holds it shared while it writes
                                its lease, so a run sees what gc removed and gc sees every lease
      logs/<dataset>/<sample>/<stage>.log   the log of the latest attempt of a task

``gc`` is safe at any moment: it keeps every artifact a ref or a live lease names and every
partial folder whose key lock is held; a lease whose lock is free (its run is dead, whatever
its pid says now) is ignored and removed. An artifact is renamed out of sight before it is
deleted, so no reader sees half of one. Every JSON bookkeeping file is written to a hidden
``.part`` beside it and renamed into place (atomic against process death, not power loss); a
failed write (a full disk) removes its ``.part``.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import platform
import secrets
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

from .errors import PipelineError
from .keys import sha256_file

FAULT_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)
_SPECIAL = ("refs", "logs", "reports", "leases")


class CacheError(PipelineError):
    """The cache cannot be used as asked: not a folder, not writable, full, unreadable refs."""


def os_reason(exc: BaseException) -> str:
    """``"No space left on device (/c/b/.tmp-1/x)"`` for an OSError, ``str(exc)`` otherwise."""
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        return f"{exc.strerror}" + (f" ({where})" if where else "")
    return str(exc)


def environment_fault(exc: BaseException | None) -> str:
    """The reason when ``exc`` (or an exception it was raised from) is a full disk, an exceeded
    quota or a read-only file system; ``""`` for every other failure."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in FAULT_ERRNOS:
            return os_reason(exc)
        exc = exc.__cause__ or exc.__context__
    return ""


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` through a hidden ``.part`` file renamed into
    place; on any failure (a full disk, a signal) the ``.part`` is removed and the old ``path``
    is left as it was."""
    path = Path(path)
    text = json.dumps(obj, indent=2, default=str) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(3)}.part")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def swap_into_place(tmp: Path, final: Path) -> Path:
    """Rename the finished folder ``tmp`` to ``final``; an existing ``final`` (a forced rerun,
    a rebuilt report) is renamed aside first and removed after, so ``final`` is always whole."""
    if final.exists():
        old = final.with_name(f".old-{final.name}-{os.getpid()}")
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, final)
    return final


def output_records(folder: str | Path, skip: tuple[str, ...] = ("meta.json",)) -> dict[str, dict[str, Any]]:
    """``{relative path: {"size": bytes, "sha256": hex}}`` of every file under ``folder``
    (``skip`` names excluded), sorted by path; recorded in ``meta.json["outputs"]``."""
    folder = Path(folder)
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and rel not in skip:
            out[rel] = {"size": p.stat().st_size, "sha256": sha256_file(p)}
    return out


def check_outputs(folder: str | Path, records: dict[str, Any]) -> str:
    """``""`` when every recorded file is present with its size and sha256, else the first
    problem: ``"depth_front.exr missing"``, ``"b.txt size 3 (recorded 27)"``,
    ``"b.txt sha256 mismatch"``."""
    folder = Path(folder)
    for rel, rec in sorted(records.items()):
        p = folder / rel
        if not p.is_file():
            return f"{rel} missing"
        size = p.stat().st_size
        if size != rec.get("size"):
            return f"{rel} size {size} (recorded {rec.get('size')})"
        if sha256_file(p) != rec.get("sha256"):
            return f"{rel} sha256 mismatch"
    return ""


@dataclass(frozen=True)
class GcResult:
    """What :meth:`Cache.gc` did (or, with ``dry_run``, would do).

    Attributes
    ----------
    dropped : tuple of Path
        Folders removed (would be removed).
    failed : tuple of (Path, str)
        Folders that could not be removed, with the reason; they are still there.
    kept_refs, kept_live : int
        Artifacts kept because a ref names them / only a live run's lease names them.
    live_runs : tuple of int
        Pids of the live runs whose leases were honoured.
    stale_leases : int
        Leases of dead runs (ignored; removed unless ``dry_run``).
    """

    dropped: tuple[Path, ...]
    failed: tuple[tuple[Path, str], ...]
    kept_refs: int
    kept_live: int
    live_runs: tuple[int, ...]
    stale_leases: int


class Lease:
    """A live run's claim on the keys it will read or write (see :meth:`Cache.lease`)."""

    def __init__(self, cache: "Cache", dataset: str, path: Path):
        self.cache, self.dataset, self.path = cache, dataset, path

    def hold(self, keys: Iterable[tuple[str, str]]) -> None:
        """Record the (stage, key) pairs of the run; ``gc`` keeps them from now on. Written
        under the shared gc lock, so a gc either finished before (the run then sees what it
        removed) or starts after and reads this lease."""
        body = {"pid": os.getpid(), "host": platform.node(), "dataset": self.dataset,
                "since": time.strftime("%Y-%m-%dT%H:%M:%S"), "keys": sorted({(s, k) for s, k in keys})}
        try:
            with self.cache.gc_lock(shared=True):
                write_json_atomic(self.path, body)
        except OSError as exc:
            raise CacheError(f"cache {self.cache.root}: cannot write the run's lease {self.path.name} "
                             f"({os_reason(exc)})") from None


class Cache:
    """Paths and bookkeeping of one cache root."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()

    # ------------------------------------------------------------------ paths
    def artifact(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def exists(self, stage: str, key: str) -> bool:
        return (self.artifact(stage, key) / "meta.json").is_file()

    def tmp_dir(self, stage: str, key: str, pid: int | None = None) -> Path:
        return self.root / stage / f".tmp-{key}-{os.getpid() if pid is None else pid}"

    def log_path(self, dataset: str, sample: str, stage: str) -> Path:
        return self.root / "logs" / dataset / sample / f"{stage}.log"

    def refs_path(self, dataset: str) -> Path:
        return self.root / "refs" / f"{dataset}.json"

    def check_root(self) -> None:
        """Raise CacheError when the root, or the nearest existing folder above it, is not a
        folder (``--cache`` naming a file)."""
        p = self.root
        while not p.exists() and p != p.parent:
            p = p.parent
        if not p.is_dir():
            if p == self.root:
                raise CacheError(f"cache {p}: expected a folder, got a file")
            raise CacheError(f"cache {self.root}: {p} is a file, expected a folder")

    def _not_writable(self, exc: OSError) -> CacheError:
        return CacheError(f"cache {self.root} is not writable ({os_reason(exc)})")

    # ------------------------------------------------------------------ locking
    @contextmanager
    def lock(self, stage: str, key: str) -> Iterator[None]:
        """Exclusive lock on one key, held by the OS (released even on SIGKILL)."""
        d = self.root / stage / ".locks"
        d.mkdir(parents=True, exist_ok=True)
        with open(d / f"{key}.lock", "a+") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    @contextmanager
    def gc_lock(self, shared: bool) -> Iterator[None]:
        """The cache-wide gc lock: exclusive for ``gc``, shared while a run writes its lease."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.root / ".gc.lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise self._not_writable(exc) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)

    def clear_partials(self, stage: str, key: str) -> int:
        """Remove leftovers of killed attempts at ``key``; call with the key's lock held."""
        n = 0
        for p in (self.root / stage).glob(f".tmp-{key}-*"):
            shutil.rmtree(p, ignore_errors=True)
            n += 1
        return n

    def commit(self, tmp: Path, stage: str, key: str) -> Path:
        """Rename a finished temporary folder into place (atomic on one file system)."""
        return swap_into_place(tmp, self.artifact(stage, key))

    # ------------------------------------------------------------------ leases
    @contextmanager
    def lease(self, dataset: str) -> Iterator[Lease]:
        """Make this process (and the workers it forks) a live run for ``gc``: an flock on
        ``leases/<pid>-<id>.lock`` for as long as the context (or a forked worker) lives; the
        keys go in with :meth:`Lease.hold`. Both files are removed on exit. Raises CacheError
        when the cache is not writable."""
        d = self.root / "leases"
        name = f"{os.getpid()}-{secrets.token_hex(4)}"
        lock_path = d / f"{name}.lock"
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise self._not_writable(exc) from None
        lease = Lease(self, dataset, d / f"{name}.json")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield lease
        finally:
            for p in (lease.path, lock_path):  # the json first: a json without its lock is stale
                try:
                    p.unlink()
                except OSError:
                    pass
            os.close(fd)

    def leases(self) -> tuple[set[tuple[str, str]], tuple[int, ...], list[Path]]:
        """(keys named by live leases, their pids, files of stale leases). A lease is live
        while its lock file is locked; its recorded pid is informative only."""
        keys: set[tuple[str, str]] = set()
        pids: list[int] = []
        stale: list[Path] = []
        for p in sorted((self.root / "leases").glob("[!.]*.json")):
            lock = p.with_suffix(".lock")
            if not _locked(lock):
                stale += [p, lock]
                continue
            try:
                body = json.loads(p.read_text())
                keys.update((s, k) for s, k in body["keys"])
                pids.append(int(body["pid"]))
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise CacheError(f"{p}: the lease of a live run is unreadable ({exc}); gc stopped, "
                                 "nothing dropped") from None
        return keys, tuple(pids), stale

    # ------------------------------------------------------------------ refs
    def read_refs(self, dataset: str) -> dict[str, Any]:
        p = self.refs_path(dataset)
        if not p.is_file():
            return {}
        try:
            return json.loads(p.read_text())
        except ValueError:
            return {}

    def update_refs(self, dataset: str, entries: dict[str, dict[str, Any]]) -> None:
        """Merge ``{sample: {stage: {"key", "parts"}}}`` into the dataset's refs, atomically
        and under the dataset's refs lock (which also makes any ``.part`` left beside the refs
        file by a killed writer safe to remove)."""
        path = self.refs_path(dataset)
        with self.lock("refs", dataset):
            for leftover in path.parent.glob(f".{path.name}.*.part*"):
                leftover.unlink(missing_ok=True)
            refs = self.read_refs(dataset)
            for sample, stages in entries.items():
                refs.setdefault(sample, {}).update(stages)
            write_json_atomic(path, refs)

    def referenced(self) -> set[tuple[str, str]]:
        """Every (stage, key) any refs file names. Raises CacheError on an unreadable refs
        file: gc must not guess what it named."""
        out: set[tuple[str, str]] = set()
        for p in sorted((self.root / "refs").glob("[!.]*.json")):
            try:
                refs = json.loads(p.read_text())
                for stages in refs.values():
                    for st, ent in stages.items():
                        out.add((st, str(ent["key"])))
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
                raise CacheError(f"{p}: refs file unreadable ({type(exc).__name__}: {exc}); gc stopped, "
                                 "nothing dropped") from None
        return out

    # ------------------------------------------------------------------ integrity
    def verify(self, stage: str, key: str) -> tuple[str, str]:
        """Check an artifact against its ``meta.json["outputs"]``.

        Returns
        -------
        (state, detail) : state ``"ok"``, ``"unverified"`` (built before outputs were
        recorded; detail says so) or ``"damaged"`` (detail ``"damaged: <file> <problem>"``).
        """
        d = self.artifact(stage, key)
        try:
            meta = json.loads((d / "meta.json").read_text())
            records = meta["outputs"] if isinstance(meta, dict) and "outputs" in meta else None
        except (OSError, ValueError) as exc:
            return "damaged", f"damaged: meta.json unreadable ({exc})"
        if records is None:
            return "unverified", "no checksums in meta.json (built by an older version)"
        if not isinstance(records, dict):
            return "damaged", "damaged: meta.json outputs is not a mapping"
        problem = check_outputs(d, records)
        return ("damaged", f"damaged: {problem}") if problem else ("ok", "")

    # ------------------------------------------------------------------ gc
    def entries(self) -> Iterator[tuple[str, str, Path]]:
        """Every committed or partial artifact folder: (stage, key-or-tmp-name, path)."""
        if not self.root.is_dir():
            return
        for sd in sorted(self.root.iterdir()):
            if not sd.is_dir() or sd.name in _SPECIAL or sd.name.startswith("."):
                continue
            for ad in sorted(sd.iterdir()):
                if ad.is_dir() and ad.name != ".locks":
                    yield sd.name, ad.name, ad

    def gc(self, dry_run: bool = False) -> GcResult:
        """Drop artifact folders no ref and no live run names, partial folders nobody is
        writing, and the leases of dead runs. Nothing is claimed dropped that is still there.

        Raises CacheError (nothing dropped) when the cache is not writable (unless
        ``dry_run``), or a refs or live lease file is unreadable.
        """
        if not self.root.is_dir():
            self.check_root()
            return GcResult((), (), 0, 0, (), 0)
        if not dry_run and not os.access(self.root, os.W_OK):
            ro = os.statvfs(self.root).f_flag & os.ST_RDONLY
            raise CacheError(f"cache {self.root} is not writable ({'read-only file system' if ro else 'permission denied'}); "
                             "nothing dropped")
        if dry_run:
            return self._gc(dry_run=True)
        with self.gc_lock(shared=False):
            return self._gc(dry_run=False)

    def _gc(self, dry_run: bool) -> GcResult:
        refs = self.referenced()
        live, pids, stale = self.leases()
        dropped: list[Path] = []
        failed: list[tuple[Path, str]] = []
        kept_refs = kept_live = 0
        for stage, name, path in list(self.entries()):
            if name.startswith(".tmp-"):
                key = name[5:].rsplit("-", 1)[0]
                with _try_lock(self.root / stage / ".locks" / f"{key}.lock") as free:
                    if not free:
                        continue  # being written right now
                    _drop(path, dry_run, dropped, failed, rename=False)
            elif name.startswith((".old-", ".gc-")):
                _drop(path, dry_run, dropped, failed, rename=False)
            elif (stage, name) in refs:
                kept_refs += 1
            elif (stage, name) in live:
                kept_live += 1
            else:
                _drop(path, dry_run, dropped, failed, rename=True)
        if not dry_run:  # no lease is being written while gc holds its lock: any .part is stale
            for p in stale + sorted((self.root / "leases").glob(".*.part")):
                try:
                    p.unlink(missing_ok=True)
                except OSError:
                    pass
        return GcResult(tuple(dropped), tuple(failed), kept_refs, kept_live, pids, len(stale) // 2)


def _locked(lock: Path) -> bool:
    """Whether another process holds an flock on ``lock`` (a missing file is not locked)."""
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


@contextmanager
def _try_lock(lock: Path) -> Iterator[bool]:
    """Hold ``lock`` exclusively if nobody does; yields whether it is free (a missing lock
    file is free: nobody can be writing under it)."""
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        yield True
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


def _drop(path: Path, dry_run: bool, dropped: list[Path], failed: list[tuple[Path, str]], rename: bool) -> None:
    """Remove one folder (renamed out of sight first when ``rename``); record the outcome."""
    if dry_run:
        dropped.append(path)
        return
    target = path
    if rename:
        target = path.with_name(f".gc-{path.name}-{os.getpid()}")
        try:
            os.rename(path, target)
        except OSError as exc:
            failed.append((path, os_reason(exc)))
            return
    errors: list[str] = []
    shutil.rmtree(target, onerror=lambda fn, p, info: errors.append(os_reason(info[1])))
    if target.exists():
        failed.append((path, errors[0] if errors else "still there"))
    else:
        dropped.append(path)
