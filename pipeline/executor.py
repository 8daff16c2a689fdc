"""Local parallel executor: one forked process per task, ``jobs`` at a time.

Each task runs in its own process, so a crash (or SIGKILL) takes only that task down, and its
peak memory is its own. Inside the child (its stdout/stderr go to the task's log, never to the
terminal)::

    lock(stage, key)                       # a second run waits here, then finds the artifact
      artifact exists? -> record the ref, "cached"
      remove .tmp-<key>-* left by killed attempts
      run the stage into cache/<stage>/.tmp-<key>-<pid>/
      check the declared outputs; size + sha256 of every file -> meta.json["outputs"]
      -- SIGINT/SIGTERM blocked from here on --
      write meta.json, record the ref in refs/<dataset>.json
      rename .tmp-<key>-<pid> -> <key>     # the artifact appears complete or not at all

The ref is written before the rename: a kill between the two leaves a ref to a missing key
(harmless: the task reruns), never a visible artifact no ref names.

Signals. SIGINT or SIGTERM to the parent raise :class:`Interrupted` there (once the CLI has
installed :func:`stop_on_signals`): the parent ignores further ones, sends SIGTERM to every
running worker, waits up to ``GRACE_S`` seconds, SIGKILLs the rest, removes their temporary
folders and re-raises; the CLI prints one line and exits 128 + the signal. A worker that gets
the signal itself (Ctrl-C reaches the whole foreground process group) removes its temporary
folder and exits. A worker whose parent dies (SIGKILL) gets SIGTERM (Linux PR_SET_PDEATHSIG).

Environment faults. A task failing on a full disk, an exceeded quota or a read-only file system
sets ``plan.fault``: no further task starts (they would all fail the same way), the running
ones finish, finished work stays.

The scheduling rules (:func:`dep_state`, :func:`skip`, :func:`record_outcome`) and the child
body (:func:`_child`, :func:`_build`) are shared with :mod:`pipeline.dask_executor`, which runs
the same child in a process on a Dask worker.
"""
from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import platform
import resource
import shutil
import signal
import sys
import time
import traceback
from contextlib import contextmanager
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from .cache import Cache, environment_fault, output_records, write_json_atomic
from .config import params_dict
from .errors import PipelineError
from .stage import Inputs, Stage

_LIBS = ("numpy", "scipy", "trimesh", "embreex", "OpenEXR", "cv2", "pymeshlab", "pyvista", "vtk",
         "robust_laplacian", "pyamg", "manifold3d", "torch")
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
GRACE_S = 3.0  # how long stopped workers get to clean up before SIGKILL
TICK_S = 1.0   # the executor calls progress(plan, None) at least this often while tasks run
WORKER_ENV = "SPECTRAL_WORKER"  # set by a remote executor: meta.json["worker"] names who built it


class Interrupted(BaseException):
    """SIGINT or SIGTERM reached this process (a BaseException, like KeyboardInterrupt, so no
    ``except Exception`` swallows it).

    Attributes
    ----------
    signum : int
        The signal; the CLI exits with 128 + signum (130 for SIGINT, 143 for SIGTERM).
    detail : str
        What the executor stopped, for the one line the CLI prints.
    """

    def __init__(self, signum: int, detail: str = ""):
        super().__init__(signum, detail)
        self.signum = signum
        self.detail = detail

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


def _raise_interrupted(signum: int, frame: Any) -> None:
    """Raise :class:`Interrupted` once: the stop signals are ignored from here on, so one that
    was already on its way (the terminal's SIGINT, then the parent's SIGTERM) cannot raise a
    second time inside the clean-up."""
    ignore_stop_signals()
    raise Interrupted(signum)


def _swallow(signum: int, frame: Any) -> None:
    """A handler that does nothing (unlike SIG_IGN, also for a signal already pending in
    Python, which would otherwise print "Signal 15 ignored due to race condition")."""


def ignore_stop_signals() -> None:
    """From now on SIGINT and SIGTERM change nothing in this process."""
    for s in STOP_SIGNALS:
        signal.signal(s, _swallow)


def stop_on_signals() -> dict[int, Any]:
    """Make SIGINT and SIGTERM raise :class:`Interrupted` in this process; returns the previous
    handlers (give them back with :func:`restore_signals`)."""
    return {s: signal.signal(s, _raise_interrupted) for s in STOP_SIGNALS}


def restore_signals(old: Mapping[int, Any]) -> None:
    for s, h in old.items():
        signal.signal(s, h)


@contextmanager
def _signals_blocked() -> Iterator[None]:
    """Hold SIGINT/SIGTERM back (they are delivered when the block ends)."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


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


# ----------------------------------------------------------------------------- the child
def _say(text: str) -> None:
    """One line to the task's log; a log that cannot be written (a full disk) is not an error."""
    try:
        print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)
    except (OSError, ValueError):
        pass


def _redirect_output(log_path: str) -> None:
    """stdout/stderr -> /dev/null, then -> the task's log (raises if the log cannot be made)."""
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    os.dup2(null, 2)
    os.close(null)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)


def _die_with_parent(parent_pid: int) -> None:
    """Ask the kernel for SIGTERM when the parent dies (Linux); already orphaned -> SIGTERM now."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


def _resident_mb() -> float | None:
    """This process's resident size now (Linux /proc; None elsewhere). At a task's start it is
    what the forked process shares with the runner (its imported modules), which the peak
    (``peak_mb``, the process's maximum resident size) includes."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


def _build(stage: Stage, params: Any, task: Any, dirs: Mapping[str, Path], cache: Cache, dataset: str,
           log_path: str) -> tuple[str, dict]:
    """The task proper, under its key lock; returns the message for the parent."""
    key, sample = task.key, task.sample
    ref = {sample.name: {stage.name: {"key": key, "parts": task.parts}}}
    with cache.lock(stage.name, key):
        if cache.exists(stage.name, key) and not task.replace:
            _say("artifact already made by another run")
            cache.update_refs(dataset, ref)
            return "cached", {}
        n = cache.clear_partials(stage.name, key)
        if n:
            _say(f"removed {n} partial folder(s) left by an interrupted attempt")
        tmp = cache.tmp_dir(stage.name, key)
        tmp.mkdir(parents=True)
        start_mb = _resident_mb()
        t0 = time.perf_counter()
        stage.run(Inputs(sample, dict(dirs)), params, tmp)
        wall = time.perf_counter() - t0
        missing = _missing_outputs(stage, tmp)
        if missing:
            raise PipelineError(f"stage {stage.name} did not write its declared outputs {missing}")
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        meta = {"stage": stage.name, "sample": sample.name, "dataset": sample.dataset, "key": key,
                "key_parts": task.parts, "params": params_dict(params),
                "inputs": {k: str(v) for k, v in dirs.items()}, "libraries": library_versions(),
                "wall_s": round(wall, 4), "peak_mb": round(peak_mb, 1),
                "start_mb": None if start_mb is None else round(start_mb, 1),
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "host": platform.node(),
                "worker": os.environ.get(WORKER_ENV, "local")}
        _say(f"done in {wall:.2f} s, peak {peak_mb:.0f} MB")
        shutil.copyfile(log_path, tmp / "log.txt")
        meta["outputs"] = output_records(tmp)
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)  # until this process ends
        write_json_atomic(tmp / "meta.json", meta)
        cache.update_refs(dataset, ref)
        cache.commit(tmp, stage.name, key)
    return "done", {"wall_s": wall, "peak_mb": peak_mb}


def _child(stage: Stage, params: Any, task: Any, dirs: Mapping[str, Path], cache_root: str, dataset: str,
           log_path: str, conn: Any, parent_pid: int) -> None:
    """Body of the task process (started with SIGINT/SIGTERM blocked); sends one
    (state, payload) message back: done | cached | failed | interrupted."""
    for s in STOP_SIGNALS:
        signal.signal(s, _raise_interrupted)
    cache = Cache(cache_root)
    try:
        _redirect_output(log_path)
        _say(f"task {task.id} key {task.key} pid {os.getpid()}")
        _die_with_parent(parent_pid)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        msg = _build(stage, params, task, dirs, cache, dataset, log_path)
    except BaseException as exc:  # everything, a signal included, ends as one message
        ignore_stop_signals()  # the clean-up below runs to its end
        if isinstance(exc, Interrupted):
            _say(f"interrupted by {exc.name}")
        else:
            try:
                traceback.print_exc()
                sys.stderr.flush()
            except (OSError, ValueError):
                pass
        shutil.rmtree(cache.tmp_dir(stage.name, task.key), ignore_errors=True)
        if isinstance(exc, Interrupted):
            msg = ("interrupted", {"error": f"interrupted by {exc.name}"})
        else:
            err = str(exc) if isinstance(exc, PipelineError) else f"{type(exc).__name__}: {exc}"
            msg = ("failed", {"error": err, "fault": environment_fault(exc)})
    try:
        conn.send(msg)
    except (BrokenPipeError, OSError):
        pass
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    sys.stdout = sys.stderr = open(os.devnull, "w")  # nothing left to flush at exit


# ----------------------------------------------------------------------------- scheduling rules
def dep_state(task: Any, by_id: Mapping[tuple[str, str], Any]) -> str:
    """Whether ``task`` can start, from the states of its upstream tasks of the same sample.

    Returns
    -------
    str
        ``"blocked"`` when an upstream task failed or was skipped, ``"ready"`` when every
        upstream task is fresh, done or cached, else ``"wait"``.
    """
    states = [by_id[(task.sample.name, d)] for d in task.deps if (task.sample.name, d) in by_id]
    if any(d.state in ("failed", "skipped") for d in states):
        return "blocked"
    if all(d.fresh or d.state in ("done", "cached") for d in states):
        return "ready"
    return "wait"


def skip(task: Any, by_id: Mapping[tuple[str, str], Any], fault: str) -> bool:
    """Mark a pending ``task`` skipped when an upstream task failed, or when the run has an
    environment ``fault`` and the task would start now; returns whether it was skipped."""
    ds = dep_state(task, by_id)
    if ds == "blocked":
        bad = [d for d in task.deps if by_id[(task.sample.name, d)].state in ("failed", "skipped")]
        task.state, task.error = "skipped", f"skipped: upstream {', '.join(bad)} failed"
        return True
    if fault and ds == "ready":
        task.state, task.error = "skipped", f"not started after {fault}"
        return True
    return False


def record_outcome(plan: Any, task: Any, msg: tuple[str, dict] | None, died: str) -> None:
    """Set ``task.state`` / ``task.error`` from the child's message (``None``: the child sent
    none, and ``died`` says how it ended); an environment fault becomes ``plan.fault``."""
    if msg is None:
        task.state, task.error = "failed", died
        return
    task.state = "failed" if msg[0] == "interrupted" else msg[0]
    task.error = msg[1].get("error", "")
    if msg[1].get("fault") and not plan.fault:
        plan.fault = f"{task.id}: {msg[1]['fault']}"


# ----------------------------------------------------------------------------- the parent
def receive(conn: Any) -> Any:
    """The worker's one message on ``conn``, or None when it died before sending it."""
    try:
        return conn.recv() if conn.poll() else None
    except (EOFError, OSError):
        return None


def dispatch(todo: list[Any], by_id: Mapping[tuple[str, str], Any], plan: Any, free: Callable[[], bool],
             start: Callable[[Any], None], progress: Callable | None) -> bool:
    """One pass over the pending tasks: settle the ones an upstream failure skips, start the
    ready ones while ``free()`` says a slot is left. True when any task changed state.

    Shared by the local and the Dask executors, so both skip and start in the same order.
    """
    progressed = False
    for t in todo:
        if t.state != "pending":
            continue
        if skip(t, by_id, plan.fault):
            progressed = True
        elif dep_state(t, by_id) == "ready" and free():
            start(t)
            progressed = True
        else:
            continue
        if progress:
            progress(plan, t)
    return progressed


def _stop_workers(running: Mapping[Any, tuple[Any, Any, Any]], cache: Cache) -> list[Any]:
    """:func:`_terminate` the workers with SIGINT/SIGTERM ignored meanwhile; returns the tasks
    that did not finish."""
    previous = {s: signal.signal(s, _swallow) for s in STOP_SIGNALS}  # a second Ctrl-C changes nothing
    try:
        return _terminate(running, cache)
    finally:
        for s, h in previous.items():
            if h not in (_raise_interrupted, _swallow):  # a library caller gets its handlers back
                signal.signal(s, h)


def _terminate(running: Mapping[Any, tuple[Any, Any, Any]], cache: Cache) -> list[Any]:
    """SIGTERM every worker, SIGKILL those still alive after GRACE_S, remove their temporary
    folders; a worker that finished meanwhile keeps its state."""
    for p, _, _ in running.values():
        try:
            os.kill(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + GRACE_S
    stopped = []
    for p, conn, t in running.values():
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join()
        msg = None
        try:
            if conn.poll():
                msg = conn.recv()
        except (EOFError, OSError):
            pass
        conn.close()
        shutil.rmtree(cache.tmp_dir(t.stage, t.key, pid=p.pid), ignore_errors=True)
        if msg is not None and msg[0] in ("done", "cached"):
            t.state = msg[0]
        else:
            t.state, t.error = "failed", "interrupted"
            stopped.append(t)
    return stopped


# modules slow enough to import (~1 s) that a run imports them in a process of its own, started
# before the plan is made, which then runs the first task whose stage preloads them
WARM_MODULES = ("torch",)


def _warm_main(modules: tuple[str, ...], conn: Any, runner_end: Any, parent_pid: int) -> None:
    """Body of a warm process (started with SIGINT/SIGTERM blocked): import ``modules``, then run
    the one task the runner sends (the arguments of :func:`_child`), or exit on None / a closed
    pipe (``runner_end``, the runner's end inherited by the fork, is closed first so that the
    runner's close reaches here as the end of the pipe)."""
    runner_end.close()
    _die_with_parent(parent_pid)
    for m in modules:
        _preload(m)
    try:
        msg = conn.recv()
    except (EOFError, OSError):
        msg = None
    if msg is None:
        os._exit(0)
    _child(*msg, conn, parent_pid)


class WarmProcess:
    """A forked process that imports ``modules`` while the runner plans, and then runs one task.

    :meth:`take` hands it a task (True when it took it; False when it has died, and the task is
    forked as usual); :meth:`close` ends it when no task needed it. ``used`` says whether it
    took one."""

    def __init__(self, modules: tuple[str, ...]):
        ctx = mp.get_context("fork")
        self.modules = frozenset(modules)
        self.conn, child = ctx.Pipe(duplex=True)
        self.used = False
        with _signals_blocked():  # the process starts blocked, as task processes do
            self.proc = ctx.Process(target=_warm_main, args=(tuple(modules), child, self.conn, os.getpid()),
                                    daemon=False)
            self.proc.start()
        child.close()

    def wants(self, modules: tuple[str, ...]) -> bool:
        """Whether a task preloading ``modules`` should run here."""
        return not self.used and bool(self.modules & set(modules)) and self.proc.is_alive()

    def take(self, args: tuple) -> bool:
        """Send one task (the arguments of :func:`_child` without the connection and the pid)."""
        if self.used:
            return False
        self.used = True
        try:
            with _signals_blocked():
                self.conn.send(args)
            return True
        except (BrokenPipeError, OSError, ValueError):
            return False

    def needed(self, stages: Mapping[str, Stage], params: Mapping[str, Any]) -> bool:
        """Whether some stage preloads one of this process's modules with these params."""
        return any(_preloaded(m, stages, params) for m in self.modules)

    def close(self) -> None:
        """End the process when it took no task, at once: it holds no file and no lock, and may
        still be importing (a run with nothing to do must not wait for torch)."""
        if not self.used:
            self.used = True
            self.conn.close()
            if self.proc.is_alive():
                self.proc.kill()
            self.proc.join()


def _preloaded(module: str, stages: Mapping[str, Stage], params: Mapping[str, Any]) -> bool:
    """Whether some stage preloads ``module`` with these params."""
    return any(module in st.modules_to_preload(params[n]) for n, st in stages.items())


def _importable(modules: tuple[str, ...]) -> list[str]:
    """Those of ``modules`` that are installed and that this process has not imported."""
    import importlib.util

    return [m for m in modules if m not in sys.modules and importlib.util.find_spec(m) is not None]


def start_warm(stages: Mapping[str, Stage], params: Mapping[str, Any],
               modules: tuple[str, ...] = WARM_MODULES) -> "WarmProcess | None":
    """A :class:`WarmProcess` for those of ``modules`` that some stage preloads with these params,
    that this process has not imported and that are installed; None when there are none."""
    want = [m for m in _importable(modules) if _preloaded(m, stages, params)]
    return WarmProcess(tuple(want)) if want else None


def start_warm_early(modules: tuple[str, ...] = WARM_MODULES) -> "WarmProcess | None":
    """A :class:`WarmProcess` for ``modules`` (installed, not imported here) started before the
    stages are even loaded, so that torch's import (seconds) overlaps the runner's own start
    (its imports and the plan) and not only the first tasks; the caller
    closes it at once when :meth:`WarmProcess.needed` says no stage wants it. None when there is
    nothing to import."""
    want = _importable(modules)
    return WarmProcess(tuple(want)) if want else None


def execute_tasks(plan: Any, stages: Mapping[str, Stage], params: Mapping[str, Any], cache: Cache, jobs: int = 1,
                  progress: Callable[[Any, Any], None] | None = None, tick_s: float = TICK_S,
                  warm: WarmProcess | None = None) -> list[Any]:
    """Run every stale task of ``plan`` respecting per-sample dependencies; returns the tasks
    run. Sets ``plan.fault`` on an environment fault; re-raises :class:`Interrupted` (and
    KeyboardInterrupt) after stopping the workers. ``progress(plan, task)`` is called on every
    event, and ``progress(plan, None)`` every ``tick_s`` seconds while tasks run."""
    ctx = mp.get_context("fork")
    todo = [t for t in plan.tasks.values() if not t.fresh]
    for t in todo:
        t.state = "pending"
    by_id = {(t.sample.name, t.stage): t for t in plan.tasks.values()}
    running: dict[Any, tuple[Any, Any, Any]] = {}  # sentinel -> (proc, conn, task)
    ran: list[Any] = []
    jobs = max(1, int(jobs))
    parent_pid = os.getpid()

    def start(t: Any) -> None:
        dirs = {d: cache.artifact(d, by_id[(t.sample.name, d)].key) for d in t.deps}
        log_path = cache.log_path(plan.dataset, t.sample.name, t.stage)
        t.log = str(log_path)
        if warm is not None and warm.wants(stages[t.stage].modules_to_preload(params[t.stage])):
            args = (stages[t.stage], params[t.stage], t, dirs, str(cache.root), plan.dataset, str(log_path))
            if warm.take(args):
                t.state = "running"
                t.started = time.perf_counter()
                running[warm.proc.sentinel] = (warm.proc, warm.conn, t)
                ran.append(t)
                preloads.extend(m for m in warm.modules if m not in preloads and m not in sys.modules
                                and any(m in stages[u.stage].modules_to_preload(params[u.stage])
                                        for u in todo if u.state == "pending"))
                return
        parent, child = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_child, args=(stages[t.stage], params[t.stage], t, dirs, str(cache.root),
                                             plan.dataset, str(log_path), child, parent_pid), daemon=False)
        with _signals_blocked():  # the child starts blocked; the parent registers it first
            p.start()
            child.close()
            t.state = "running"
            t.started = time.perf_counter()
            running[p.sentinel] = (p, parent, t)
            ran.append(t)

    def finish(p: Any, conn: Any, t: Any) -> None:
        msg = receive(conn)
        p.join()
        conn.close()
        t.wall_s = time.perf_counter() - t.started
        record_outcome(plan, t, msg, f"worker process died (exit code {p.exitcode})")

    preloads = _preload_queue(todo, stages, params, skip=warm.modules if warm is not None else frozenset())
    try:
        while True:
            progressed = dispatch(todo, by_id, plan, lambda: len(running) < jobs, start, progress)
            if not running:
                if progressed:
                    continue
                break
            while preloads:                 # the workers run: import what later tasks need,
                _preload(preloads.pop(0))   # one module at a time, until one of them ends
                if wait(list(running), timeout=0):
                    break
            ended = wait(list(running), timeout=tick_s)
            if not ended and progress:
                progress(plan, None)
            for s in ended:
                with _signals_blocked():
                    p, conn, t = running.pop(s)
                    finish(p, conn, t)
                    if progress:
                        progress(plan, t)
    except (Interrupted, KeyboardInterrupt) as exc:
        stopped = _stop_workers(running, cache)
        if isinstance(exc, Interrupted):
            exc.detail = stopped_detail(stopped, ran)
        raise
    return ran


def _preload_queue(todo: list[Any], stages: Mapping[str, Stage], params: Mapping[str, Any],
                   skip: frozenset = frozenset()) -> list[str]:
    """The modules the stale tasks' stages ask to preload (in task order, each once) that this
    process has not imported, but those in ``skip`` (a warm process imports them)."""
    out: list[str] = []
    for t in todo:
        for m in stages[t.stage].modules_to_preload(params[t.stage]):
            if m not in out and m not in sys.modules and m not in skip:
                out.append(m)
    return out


def _preload(module: str) -> None:
    """Import ``module`` here, in the runner, so that the tasks forked afterwards share it; a
    failure is left to the task that needs it to report (in its own log)."""
    try:
        importlib.import_module(module)
    except Exception:  # noqa: BLE001  (an optional speed-up: the task imports it again and says why)
        pass


def stopped_detail(stopped: list[Any], ran: list[Any]) -> str:
    """The CLI's line after a signal: which running tasks were stopped, how many were kept."""
    done = sum(t.state in ("done", "cached") for t in ran)
    ids = ", ".join(t.id for t in stopped[:4]) + (", ..." if len(stopped) > 4 else "")
    return (f"stopped {len(stopped)} running task(s)" + (f" ({ids})" if stopped else "")
            + f"; {done} task(s) finished in this run are kept in the cache")
