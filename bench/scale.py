"""Scaling: the local executor against Dask on one machine, and a projection to more workers.

The bundled people (``synthetic``) in quick mode (``complete.variants=ours``,
``evaluate.variants=ours``, no previews, no pictures), each run from a cold temporary cache
(``--cache``), in one invocation so that all runs see the same machine::

    local W=2           python -m pipeline run synthetic -j 2                       (the default executor)
    dask  W=2           ... --executor local-cluster -j 2 (a LocalCluster, 2 workers)
    local W=1           ... -j 1                                   (the check of the projection)

Every task gets the same BLAS threads in every run (cores // 2, as ``-j 2`` gives), so the
per-task times of one run predict the others. The runs go through the library calls the CLI
makes (plan, lease, :func:`pipeline.runner.run_plan`), so each task's time as the executor saw
it (process start to artifact renamed) is known beside the stage's own ``wall_s`` in its
``meta.json``; the report is not built (it is not a task).

The projection (:func:`project`) replays the executors' rule on the measured times: W workers,
each sample a chain of tasks (every stage reads the one before), whenever a worker is free it
starts the earliest-listed ready task; a task lasts its ``meta.json`` ``wall_s`` plus the mean
per-task overhead of the run (executor time minus ``wall_s``: process start, imports, hashing
the outputs, the rename). Its prediction for the measured (N, W) is checked against the
measurement, and the table goes on with the per-stage means for more samples and workers
(a cluster of W machines like this one, each running one task; the shared file system assumed
as fast as the local disk).

    nice -n 10 .venv/bin/python -m bench.scale [--samples 8] [--no-w1]

Writes ``bench/results/scale.json``. The machine's load average is recorded before and after
every run: on a shared machine the numbers move with it.
"""
from __future__ import annotations

import os

_THREADS = str(max(1, (os.cpu_count() or 1) // 2))
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = _THREADS  # before numpy: the tasks forked by the local executor inherit it

import argparse  # noqa: E402
import heapq  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Sequence  # noqa: E402

from bench.common import print_table, write_results  # noqa: E402

QUICK = ("complete.variants=ours", "evaluate.variants=ours", "complete.preview=false", "evaluate.pictures=false")
PROJECT_N = (8, 50, 450)
PROJECT_W = (1, 2, 8, 32)


def project(chains: Sequence[Sequence[float]], workers: int, overhead: float = 0.0) -> float:
    """Makespan of the samples' task chains on ``workers`` workers, by the executors' rule.

    Parameters
    ----------
    chains : sequence of sequence of float
        Per sample, the seconds of its tasks in stage order (each needs the previous one).
    workers : int
        Tasks that run at once (>= 1).
    overhead : float
        Seconds added to every task.

    Returns
    -------
    float
        When the last task ends; a worker that frees picks the earliest-listed sample whose
        next task is ready, else waits for the first to become ready.

    Examples
    --------
    >>> project([[1, 1], [1, 1]], 1), project([[1, 1], [1, 1]], 2), project([[3], [1], [1]], 2)
    (4.0, 2.0, 3.0)
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    nxt = [0] * len(chains)
    ready = [0.0] * len(chains)
    free = [0.0] * workers
    heapq.heapify(free)
    left = sum(len(c) for c in chains)
    while left:
        now = heapq.heappop(free)
        todo = [s for s in range(len(chains)) if nxt[s] < len(chains[s])]
        startable = [s for s in todo if ready[s] <= now]
        if not startable:
            heapq.heappush(free, min(ready[s] for s in todo))
            continue
        s = startable[0]
        ready[s] = now + float(chains[s][nxt[s]]) + overhead
        nxt[s] += 1
        left -= 1
        heapq.heappush(free, ready[s])
    return float(max(ready, default=0.0))


def load() -> list[float]:
    """The 1, 5 and 15 minute load averages."""
    return [round(x, 2) for x in os.getloadavg()]


def run_once(executor: str, workers: int, samples: int, root: Path) -> dict[str, Any]:
    """One cold run of the first ``samples`` people into a fresh cache under ``root``.

    Returns
    -------
    dict
        ``seconds`` (the tasks, from the first start to the last rename), ``startup_s`` (the
        LocalCluster), ``tasks``: per task its stage, sample, executor seconds and meta.json
        ``wall_s``; the load average before and after.
    """
    from data.adapters import open_dataset
    from pipeline.cache import Cache
    from pipeline.config import load_config
    from pipeline.keys import ROOT
    from pipeline.runner import make_plan, run_plan
    from pipeline.stage import load_stages

    stages = load_stages()
    params = load_config(stages, ROOT / "params.yaml", list(QUICK))
    adapter = open_dataset("synthetic")
    people = adapter.samples()[:samples]
    cache = Cache(root / f"cache-{executor}-{workers}")
    plan = make_plan(stages, params, people, cache, adapter.name)
    before = load()
    startup = 0.0
    if executor == "local":
        t0 = time.perf_counter()
        res = run_plan(plan, stages, params, cache, jobs=workers)
        seconds = time.perf_counter() - t0
    else:
        from pipeline.dask_executor import DaskOptions, dask_client, dask_execute

        t0 = time.perf_counter()
        with dask_client(DaskOptions(scheduler=None, workers=workers, task_threads=int(_THREADS))) as client:
            startup = time.perf_counter() - t0
            t1 = time.perf_counter()
            res = run_plan(plan, stages, params, cache, execute=dask_execute(client, int(_THREADS)))
            seconds = time.perf_counter() - t1
    if res.failed:
        raise SystemExit(f"{executor} W={workers}: {len(res.failed)} task(s) failed: "
                         + "; ".join(f"{t.id}: {t.error}" for t in res.failed[:3]))
    tasks = []
    for t in plan.tasks.values():
        meta = json.loads((cache.artifact(t.stage, t.key) / "meta.json").read_text())
        tasks.append({"stage": t.stage, "sample": t.sample.name, "executor_s": t.wall_s, "wall_s": meta["wall_s"]})
    shutil.rmtree(cache.root, ignore_errors=True)
    return {"executor": executor, "workers": workers, "samples": len(people), "seconds": seconds,
            "startup_s": startup, "tasks": tasks, "load_before": before, "load_after": load()}


def chains_of(run: dict[str, Any], stage_order: Sequence[str]) -> list[list[float]]:
    """Per sample (in plan order) the meta.json ``wall_s`` of its tasks in stage order."""
    by: dict[str, dict[str, float]] = {}
    for t in run["tasks"]:
        by.setdefault(t["sample"], {})[t["stage"]] = float(t["wall_s"])
    return [[by[s][st] for st in stage_order if st in by[s]] for s in by]


def overhead_of(run: dict[str, Any]) -> float:
    """Mean executor seconds minus stage seconds per task (process start, imports, commit)."""
    d = [float(t["executor_s"]) - float(t["wall_s"]) for t in run["tasks"]]
    return sum(d) / max(1, len(d))


def _label(run: dict[str, Any]) -> str:
    return f"{run['executor']} W={run['workers']}"


def summarize(runs: list[dict[str, Any]], order: Sequence[str]) -> tuple[list[dict], list[dict], list[dict], dict]:
    """The three tables of the benchmark from its runs (the first is local W=2).

    Returns
    -------
    (measured, checks, projections, extra)
        ``measured``: one record per run; ``checks``: the projection of every measured run from
        the task times of each local run (basis), with its error; ``projections``: N samples on
        W workers from the per-stage means of the basis with one task per worker (local W=1
        when it ran: no second task of ours on the same cores); ``extra``: the per-stage means,
        overheads and the slow-down of a task when two run at once here.
    """
    base = runs[0]
    measured = [{"case": f"{r['samples']} people", "method": _label(r), "seconds": round(r["seconds"], 1),
                 "startup_s": round(r["startup_s"], 1), "vs_local_W2": round(r["seconds"] / base["seconds"], 3),
                 "overhead_per_task_s": round(overhead_of(r), 2), "load_before": r["load_before"],
                 "load_after": r["load_after"]} for r in runs]
    bases = [r for r in runs if r["executor"] == "local"]
    checks = []
    for b in bases:
        chains = chains_of(b, order)
        for r in runs:
            predicted = project(chains, r["workers"], overhead_of(b))
            checks.append({"case": f"{r['samples']} people", "method": f"{_label(r)} from {_label(b)}",
                           "seconds": round(r["seconds"], 1), "projected_s": round(predicted, 1),
                           "projection_error": round(predicted / r["seconds"] - 1.0, 3)})
    alone = min(bases, key=lambda r: r["workers"])
    chains = chains_of(alone, order)
    mean_chain = [sum(c[i] for c in chains) / len(chains) for i in range(len(chains[0]))]
    over = overhead_of(alone)
    projections = []
    for n in PROJECT_N:
        for w in PROJECT_W:
            t = project([mean_chain] * n, w, over)
            projections.append({"case": f"{n} samples", "method": f"W={w} from {_label(alone)}",
                                "seconds": round(t, 1), "hours": round(t / 3600.0, 2)})
    walls = {_label(r): sum(float(t["wall_s"]) for t in r["tasks"]) for r in bases}
    extra = {"stage_means_s": dict(zip(order, mean_chain)), "projection_basis": _label(alone),
             "overhead_per_task_s": {_label(r): overhead_of(r) for r in runs},
             "task_seconds_total": walls, "sample_seconds": sum(mean_chain)}
    if len(bases) > 1:
        extra["slowdown_two_at_once"] = walls[_label(base)] / walls[_label(alone)]
    return measured, checks, projections, extra


def report(runs: list[dict[str, Any]], order: Sequence[str]) -> None:
    """Print the tables and write ``bench/results/scale.json``."""
    measured, checks, projections, extra = summarize(runs, order)
    print_table(measured, ["case", "method", "seconds", "startup_s", "vs_local_W2", "overhead_per_task_s",
                           "load_before", "load_after"],
                title=f"measured runs (BLAS threads per task: {_THREADS})")
    print_table(checks, ["case", "method", "seconds", "projected_s", "projection_error"],
                title="the projection checked: each run replayed from one local run's meta.json wall_s + overhead")
    slow = extra.get("slowdown_two_at_once")
    print_table(projections, ["case", "method", "seconds", "hours"],
                title=f"projected: W workers each running one task like {extra['projection_basis']} here "
                      f"(one sample = {extra['sample_seconds']:.1f} s of tasks)"
                      + (f"; two tasks at once on this machine took {slow:.2f}x the task time" if slow else ""))
    write_results("scale", measured + checks + projections,
                  {**extra, "threads_per_task": int(_THREADS), "runs": runs, "quick": list(QUICK)})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=8, help="how many of the bundled people (default 8)")
    ap.add_argument("--no-w1", action="store_true", help="skip the W=1 run (the projection is then unchecked)")
    ap.add_argument("--from-json", type=Path, default=None,
                    help="print the tables again from the runs of an earlier scale.json (runs nothing)")
    args = ap.parse_args()
    from pipeline.stage import load_stages

    order = list(load_stages())
    if args.from_json is not None:
        report(json.loads(args.from_json.read_text())["runs"], order)
        return
    root = Path(tempfile.mkdtemp(prefix="spectral-scale-"))
    runs = []
    try:
        plan = [("local", 2), ("dask", 2)] + ([] if args.no_w1 else [("local", 1)])
        for executor, w in plan:
            print(f"== {executor} W={w}: {args.samples} people, quick mode, load {load()}", flush=True)
            runs.append(run_once(executor, w, args.samples, root))
            print(f"   {runs[-1]['seconds']:.1f} s", flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    report(runs, order)


if __name__ == "__main__":
    main()
