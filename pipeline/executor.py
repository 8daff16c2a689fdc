"""Local parallel executor: one forked process per task, ``jobs`` at a time.

Each task runs in its own process, so a crash (or SIGKILL) takes only that task down, and its
peak memory is its own. Inside the child::

    lock(stage, key)                       # a second run waits here, then finds the artifact
      artifact exists? -> "cached"
      remove .tmp-<key>-* left by killed attempts
      run the stage into cache/<stage>/.tmp-<key>-<pid>/   (stdout/stderr -> the task's log)
      check the declared outputs, write meta.json, copy the log in
      rename .tmp-<key>-<pid> -> <key>     # the artifact appears complete or not at all
"""
from __future__ import annotations

import multiprocessing as mp
import os
import platform
import resource
import shutil
import sys
import time
import traceback
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Callable, Mapping

from .cache import Cache
from .config import params_dict
from .errors import PipelineError
from .io import write_json
from .stage import Inputs, Stage

_LIBS = ("numpy", "scipy", "trimesh", "embreex", "OpenEXR", "cv2", "pymeshlab", "pyvista", "vtk",
         "robust_laplacian", "pyamg", "manifold3d", "torch")


def library_versions() -> dict[str, str]:
    """Versions of the libraries this process has imported (only those)."""
    out = {"python": platform.python_version()}
    for name in _LIBS:
        mod = sys.modules.get(name)
        if mod is not None:
            out[name] = str(getattr(mod, "__version__", getattr(mod, "VERSION", "?")))
    return out


def _missing_outputs(stage: Stage, out: Path) -> list[str]:
    """Declared outputs not written; a name ending in ``?`` is optional, globs need one match."""
    missing = []
    for name in stage.outputs:
        if name.endswith("?"):
            continue
        if any(c in name for c in "*[") and not list(out.glob(name)):
            missing.append(name)
        elif not any(c in name for c in "*[") and not (out / name).exists():
            missing.append(name)
    return missing


def _child(stage: Stage, params: Any, task_id: str, key: str, sample: Any, dirs: Mapping[str, Path],
           parts: dict, cache_root: str, log_path: str, conn: Any) -> None:
    """Body of the task process; sends one (state, payload) message back."""
    cache = Cache(cache_root)
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    log = open(log_path, "w", buffering=1)
    os.dup2(log.fileno(), 1)
    os.dup2(log.fileno(), 2)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    print(f"[{time.strftime('%H:%M:%S')}] task {task_id} key {key} pid {os.getpid()}", flush=True)
    try:
        with cache.lock(stage.name, key):
            if cache.exists(stage.name, key) and parts.get("_force") is None:
                print("artifact already made by another run", flush=True)
                conn.send(("cached", {}))
                return
            n = cache.clear_partials(stage.name, key)
            if n:
                print(f"removed {n} partial folder(s) left by an interrupted attempt", flush=True)
            tmp = cache.tmp_dir(stage.name, key)
            tmp.mkdir(parents=True)
            t0 = time.perf_counter()
            stage.run(Inputs(sample, dict(dirs)), params, tmp)
            wall = time.perf_counter() - t0
            missing = _missing_outputs(stage, tmp)
            if missing:
                raise PipelineError(f"stage {stage.name} did not write its declared outputs {missing}")
            peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
            clean_parts = {k: v for k, v in parts.items() if not k.startswith("_")}
            meta = {"stage": stage.name, "sample": sample.name, "dataset": sample.dataset, "key": key,
                    "key_parts": clean_parts, "params": params_dict(params),
                    "inputs": {k: str(v) for k, v in dirs.items()}, "libraries": library_versions(),
                    "wall_s": round(wall, 4), "peak_mb": round(peak_mb, 1),
                    "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "host": platform.node()}
            print(f"[{time.strftime('%H:%M:%S')}] done in {wall:.2f} s, peak {peak_mb:.0f} MB", flush=True)
            sys.stdout.flush()
            shutil.copyfile(log_path, tmp / "log.txt")
            write_json(tmp / "meta.json", meta)
            cache.commit(tmp, stage.name, key)
        conn.send(("done", {"wall_s": wall, "peak_mb": peak_mb}))
    except BaseException as exc:  # report everything, including KeyboardInterrupt
        traceback.print_exc()
        tmp = cache.tmp_dir(stage.name, key)
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        sys.stdout.flush()
        sys.stderr.flush()
        msg = str(exc) if isinstance(exc, PipelineError) else f"{type(exc).__name__}: {exc}"
        try:
            conn.send(("failed", {"error": msg}))
        except (BrokenPipeError, OSError):
            pass
    finally:
        log.flush()


def execute_tasks(plan: Any, stages: Mapping[str, Stage], params: Mapping[str, Any], cache: Cache, jobs: int = 1,
                  progress: Callable[[Any, Any], None] | None = None) -> list[Any]:
    """Run every stale task of ``plan`` respecting per-sample dependencies; returns the tasks run."""
    ctx = mp.get_context("fork")
    todo = [t for t in plan.tasks.values() if not t.fresh]
    for t in todo:
        t.state = "pending"
    by_id = {(t.sample.name, t.stage): t for t in plan.tasks.values()}
    running: dict[Any, tuple[Any, Any, Any]] = {}  # sentinel -> (proc, conn, task)
    ran: list[Any] = []
    jobs = max(1, int(jobs))

    def dep_state(t: Any) -> str:
        states = [by_id[(t.sample.name, d)] for d in t.deps if (t.sample.name, d) in by_id]
        if any(d.state in ("failed", "skipped") for d in states):
            return "blocked"
        if all(d.fresh or d.state in ("done", "cached") for d in states):
            return "ready"
        return "wait"

    def start(t: Any) -> None:
        dirs = {d: cache.artifact(d, by_id[(t.sample.name, d)].key) for d in t.deps}
        log_path = cache.log_path(plan.dataset, t.sample.name, t.stage)
        t.log = str(log_path)
        parts = dict(t.parts)
        if t.reason == "forced":
            parts["_force"] = True
        parent, child = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_child, args=(stages[t.stage], params[t.stage], t.id, t.key, t.sample, dirs,
                                             parts, str(cache.root), str(log_path), child), daemon=False)
        p.start()
        child.close()
        t.state = "running"
        t._t0 = time.perf_counter()
        running[p.sentinel] = (p, parent, t)
        ran.append(t)

    try:
        while True:
            progressed = False
            for t in todo:
                if t.state != "pending":
                    continue
                ds = dep_state(t)
                if ds == "blocked":
                    t.state = "skipped"
                    bad = [d for d in t.deps if by_id[(t.sample.name, d)].state in ("failed", "skipped")]
                    t.error = f"skipped: upstream {', '.join(bad)} failed"
                    progressed = True
                    if progress:
                        progress(plan, t)
                elif ds == "ready" and len(running) < jobs:
                    start(t)
                    progressed = True
                    if progress:
                        progress(plan, t)
            if not running:
                if progressed:
                    continue
                break
            for s in wait(list(running)):
                p, conn, t = running.pop(s)
                msg = None
                try:
                    if conn.poll():
                        msg = conn.recv()
                except (EOFError, OSError):
                    msg = None
                p.join()
                conn.close()
                t.wall_s = time.perf_counter() - t._t0
                if msg is None:
                    t.state = "failed"
                    t.error = f"worker process died (exit code {p.exitcode})"
                else:
                    t.state = msg[0]
                    t.error = msg[1].get("error", "")
                if progress:
                    progress(plan, t)
    except KeyboardInterrupt:
        for p, _, t in running.values():
            p.terminate()
            t.state = "failed"
            t.error = "interrupted"
        for p, _, _ in running.values():
            p.join()
        raise
    return ran
