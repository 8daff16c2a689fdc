"""The on-disk cache: ``cache/<stage>/<key>/`` artifact folders, locks, references, logs.

::

    cache/
      <stage>/<key>/            a complete artifact: the stage's files + meta.json + log.txt
      <stage>/.tmp-<key>-<pid>  a task being written (invisible; renamed into <key> when done)
      <stage>/.locks/<key>.lock one flock per key: two runs never write the same key at once
      refs/<dataset>.json       what the last run of a dataset used, per sample and stage
                                (key + key parts): `status` explains staleness from it,
                                `gc` keeps what any ref names
      logs/<dataset>/<sample>/<stage>.log   the log of the latest attempt of a task
"""
from __future__ import annotations

import fcntl
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from .io import write_json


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


class Cache:
    """Paths and bookkeeping of one cache root."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()

    # ------------------------------------------------------------------ paths
    def artifact(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def exists(self, stage: str, key: str) -> bool:
        return (self.artifact(stage, key) / "meta.json").is_file()

    def tmp_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / f".tmp-{key}-{os.getpid()}"

    def log_path(self, dataset: str, sample: str, stage: str) -> Path:
        return self.root / "logs" / dataset / sample / f"{stage}.log"

    def refs_path(self, dataset: str) -> Path:
        return self.root / "refs" / f"{dataset}.json"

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
        """Merge ``{sample: {stage: {"key", "parts"}}}`` into the dataset's refs (under a lock)."""
        with self.lock("refs", dataset):
            refs = self.read_refs(dataset)
            for sample, stages in entries.items():
                refs.setdefault(sample, {}).update(stages)
            write_json(self.refs_path(dataset), refs)

    def referenced(self) -> set[tuple[str, str]]:
        out: set[tuple[str, str]] = set()
        for p in (self.root / "refs").glob("*.json"):
            try:
                refs = json.loads(p.read_text())
            except ValueError:
                continue
            for stages in refs.values():
                for st, ent in stages.items():
                    out.add((st, ent["key"]))
        return out

    def entries(self) -> Iterator[tuple[str, str, Path]]:
        """Every committed or partial artifact folder: (stage, key-or-tmp-name, path)."""
        if not self.root.is_dir():
            return
        for sd in sorted(self.root.iterdir()):
            if not sd.is_dir() or sd.name in ("refs", "logs", "reports"):
                continue
            for ad in sorted(sd.iterdir()):
                if ad.is_dir() and ad.name != ".locks":
                    yield sd.name, ad.name, ad

    def gc(self, dry_run: bool = False) -> list[Path]:
        """Drop artifact folders no ref names, and partial folders nobody is writing."""
        keep = self.referenced()
        dropped = []
        for stage, name, path in list(self.entries()):
            if name.startswith(".tmp-"):
                key = name[5:].rsplit("-", 1)[0]
                lockf = self.root / stage / ".locks" / f"{key}.lock"
                lockf.parent.mkdir(parents=True, exist_ok=True)
                with open(lockf, "a+") as f:
                    try:
                        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:
                        continue  # being written right now
                    if not dry_run:
                        shutil.rmtree(path, ignore_errors=True)
                    fcntl.flock(f, fcntl.LOCK_UN)
                dropped.append(path)
            elif (stage, name) not in keep:
                if not dry_run:
                    shutil.rmtree(path, ignore_errors=True)
                dropped.append(path)
        return dropped
