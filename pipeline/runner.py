"""The per-sample DAG runner: plan (keys and staleness), then execute the stale tasks.

A task is one (stage, sample). Its key depends only on its code, params and input keys (see
:mod:`pipeline.keys`), so the whole plan is known before anything runs. Stale tasks go to the
local process executor (:mod:`pipeline.executor`), or to a Dask cluster
(:mod:`pipeline.dask_executor`, ``execute=``); a failed task skips what depends on it, the
other samples go on, and the run ends with a summary.

Before anything executes, the run holds a lease on every key of its plan (``gc`` keeps them),
checks again that the artifacts it called fresh are still there (a ``gc`` may have run between
planning and leasing), and records the fresh ones in the dataset's refs; each task then records
its own ref as it finishes (see :mod:`pipeline.executor`). :func:`verify_plan` checks fresh
artifacts against the sizes and sha256 in their ``meta.json`` and turns damaged ones into
tasks that rebuild them under the same key.
"""
from __future__ import annotations

import dataclasses
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from .cache import Cache, CacheError, Lease, os_reason
from .errors import ConfigError
from .keys import code_hash, key_parts, make_key
from .stage import Sample, Stage, upstream_closure


@dataclass
class Task:
    """One (stage, sample) of the plan."""

    stage: str
    sample: Sample
    key: str
    parts: dict[str, Any]
    deps: tuple[str, ...]
    fresh: bool
    reason: str = ""
    state: str = "pending"  # pending | running | done | cached | failed | skipped
    error: str = ""
    log: str = ""
    wall_s: float = 0.0
    replace: bool = False  # rebuild even though the artifact exists (forced, or damaged)
    started: float = 0.0   # time.perf_counter() when the executor started (submitted) it

    @property
    def id(self) -> str:
        return f"{self.stage}/{self.sample.name}"


@dataclass
class Plan:
    """Tasks of one run, per sample in stage order."""

    dataset: str
    stages: list[str]
    tasks: dict[tuple[str, str], Task] = field(default_factory=dict)  # (sample, stage) -> Task
    fault: str = ""  # set by the executor on a full disk / read-only cache: the run stopped

    def for_sample(self, name: str) -> list[Task]:
        return [self.tasks[(name, s)] for s in self.stages if (name, s) in self.tasks]

    @property
    def stale(self) -> list[Task]:
        return [t for t in self.tasks.values() if not t.fresh]


def _diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            if old.get(k) != new.get(k):
                out += _diff(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    return [f"{prefix.rstrip('.')}: {old!r} -> {new!r}"]


def explain(old_parts: Mapping[str, Any] | None, new_parts: Mapping[str, Any]) -> str:
    """Why a task whose artifact is missing must run, from the parts of the last key used."""
    if not old_parts:
        return "missing (never run)"
    why = []
    if old_parts.get("cache_version") != new_parts.get("cache_version"):
        why.append("cache version changed")
    if old_parts.get("code") != new_parts.get("code"):
        why.append("code changed")
    if old_parts.get("params") != new_parts.get("params"):
        why.append("params changed (" + "; ".join(_diff(old_parts.get("params"), new_parts.get("params"))) + ")")
    if old_parts.get("inputs") != new_parts.get("inputs"):
        changed = [k for k in new_parts.get("inputs", {}) if old_parts.get("inputs", {}).get(k) != new_parts["inputs"][k]]
        why.append("input changed (" + ", ".join(changed) + ")")
    if old_parts.get("sample") != new_parts.get("sample"):
        why.append("sample files changed")
    return "; ".join(why) or "missing (artifact deleted)"


def make_plan(stages: Mapping[str, Stage], params: Mapping[str, Any], samples: Sequence[Sample],
              cache: Cache, dataset: str, until: str | None = None, force: Sequence[str] = ()) -> Plan:
    """Compute every task's key and whether it is fresh; ``force`` marks those stages (and
    everything after them) stale."""
    if until is not None and until not in stages:
        raise ConfigError(f"--until: unknown stage {until!r}; stages are {list(stages)}")
    for f in force:
        if f not in stages:
            raise ConfigError(f"--force: unknown stage {f!r}; stages are {list(stages)}")
    names = upstream_closure(stages, until) if until else list(stages)
    codes = {n: code_hash(stages[n]) for n in names}
    refs = cache.read_refs(dataset)
    plan = Plan(dataset, names)
    forced: set[str] = set()
    for n in names:
        if n in force or any(a in forced for a in stages[n].after):
            forced.add(n)
    for s in samples:
        keys: dict[str, str] = {}
        for n in names:
            st = stages[n]
            parts = key_parts(st, params[n], {a: keys[a] for a in st.after}, s, code=codes[n])
            key = make_key(parts)
            keys[n] = key
            exists = cache.exists(n, key)
            old = refs.get(s.name, {}).get(n, {})
            if n in forced:
                fresh, reason = False, "forced"
            elif exists:
                fresh, reason = True, "fresh"
            else:
                fresh, reason = False, explain(old.get("parts") if old.get("key") != key else None, parts)
                if old.get("key") == key:
                    reason = "missing (artifact deleted)"
            plan.tasks[(s.name, n)] = Task(n, s, key, parts, tuple(st.after), fresh, reason,
                                           replace=n in forced)
    return plan


@dataclass(frozen=True)
class Verification:
    """What :func:`verify_plan` found among the fresh tasks.

    Attributes
    ----------
    checked : int
        Fresh tasks whose outputs matched their recorded sizes and sha256.
    damaged : tuple of Task
        Tasks now stale, ``reason`` ``"damaged: <file> <problem>"``, ``replace`` set.
    unverified : tuple of Task
        Fresh tasks whose ``meta.json`` has no checksums (built by an older version).
    """

    checked: int
    damaged: tuple[Task, ...]
    unverified: tuple[Task, ...]


def verify_plan(plan: Plan, cache: Cache) -> Verification:
    """Check every fresh task's artifact against ``meta.json["outputs"]``; a damaged one
    becomes stale (reason names the file and the problem) and is rebuilt by a run."""
    checked, damaged, unverified = 0, [], []
    for t in plan.tasks.values():
        if not t.fresh:
            continue
        state, detail = cache.verify(t.stage, t.key)
        if state == "damaged":
            t.fresh, t.reason, t.replace = False, detail, True
            damaged.append(t)
        elif state == "unverified":
            unverified.append(t)
        else:
            checked += 1
    return Verification(checked, tuple(damaged), tuple(unverified))


@dataclass
class RunResult:
    plan: Plan
    failed: list[Task]
    ran: list[Task]

    @property
    def ok(self) -> bool:
        return not self.failed

    @property
    def fault(self) -> str:
        return self.plan.fault


def _hold(plan: Plan, cache: Cache, lease: Lease) -> None:
    """Lease every key of the plan, re-check the fresh artifacts, record them in the refs."""
    lease.hold((t.stage, t.key) for t in plan.tasks.values())
    for t in plan.tasks.values():
        if t.fresh and not cache.exists(t.stage, t.key):
            t.fresh, t.reason = False, "missing (artifact deleted)"
    entries: dict[str, dict[str, Any]] = {}
    for t in plan.tasks.values():
        if t.fresh:
            entries.setdefault(t.sample.name, {})[t.stage] = {"key": t.key, "parts": t.parts}
    if entries:
        try:
            cache.update_refs(plan.dataset, entries)
        except OSError as exc:
            raise CacheError(f"cache {cache.root}: cannot record the refs of {plan.dataset} "
                             f"({os_reason(exc)})") from None


Execute = Callable[..., list]  # (plan, stages, params, cache, progress=...) -> the tasks run


def run_plan(plan: Plan, stages: Mapping[str, Stage], params: Mapping[str, Any], cache: Cache, jobs: int = 1,
             progress: Callable[[Plan, Task | None], None] | None = None, lease: Lease | None = None,
             execute: Execute | None = None, warm: Any = None) -> RunResult:
    """Execute the stale tasks of ``plan`` (upstream first) with ``jobs`` processes.

    ``lease`` is the run's lease from :meth:`Cache.lease` (one is taken for the call when
    None); it is held until ``execute`` returns, i.e. until every task it started has ended,
    wherever it ran. ``execute(plan, stages, params, cache, progress=...)`` runs the tasks
    (default: the local executor with ``jobs`` processes; see
    :func:`pipeline.dask_executor.dask_execute`). Raises CacheError when the cache is not
    writable; a fault during the run (full disk) stops it and is in ``RunResult.fault``.
    ``warm``: a :class:`pipeline.executor.WarmProcess` the local executor may run a task in.
    """
    from .executor import execute_tasks

    with ExitStack() as stack:
        if lease is None:
            lease = stack.enter_context(cache.lease(plan.dataset))
        _hold(plan, cache, lease)
        if execute is None:
            ran = execute_tasks(plan, stages, params, cache, jobs=jobs, progress=progress, warm=warm)
        else:
            ran = execute(plan, stages, params, cache, progress=progress)
    failed = [t for t in plan.tasks.values() if t.state in ("failed", "skipped")]
    return RunResult(plan, failed, ran)


def artifact_dirs(plan: Plan, cache: Cache, sample: str) -> dict[str, Path]:
    """stage -> artifact folder of one sample, for the stages whose artifact exists."""
    return {t.stage: cache.artifact(t.stage, t.key) for t in plan.for_sample(sample)
            if cache.exists(t.stage, t.key)}


def replace_params(params: Mapping[str, Any], stage: str, **changes: Any) -> dict[str, Any]:
    """``params`` with some fields of one stage changed (checked by its ``__post_init__``)."""
    out = dict(params)
    try:
        out[stage] = dataclasses.replace(out[stage], **changes)
    except (TypeError, ValueError, ConfigError) as exc:
        raise ConfigError(f"{stage}: {exc}") from None
    return out
