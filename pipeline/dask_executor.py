"""Dask executor: the tasks of a plan on a Dask ``distributed`` cluster (an optional dependency).

::

    python -m pipeline run DATASET --executor dask --scheduler tcp://HOST:8786 [--task-threads T]
    python -m pipeline run DATASET --executor local-cluster -j N      # a LocalCluster here

The run's own process (the client) plans, leases and schedules exactly as with the local
executor (:mod:`pipeline.executor`: the same rules for what is ready, skipped or stopped by a
fault); only where a task's process runs changes::

    client (python -m pipeline run)             scheduler            worker (dask worker)
      plan, lease, refs of the fresh tasks
      submit(run_remote, key="<stage>-<key>",  ----------------->   run_remote: a fresh Python
             resources={"threads": T})                                 python -m pipeline.dask_executor
                                                                        = executor._child: lock, build
      <------------------------------------  ("done" | ...)          into .tmp, refs, rename
      (the lease is held until every submitted task has ended)

- **The dask key is the cache key** (``<stage>-<cache key>``): the scheduler never runs one key
  twice, and two runs on one scheduler share a task instead of building it twice.
- **Threads as a resource.** Each task asks for ``threads=T`` of its worker's resources and its
  process runs with ``OMP_NUM_THREADS`` (OpenBLAS, MKL) ``= T``. Workers advertise their cores:
  ``dask worker tcp://HOST:8786 --nthreads C --resources threads=C``; a run whose workers offer
  no ``threads`` (or fewer than T) stops with an error saying so, instead of waiting forever.
- **One process per task**, started fresh (``sys.executable -m pipeline.dask_executor``, not
  forked from the multi-threaded worker) and given the task as a pickle on stdin. It runs the
  local executor's child body (:func:`pipeline.executor._child`) unchanged: key lock, temporary
  folder, per-task ref written before the rename, ``meta.json`` (with ``worker``: the worker's
  address), log under ``logs/``. A crash of the task is the task's failure, as locally.
- **Same code, same key.** Before building, the task process recomputes the task's key from
  what *it* sees (its stage code, its params with file-valued params hashed, the sample's files)
  and refuses to build when it differs from the client's: a worker with another checkout or
  without the data never writes an artifact under a key it does not match.
- **A worker that dies** (its task process gets SIGTERM through PR_SET_PDEATHSIG and removes
  its temporary folder; after SIGKILL of the whole group the folder stays) is restarted by its
  nanny, and the scheduler runs the task again elsewhere (``distributed.scheduler
  .allowed-failures`` times, then the task fails as "worker died"). The next attempt takes the
  key lock and removes what the dead one left: nothing partial becomes visible.
- **Stopping.** SIGINT/SIGTERM to the client cancels its running futures; each worker notices
  (the task turns ``cancelled``), SIGTERMs its task process, which cleans up; the client waits
  (up to ``GRACE_S`` + ``STOP_WAIT_S``) for their key locks before it gives its lease back. A
  client that dies releases its futures the same way, so no worker builds for a dead run.

The cache must be on a file system every worker sees, at the same path (README: "Running on
Dask"): atomic rename within a folder, and flock for the key locks, refs and leases.
"""
from __future__ import annotations

import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from .cache import Cache
from .errors import ConfigError
from .executor import (GRACE_S, STOP_SIGNALS, TICK_S, WORKER_ENV, Interrupted, _child, dispatch, receive,
                       record_outcome, stopped_detail)

THREADS = "threads"           # the worker resource a task asks for, one unit per BLAS thread
STOP_WAIT_S = 5.0             # beyond GRACE_S: how long a stopped run waits for remote tasks to end
POLL_S = 0.2                  # how often a worker checks its task process and the task's state
EXECUTORS = ("local", "local-cluster", "dask")


@dataclass(frozen=True)
class DaskOptions:
    """Where and how tasks run on Dask.

    Attributes
    ----------
    scheduler : str or None
        ``tcp://HOST:PORT`` of a running ``dask scheduler``; None starts a LocalCluster here.
    workers : int
        LocalCluster only: worker processes (``-j``), one task at a time each.
    task_threads : int
        BLAS threads of every task, the ``threads`` resource it asks for (>= 1).
    connect_timeout_s : float
        How long to wait for the scheduler and for the first worker.
    """

    scheduler: str | None = None
    workers: int = 2
    task_threads: int = 1
    connect_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        if self.scheduler is not None and not str(self.scheduler).startswith(("tcp://", "tls://", "inproc://")):
            raise ConfigError(f"--scheduler: expected tcp://HOST:PORT, got {self.scheduler!r}")
        if int(self.workers) < 1:
            raise ConfigError(f"-j: expected at least 1 worker, got {self.workers}")
        if int(self.task_threads) < 1:
            raise ConfigError(f"--task-threads: expected an integer >= 1, got {self.task_threads}")


def dask_key(task: Any) -> str:
    """The dask key of a task: ``<stage>-<cache key>`` (unique per artifact folder)."""
    return f"{task.stage}-{task.key}"


def worker_slots(workers: Mapping[str, Mapping[str, Any]], task_threads: int) -> int:
    """How many tasks of ``task_threads`` threads the workers can run at once.

    Parameters
    ----------
    workers : {address: info}
        ``client.scheduler_info()["workers"]``; ``info["resources"]["threads"]`` and
        ``info["nthreads"]`` bound each worker.
    task_threads : int

    Returns
    -------
    int
        Sum over the workers of ``min(nthreads, threads // task_threads)`` (0: none can).
    """
    n = 0
    for info in workers.values():
        offered = float((info.get("resources") or {}).get(THREADS, 0))
        n += min(int(info.get("nthreads", 1)), int(offered // task_threads))
    return n


def check_workers(workers: Mapping[str, Mapping[str, Any]], task_threads: int, where: str) -> None:
    """Raise ConfigError, naming the fix, when no worker can run a task of ``task_threads``."""
    if worker_slots(workers, task_threads) > 0:
        return
    offered = sorted({str((w.get("resources") or {}).get(THREADS, "none")) for w in workers.values()})
    raise ConfigError(f"{where}: no dask worker offers the resource threads={task_threads} a task asks for "
                      f"(workers offer threads={', '.join(offered) or 'none'}): start workers with "
                      f"`dask worker {where} --nthreads C --resources threads=C` (C = cores) or lower "
                      f"--task-threads")


# ----------------------------------------------------------------------------- the task's process
def task_payload(stage: Any, params: Any, task: Any, dirs: Mapping[str, Path], cache_root: str, dataset: str,
                 log_path: str) -> bytes:
    """The pickle a task process reads on stdin: the project root to import the stage from
    (when the worker has it too) and, pickled inside, what :func:`pipeline.executor._child`
    takes."""
    from .keys import ROOT

    body = pickle.dumps((stage, params, task, dict(dirs), cache_root, dataset, log_path))
    return pickle.dumps({"path": str(ROOT), "body": body})


def key_mismatch(stage: Any, params: Any, task: Any) -> str:
    """``""`` when the key recomputed here equals ``task.key``, else why it differs
    (``"code changed"``, ``"sample files changed"``: :func:`pipeline.runner.explain`)."""
    from .keys import key_parts, make_key
    from .runner import explain

    parts = key_parts(stage, params, dict(task.parts.get("inputs", {})), task.sample)
    if make_key(parts) == task.key:
        return ""
    return explain(parts, task.parts)


def _child_main(argv: list[str]) -> None:
    """``python -m pipeline.dask_executor FD WORKER_PID``: one task, its message to pipe FD."""
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)  # _child unblocks them itself
    conn = Connection(int(argv[0]), readable=False)
    outer = pickle.loads(sys.stdin.buffer.read())
    if Path(outer["path"]).is_dir() and outer["path"] not in sys.path:
        sys.path.insert(1, outer["path"])
    try:
        stage, params, task, dirs, cache_root, dataset, log_path = pickle.loads(outer["body"])
        why = key_mismatch(stage, params, task)
    except Exception as exc:  # an import error: the worker lacks the project or a stage module
        conn.send(("failed", {"error": f"the task could not be loaded on {os.environ.get(WORKER_ENV, '?')} "
                                       f"({type(exc).__name__}: {exc})"}))
        return
    if why:
        where = os.environ.get(WORKER_ENV, "?")
        conn.send(("failed", {"error": f"the key the worker {where} computes differs from the client's ({why}; "
                                       "worker -> client): install the same code, data and parameter files on "
                                       "every worker, and do not edit the code during a run"}))
        return
    _child(stage, params, task, dirs, cache_root, dataset, log_path, conn, int(argv[1]))


def _cancelled(key: str) -> bool:
    """Whether the client released ``key`` while this worker runs it (cancelled, or the client
    went away); False outside a worker."""
    try:
        from distributed import get_worker

        ts = get_worker().state.tasks.get(key)
    except (ImportError, ValueError, AttributeError):
        return False
    return ts is None or ts.state in ("cancelled", "released", "forgotten")


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM the task process (it removes its temporary folder), SIGKILL after GRACE_S."""
    try:
        proc.terminate()
        proc.wait(GRACE_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    except ProcessLookupError:
        pass


def run_remote(payload: bytes, key: str, stage: str, cache_key: str, cache_root: str, threads: int) -> tuple[str, dict]:
    """Body of a dask task: run the task in a fresh process, return its (state, payload).

    Parameters
    ----------
    payload : bytes
        :func:`task_payload`.
    key : str
        The dask key (to notice a cancellation).
    stage, cache_key, cache_root : str
        Where the task's temporary folder is, to remove it when its process was killed.
    threads : int
        BLAS threads of the task process (``OMP_NUM_THREADS`` ...).

    Returns
    -------
    (state, dict)
        As the local child sends: ``done`` (``wall_s``, ``peak_mb``), ``cached``, ``failed``
        (``error``, ``fault``) or ``interrupted``.
    """
    try:
        from distributed import get_worker

        where = get_worker().address
    except (ImportError, ValueError):
        where = f"pid {os.getpid()}"
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads),
               MKL_NUM_THREADS=str(threads), **{WORKER_ENV: where})
    r, w = os.pipe()
    with tempfile.TemporaryFile() as err:
        try:
            proc = subprocess.Popen([sys.executable, "-m", "pipeline.dask_executor", str(w), str(os.getpid())],
                                    stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err, pass_fds=(w,),
                                    env=env)
        finally:
            os.close(w)
        conn = Connection(r, writable=False)
        try:
            proc.stdin.write(payload)
            proc.stdin.close()
        except BrokenPipeError:
            pass
        stopped = False
        while proc.poll() is None:
            try:
                proc.wait(POLL_S)
            except subprocess.TimeoutExpired:
                if _cancelled(key):
                    _stop(proc)
                    stopped = True
        msg = receive(conn)
        conn.close()
        if msg is None:
            err.seek(0)
            tail = err.read()[-600:].decode(errors="replace").strip()
            shutil.rmtree(Cache(cache_root).tmp_dir(stage, cache_key, pid=proc.pid), ignore_errors=True)
            how = f"signal {-proc.returncode}" if proc.returncode < 0 else f"exit code {proc.returncode}"
            msg = ("interrupted" if stopped else "failed",
                   {"error": f"task process on {where} died ({how})" + (f": {tail}" if tail else "")})
    return msg


# ----------------------------------------------------------------------------- the client
@contextmanager
def dask_client(options: DaskOptions) -> Iterator[Any]:
    """A connected ``distributed.Client`` with at least one worker able to run a task; a
    LocalCluster on 127.0.0.1 (``options.workers`` workers of ``threads=task_threads``) when
    ``options.scheduler`` is None. Closed (and the cluster shut down) on exit.

    Raises ConfigError when dask is not installed, the scheduler cannot be reached, or no
    worker offers the ``threads`` a task asks for.
    """
    try:
        import distributed
    except ImportError:
        raise ConfigError("--executor dask / local-cluster needs dask[distributed]: "
                          "pip install -e '.[dask]'") from None
    import logging

    where = options.scheduler or "local-cluster"
    cluster = None
    try:
        if options.scheduler is None:
            cluster = distributed.LocalCluster(
                n_workers=int(options.workers), threads_per_worker=1, processes=True, host="127.0.0.1",
                scheduler_port=0, dashboard_address=None, worker_dashboard_address=None,
                resources={THREADS: int(options.task_threads)}, silence_logs=logging.ERROR)
            client = distributed.Client(cluster, set_as_default=False)
        else:
            client = distributed.Client(options.scheduler, timeout=options.connect_timeout_s, set_as_default=False)
    except OSError as exc:  # TimeoutError included
        if cluster is not None:
            cluster.close()
        raise ConfigError(f"--scheduler {where}: cannot connect ({type(exc).__name__}: {exc})") from None
    try:
        try:
            client.wait_for_workers(1, timeout=options.connect_timeout_s)
        except TimeoutError:
            raise ConfigError(f"{where}: no dask worker joined within {options.connect_timeout_s:.0f} s: start one "
                              f"with `dask worker {where} --nthreads C --resources threads=C`") from None
        check_workers(client.scheduler_info(n_workers=-1)["workers"], options.task_threads, where)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def future_error(fut: Any) -> str:
    """Why a future did not finish: the worker died (KilledWorker, after the scheduler's
    allowed failures), ``run_remote`` raised, or the future was cancelled / lost."""
    from distributed import KilledWorker

    if fut.status != "error":
        return f"dask future {fut.status}"
    exc = fut.exception()
    if isinstance(exc, KilledWorker):
        return f"the dask workers running it died ({exc})"
    return f"raised on the dask worker: {type(exc).__name__}: {exc}"


def _wait_for_locks(cache: Cache, tasks: list[Any], seconds: float) -> None:
    """Wait up to ``seconds`` until nobody holds the key locks of ``tasks`` (their remote
    processes ended), then remove the temporary folders left under free locks."""
    from .cache import _try_lock

    deadline = time.monotonic() + seconds
    left = list(tasks)
    while left:
        still = []
        for t in left:
            lock = cache.root / t.stage / ".locks" / f"{t.key}.lock"
            with _try_lock(lock) as free:
                if free:
                    cache.clear_partials(t.stage, t.key)
                else:
                    still.append(t)
        left = still
        if not left or time.monotonic() > deadline:
            return
        time.sleep(0.1)


def execute_tasks_dask(plan: Any, stages: Mapping[str, Any], params: Mapping[str, Any], cache: Cache, client: Any,
                       task_threads: int = 1, progress: Callable[[Any, Any], None] | None = None,
                       tick_s: float = TICK_S) -> list[Any]:
    """Run every stale task of ``plan`` on the workers of ``client``; returns the tasks run.

    Same contract as :func:`pipeline.executor.execute_tasks`: per-sample dependencies, a
    failed task skips what depends on it, ``plan.fault`` stops new starts, ``progress`` is
    called on every event and every ``tick_s`` seconds, :class:`Interrupted` is re-raised after
    the running tasks were cancelled and have ended (or ``GRACE_S + STOP_WAIT_S`` passed).
    No more tasks are in flight than the workers have slots for (:func:`worker_slots`,
    refreshed every ``tick_s``), so a submitted task is a running one.
    """
    from distributed import wait as dask_wait

    todo = [t for t in plan.tasks.values() if not t.fresh]
    for t in todo:
        t.state = "pending"
    by_id = {(t.sample.name, t.stage): t for t in plan.tasks.values()}
    running: dict[Any, Any] = {}  # future -> task
    ran: list[Any] = []
    threads = int(task_threads)
    slots = max(1, worker_slots(client.scheduler_info(n_workers=-1)["workers"], threads))
    checked = time.monotonic()

    def start(t: Any) -> None:
        dirs = {d: cache.artifact(d, by_id[(t.sample.name, d)].key) for d in t.deps}
        log_path = cache.log_path(plan.dataset, t.sample.name, t.stage)
        t.log = str(log_path)
        payload = task_payload(stages[t.stage], params[t.stage], t, dirs, str(cache.root), plan.dataset, str(log_path))
        fut = client.submit(run_remote, payload, dask_key(t), t.stage, t.key, str(cache.root), threads,
                            key=dask_key(t), resources={THREADS: threads}, retries=0)
        t.state, t.started = "running", time.perf_counter()
        running[fut] = t
        ran.append(t)

    def finish(fut: Any, t: Any) -> None:
        msg, died = None, ""
        if fut.status == "finished":
            msg = fut.result()
        else:
            died = future_error(fut)
        t.wall_s = time.perf_counter() - t.started  # as locally: from the start to the message
        record_outcome(plan, t, msg, died)

    try:
        while True:
            if time.monotonic() - checked >= tick_s:
                slots = max(1, worker_slots(client.scheduler_info(n_workers=-1)["workers"], threads))
                checked = time.monotonic()
            progressed = dispatch(todo, by_id, plan, lambda: len(running) < slots, start, progress)
            if not running:
                if progressed:
                    continue
                break
            try:
                with client.as_current():  # distributed.wait asks for the current client
                    ended = dask_wait(list(running), timeout=tick_s, return_when="FIRST_COMPLETED").done
            except TimeoutError:
                ended = set()
            if not ended and progress:
                progress(plan, None)
            for fut in list(ended):
                t = running.pop(fut)
                finish(fut, t)
                if progress:
                    progress(plan, t)
    except (Interrupted, KeyboardInterrupt) as exc:
        stopped = list(running.values())
        previous = {s: signal.signal(s, lambda *a: None) for s in STOP_SIGNALS}
        try:
            client.cancel(list(running))
            _wait_for_locks(cache, stopped, GRACE_S + STOP_WAIT_S)
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
        for t in stopped:
            t.state, t.error = "failed", "interrupted"
        if isinstance(exc, Interrupted):
            exc.detail = stopped_detail(stopped, ran)
        raise
    return ran


def dask_execute(client: Any, task_threads: int, tick_s: float = TICK_S) -> Callable[..., list]:
    """An ``execute`` for :func:`pipeline.runner.run_plan` that runs on ``client``."""
    def execute(plan: Any, stages: Mapping[str, Any], params: Mapping[str, Any], cache: Cache,
                progress: Callable[[Any, Any], None] | None = None) -> list[Any]:
        return execute_tasks_dask(plan, stages, params, cache, client, task_threads=task_threads,
                                  progress=progress, tick_s=tick_s)
    return execute


if __name__ == "__main__":
    _child_main(sys.argv[1:])
