"""Command line: ``python -m pipeline {run,status,show,gc,manifest,export,dvc,params} ...``.

::

    python -m pipeline run DATASET [--until STAGE] [--only SAMPLE ...] [--force STAGE]
                                   [--dry-run] [--verify] [-j N] [--set STAGE.KEY=VALUE ...]
                                   [--executor local|local-cluster|dask] [--scheduler tcp://HOST:PORT]
                                   [--task-threads T] [--status-every S]
    python -m pipeline status DATASET [--verify]  fresh / stale (and why) per stage and sample
    python -m pipeline show DATASET SAMPLE   "stage/artifact<TAB>absolute path", one per line
    python -m pipeline gc [--dry-run]        drop cache entries no ref and no live run names
    python -m pipeline dvc                   print the dvc.yaml generated from the registry
    python -m pipeline export DATASET DIR    the report's metrics.json and per-metric CSVs -> DIR (dvc.yaml)
    python -m pipeline params                print every stage's default parameters

Exit codes: 0 ok; 1 a task failed (run) or an artifact is damaged (status --verify); 2 a usage,
config, input or cache error (one line on stderr: not writable, full, ``--cache`` a file, ...);
130 / 143 interrupted by SIGINT / SIGTERM (one line; workers stopped, no temporary folder left).
``--verify`` checks every fresh artifact's files against the sizes and sha256 in its meta.json:
``status --verify`` reports a damaged one as stale with the reason, ``run --verify`` rebuilds
it (a plain ``run`` trusts the cache, as a plain ``status`` does, and stays fast).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any, Sequence

from .cache import Cache, CacheError, os_reason, swap_into_place
from .config import load_config, write_defaults
from .errors import ConfigError, PipelineError
from .dask_executor import EXECUTORS, DaskOptions
from .executor import Interrupted, ignore_stop_signals, restore_signals, stop_on_signals
from .keys import ROOT
from .progress import STATUS_EVERY_S, Progress
from .runner import Plan, artifact_dirs, make_plan, run_plan, verify_plan
from .stage import load_stages


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default=None,
                   help="config file; must exist (default: params.yaml when present, else the defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="STAGE.KEY=VALUE",
                   help="override one parameter (repeatable)")
    p.add_argument("--cache", default=os.environ.get("SPECTRAL_CACHE", str(ROOT / "cache")),
                   help="cache folder (default: cache/, or $SPECTRAL_CACHE)")
    p.add_argument("--reports", default=os.environ.get("SPECTRAL_REPORTS", str(ROOT / "reports")),
                   help="where dataset reports go (default: reports/, or $SPECTRAL_REPORTS)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the stale stages of a dataset")
    r.add_argument("dataset")
    r.add_argument("--until", help="stop after this stage")
    r.add_argument("--only", nargs="+", default=None, metavar="SAMPLE", help="only these samples")
    r.add_argument("--force", action="append", default=[], metavar="STAGE",
                   help="rerun this stage (and what follows) even if fresh")
    r.add_argument("--dry-run", action="store_true", help="list what would run, run nothing")
    r.add_argument("--verify", action="store_true",
                   help="check fresh artifacts against their recorded sha256 first; rebuild damaged ones")
    r.add_argument("-j", "--jobs", type=int, default=1,
                   help="parallel task processes (local), or LocalCluster workers (local-cluster)")
    r.add_argument("--executor", choices=EXECUTORS, default=os.environ.get("SPECTRAL_EXECUTOR", "local"),
                   help="where tasks run: local processes (default, or $SPECTRAL_EXECUTOR), a Dask LocalCluster "
                        "here, or the Dask cluster of --scheduler (needs the [dask] extra)")
    r.add_argument("--scheduler", default=os.environ.get("SPECTRAL_SCHEDULER"), metavar="tcp://HOST:PORT",
                   help="the `dask scheduler` of --executor dask (default: $SPECTRAL_SCHEDULER)")
    r.add_argument("--task-threads", type=int, default=None, metavar="T",
                   help="dask: BLAS threads of each task, the `threads` resource it asks of a worker "
                        "(default 1; local-cluster: cores // -j)")
    r.add_argument("--status-every", type=float, default=STATUS_EVERY_S, metavar="S",
                   help="when stderr is not a terminal: a status line every S seconds while tasks run "
                        f"(0: none; default {STATUS_EVERY_S:g})")
    _common(r)
    s = sub.add_parser("status", help="fresh / stale per stage and sample")
    s.add_argument("dataset")
    s.add_argument("--until")
    s.add_argument("--only", nargs="+", default=None)
    s.add_argument("--verify", action="store_true",
                   help="check every fresh artifact's files against their recorded size and sha256")
    _common(s)
    sh = sub.add_parser("show", help="paths of every artifact of a sample")
    sh.add_argument("dataset")
    sh.add_argument("sample")
    _common(sh)
    g = sub.add_parser("gc", help="drop cache entries nothing refers to")
    g.add_argument("--dry-run", action="store_true")
    g.add_argument("--cache", default=os.environ.get("SPECTRAL_CACHE", str(ROOT / "cache")))
    m = sub.add_parser("manifest", help="write {sample: {key, path}} of one stage (used by dvc.yaml)")
    m.add_argument("dataset")
    m.add_argument("stage")
    m.add_argument("out")
    _common(m)
    x = sub.add_parser("export", help="copy the dataset report's metrics.json and per-metric CSVs to DIR "
                                      "(dvc.yaml's metrics)")
    x.add_argument("dataset")
    x.add_argument("out", metavar="DIR")
    x.add_argument("--variants", default="", help="variant columns first, comma-separated")
    _common(x)
    d = sub.add_parser("dvc", help="print dvc.yaml generated from the stage registry")
    d.add_argument("--dataset", default="synthetic", help="the dataset var (any spec; default synthetic)")
    d.add_argument("--python", default=".venv/bin/python", help="the interpreter var (default .venv/bin/python)")
    sub.add_parser("params", help="print the default parameters of every stage")
    return ap


def _params_path(given: str | None) -> Path | None:
    """The ``--params`` file (it must exist: load_config says so), else params.yaml when there."""
    if given is not None:
        return Path(given)
    default = ROOT / "params.yaml"
    return default if default.is_file() else None


def _open_cache(path: str) -> Cache:
    """The cache at ``--cache``; CacheError (naming the option) when it is a file."""
    cache = Cache(path)
    try:
        cache.check_root()
    except CacheError as exc:
        raise CacheError(f"--cache / $SPECTRAL_CACHE: {exc}") from None
    return cache


def _setup(args: argparse.Namespace) -> tuple[dict, dict, Any, list, Cache]:
    from data.adapters import open_dataset

    stages = load_stages()
    params = load_config(stages, _params_path(args.params), args.overrides)
    cache = _open_cache(args.cache)
    adapter = open_dataset(args.dataset)
    samples = adapter.samples()
    if getattr(args, "only", None):
        samples = adapter.select(args.only, samples)
    return stages, params, adapter, samples, cache


def _plan(args: argparse.Namespace, force: Sequence[str] = ()) -> tuple[dict, dict, Any, Plan, Cache]:
    stages, params, adapter, samples, cache = _setup(args)
    plan = make_plan(stages, params, samples, cache, adapter.name, until=getattr(args, "until", None), force=force)
    return stages, params, adapter, plan, cache


def cmd_status(args: argparse.Namespace) -> int:
    stages, params, adapter, plan, cache = _plan(args)
    check = verify_plan(plan, cache) if args.verify else None
    unverified = {t.id for t in check.unverified} if check else set()
    samples = sorted({t.sample.name for t in plan.tasks.values()})
    w = max([len(s) for s in samples] + [6])
    print(f"dataset {args.dataset}: {len(samples)} samples, cache {cache.root}")
    for s in samples:
        for t in plan.for_sample(s):
            note = f"  ({t.reason})" if not t.fresh else ("  (unverified: no checksums in meta.json)"
                                                            if t.id in unverified else "")
            print(f"{s:<{w}}  {t.stage:<12} {'fresh' if t.fresh else 'stale'}{note}")
    n = len(plan.stale)
    print(f"{n} of {len(plan.tasks)} tasks stale" if n else "all fresh")
    if check is None:
        return 0
    print(f"verified {check.checked} artifact(s)" + (f", {len(unverified)} without checksums" if unverified else "")
          + (f"; {len(check.damaged)} damaged: `run --verify` rebuilds them" if check.damaged else "; none damaged"))
    return 1 if check.damaged else 0


def cmd_show(args: argparse.Namespace) -> int:
    args.only = [args.sample]          # a sample name or a file stem as written (Adapter.select)
    stages, params, adapter, plan, cache = _plan(args)
    names = sorted({t.sample.name for t in plan.tasks.values()})
    for name in names:
        dirs = artifact_dirs(plan, cache, name)
        for t in plan.for_sample(name):
            if t.stage not in dirs:
                print(f"# {t.stage}: not built ({t.reason})", file=sys.stderr)
                continue
            d = dirs[t.stage]
            for f in sorted(d.rglob("*")):
                if f.is_file():
                    print((f"{name}:" if len(names) > 1 else "") + f"{t.stage}/{f.relative_to(d)}\t{f}")
    return 0


def failed_task_error(plan: Plan, cache: Cache, sample: str) -> str | None:
    """``"<stage>: <message>"`` of the first task of ``sample`` without an artifact, when its
    latest log is of this very key and ends in an error line (the runner's traceback); else None."""
    for t in plan.for_sample(sample):
        if cache.exists(t.stage, t.key):
            continue
        log = cache.log_path(plan.dataset, sample, t.stage)
        try:
            lines = [x for x in log.read_text(errors="replace").splitlines() if x.strip()]
        except OSError:
            return None
        if not lines or t.key not in lines[0]:
            return None   # never attempted under this key
        last = lines[-1]
        name, sep, msg = last.partition(": ")
        return f"{t.stage}: {msg if sep and name.endswith(('Error', 'Exception')) else last}"
    return None


def _report(plan: Plan, cache: Cache, adapter: Any, reports: Path, stages: Any = None, params: Any = None) -> None:
    """Build the dataset report when evaluation ran (or the report is missing).

    The report covers every sample of the dataset whose evaluation is fresh under these
    parameters, whatever ``--only`` selected (with ``stages`` and ``params`` the whole dataset is
    planned; without them, the plan's samples). The summaries of the other normals sources in
    the previous report (``sources.json``: the oracle run beside the image run) are carried over,
    so the two tables stand side by side.
    """
    if "evaluate" not in plan.stages:
        return
    try:
        from stages.evaluate.report import build_report
    except ModuleNotFoundError:
        return
    full = plan
    if stages is not None and params is not None:
        full = make_plan(stages, params, adapter.samples(), cache, adapter.name, until="evaluate")
    samples = sorted({t.sample.name for t in full.tasks.values()})
    entries, failures = [], []
    for s in samples:
        dirs = artifact_dirs(full, cache, s)
        if "evaluate" in dirs:
            entries.append({"sample": s, "dirs": dirs})
        elif (err := failed_task_error(full, cache, s)) is not None:
            failures.append({"sample": s, "dirs": dirs, "error": err})
    if not entries and not failures:
        return
    entries += failures   # a dataset whose every sample failed still gets its report of failures
    out = Path(reports) / adapter.name
    carried = []
    if (out / "sources.json").is_file():
        try:
            carried = list(json.loads((out / "sources.json").read_text()).get("sources", []))
        except (OSError, ValueError, AttributeError):
            carried = []   # an unreadable old summary is dropped, not fatal
    stamp = ",".join(e["dirs"]["evaluate"].name if "evaluate" in e["dirs"] else f"failed:{e['sample']}"
                     for e in entries)
    if (out / "keys.txt").is_file() and (out / "keys.txt").read_text() == stamp:
        print(f"report fresh: {out / 'index.html'}")
        print((out / "summary.md").read_text() if (out / "summary.md").is_file() else "")
        return
    tmp = out.with_name(f".tmp-{adapter.name}-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    text = build_report(adapter.spec, entries, tmp, carried=carried, previous=out if out.is_dir() else None)
    (tmp / "keys.txt").write_text(stamp)
    swap_into_place(tmp, out)
    print(text)
    print(f"report: {out / 'index.html'}")


def _remove_own_tmp(folder: Path) -> None:
    """Remove the hidden ``.tmp-*-<this pid>`` folders this process left in ``folder``."""
    for p in folder.glob(f".tmp-*-{os.getpid()}"):
        shutil.rmtree(p, ignore_errors=True)


def dask_options(args: argparse.Namespace) -> DaskOptions | None:
    """The Dask settings of ``run`` (None for the local executor); ConfigError for options that
    do not go together (``--scheduler`` given without ``--executor dask``, dask without one)."""
    if args.executor == "local":
        if args.scheduler and args.scheduler != os.environ.get("SPECTRAL_SCHEDULER"):
            raise ConfigError(f"--scheduler {args.scheduler} needs --executor dask")
        return None
    if args.executor == "dask" and not args.scheduler:
        raise ConfigError("--executor dask needs --scheduler tcp://HOST:PORT (or $SPECTRAL_SCHEDULER)")
    if args.executor == "local-cluster":
        threads = args.task_threads or max(1, (os.cpu_count() or 1) // max(1, args.jobs))
        return DaskOptions(scheduler=None, workers=args.jobs, task_threads=threads)
    return DaskOptions(scheduler=args.scheduler, task_threads=args.task_threads or 1)


def cmd_run(args: argparse.Namespace) -> int:
    options = dask_options(args)
    with ExitStack() as stack:
        # the local executor: the slowest imports (torch) start in a process of their own at once,
        # while the stages load and the plan is made; that process runs the first task that needs
        # them, and ends as soon as the params show that no stage does
        warm = None
        if options is None and not args.dry_run:
            from .executor import start_warm_early

            warm = start_warm_early()
            if warm is not None:
                stack.callback(warm.close)
        stages, params, adapter, samples, cache = _setup(args)
        if warm is not None and not warm.needed(stages, params):
            warm.close()
            warm = None
        plan = make_plan(stages, params, samples, cache, adapter.name, until=args.until, force=args.force)
        return _run_plan(args, options, stages, params, adapter, plan, cache, warm)


def _run_plan(args: argparse.Namespace, options, stages: dict, params: dict, adapter: Any, plan: Plan, cache: Cache,
              warm: Any) -> int:
    """The rest of ``run`` once the plan is made (``warm``: the executor's warm process or None)."""
    check = verify_plan(plan, cache) if args.verify else None
    stale = plan.stale
    if args.dry_run:
        for t in stale:
            print(f"would run {t.id:<40} {t.reason}")
        print(f"{len(stale)} of {len(plan.tasks)} tasks would run" if stale else "all fresh: nothing to run")
        return 0
    with ExitStack() as stack:
        lease = stack.enter_context(cache.lease(adapter.name))  # CacheError when the cache is not writable
        if check is not None:
            print(f"verified {check.checked} artifact(s); {len(check.damaged)} damaged, rebuilt below"
                  if check.damaged else f"verified {check.checked} artifact(s); none damaged")
        if not stale:
            print(f"all fresh: nothing to run ({len(plan.tasks)} tasks of {args.dataset} up to date)")
        execute = None
        if stale and options is not None:
            from .dask_executor import dask_client, dask_execute

            client = stack.enter_context(dask_client(options))  # closed before the lease is given back
            execute = dask_execute(client, options.task_threads)
            print(f"executor {args.executor}: {options.scheduler or f'a LocalCluster of {options.workers} worker(s)'}"
                  f", {options.task_threads} thread(s) per task", flush=True)
        for t in stale:
            print(f"run {t.id:<40} {t.reason}")
        bar = Progress(len(stale), status_every=args.status_every) if stale else None
        t0 = time.perf_counter()
        try:
            result = run_plan(plan, stages, params, cache, jobs=args.jobs, progress=bar.update if bar else None,
                              lease=lease, execute=execute, warm=warm)
        finally:
            if bar:
                bar.close()
    done = sum(t.state == "done" for t in result.ran)
    cached = sum(t.state == "cached" for t in result.ran)
    if result.fault:
        left = sum(t.state in ("failed", "skipped") for t in plan.tasks.values())
        raise CacheError(f"{result.fault}; the run stopped ({done + cached} task(s) finished in this run are "
                         f"kept, {left} not built): free space or make the cache writable, then run again")
    if result.ran:
        print(f"ran {done} task(s)" + (f", {cached} made meanwhile by another run" if cached else "")
              + f" in {time.perf_counter() - t0:.1f} s")
    if result.failed:
        print(f"\n{len(result.failed)} task(s) failed or skipped:", file=sys.stderr)
        for t in result.failed:
            print(f"  {t.id}: {t.error}" + (f"\n    log: {t.log}" if t.state == "failed" else ""), file=sys.stderr)
    last = plan.stages[-1]
    print(f"\noutputs ({last} of each sample; all artifacts: python -m pipeline show {args.dataset} SAMPLE):")
    for s in sorted({t.sample.name for t in plan.tasks.values()}):
        t = plan.tasks[(s, last)]
        print(f"  {s}\t{cache.artifact(last, t.key) if cache.exists(last, t.key) else '(not built)'}")
    try:
        _report(plan, cache, adapter, Path(args.reports), stages, params)
    except BaseException as exc:  # a full disk or a signal: no .tmp-* left in reports/
        _remove_own_tmp(Path(args.reports))
        if isinstance(exc, OSError):
            raise PipelineError(f"report of {adapter.name} not written to {args.reports} ({os_reason(exc)}); "
                                "the cache is complete: run again to build the report") from None
        raise
    failed = [t for t in plan.tasks.values() if t.state in ("failed", "skipped")]
    return 1 if failed else 0


def cmd_manifest(args: argparse.Namespace) -> int:
    from .io import write_json

    args.until = args.stage
    stages, params, adapter, plan, cache = _plan(args)
    out = {t.sample.name: {"key": t.key, "path": str(cache.artifact(t.stage, t.key)),
                           "built": cache.exists(t.stage, t.key)}
           for t in plan.tasks.values() if t.stage == args.stage}
    write_json(args.out, dict(sorted(out.items())))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from data.adapters import open_dataset

    from .dvc import export_metrics

    adapter = open_dataset(args.dataset)
    variants = tuple(v for v in args.variants.split(",") if v)
    for p in export_metrics(Path(args.reports) / adapter.name, Path(args.out), adapter.name, variants):
        print(f"wrote {p}")
    return 0


def cmd_gc(args: argparse.Namespace) -> int:
    cache = _open_cache(args.cache)
    res = cache.gc(dry_run=args.dry_run)
    for p in res.dropped:
        print(("would drop " if args.dry_run else "dropped ") + str(p))
    for p, why in res.failed:
        print(f"could not drop {p}: {why}", file=sys.stderr)
    live = (f"; {res.kept_live} more named only by {len(res.live_runs)} live run(s) "
            f"(pid {', '.join(map(str, res.live_runs))})" if res.live_runs else "")
    print(f"kept {res.kept_refs} named by refs{live}")
    n = len(res.dropped)
    print(f"{n} cache entr{'y' if n == 1 else 'ies'} {'to drop' if args.dry_run else 'dropped'}")
    if res.failed:
        raise CacheError(f"{len(res.failed)} cache entr{'y' if len(res.failed) == 1 else 'ies'} could not be "
                         f"dropped and are still there ({res.failed[0][1]})")
    return 0


def _dispatch(args: argparse.Namespace) -> int:
    if args.cmd == "run":
        return cmd_run(args)
    if args.cmd == "status":
        return cmd_status(args)
    if args.cmd == "show":
        return cmd_show(args)
    if args.cmd == "gc":
        return cmd_gc(args)
    if args.cmd == "manifest":
        return cmd_manifest(args)
    if args.cmd == "export":
        return cmd_export(args)
    if args.cmd == "dvc":
        from .dvc import dvc_yaml
        sys.stdout.write(dvc_yaml(load_stages(), python=args.python, dataset=args.dataset))
        return 0
    if args.cmd == "params":
        sys.stdout.write(write_defaults(load_stages()))
        return 0
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; every way it can end is one line on stderr and an exit code (see the
    module docstring), never a traceback for a user error, a cache fault or a signal."""
    args = build_parser().parse_args(argv)
    old = stop_on_signals()
    try:
        return _dispatch(args)
    except Interrupted as exc:
        ignore_stop_signals()
        print(f"interrupted by {exc.name}: {exc.detail or 'no task was running'}; run again to continue",
              file=sys.stderr)
        return 128 + exc.signum
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `... | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:
        print(f"error: {os_reason(exc)}", file=sys.stderr)
        return 2
    finally:
        restore_signals(old)
