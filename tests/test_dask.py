"""The Dask executor (:mod:`pipeline.dask_executor`).

The slow tests start real processes on 127.0.0.1 only: ``dask scheduler --port 0`` (its address
read from its ``--scheduler-file``) and two ``dask worker`` processes, each in its own session so
that a test can SIGKILL one whole worker (nanny, worker and task process). They run the command
line on the toy stages and compare with a local run; every wait is bounded, and the processes are
killed in the fixture's ``finally``. No assertion depends on a duration.
"""
from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.dask_executor import DaskOptions, check_workers, dask_key, key_mismatch, worker_slots
from pipeline.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
TOY = "tests.toy_stages.stage_a,tests.toy_stages.stage_b,tests.toy_stages.stage_c"
ONCE = "tests.toy_stages.stage_a,tests.toy_stages.stage_once"
CUBE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
DASK = Path(sys.executable).with_name("dask")
WAIT_S = 120.0
needs_dask = pytest.mark.skipif(importlib.util.find_spec("distributed") is None,
                                reason="dask[distributed] is not installed (pip install -e '.[dask]')")


def _until(what: str, check, timeout: float = WAIT_S, every: float = 0.1):
    """Poll ``check()`` until it returns something truthy; fail naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = check()
        if got:
            return got
        time.sleep(every)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


class Cluster:
    """``dask scheduler`` + two ``dask worker`` (names w1, w2) on 127.0.0.1, each in its own session."""

    def __init__(self, root: Path, env: dict[str, str]):
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        self.env = env
        self.procs: dict[str, subprocess.Popen] = {}
        self.address = ""
        self.workers: dict[str, str] = {}

    def start(self) -> "Cluster":
        sfile = self.root / "scheduler.json"
        self._start("scheduler", [str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                  "--scheduler-file", str(sfile)])
        self.address = _until("the scheduler file", lambda: sfile.is_file() and self._address(sfile))
        for name in ("w1", "w2"):
            self._start(name, [str(DASK), "worker", self.address, "--name", name, "--host", "127.0.0.1",
                               "--nthreads", "1", "--resources", "threads=1", "--no-dashboard",
                               "--death-timeout", "60"])
        self.workers = _until("two workers", lambda: self._workers(2))
        return self

    def _start(self, name: str, argv: list[str]) -> None:
        log = open(self.root / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen(argv, cwd=self.root, env=self.env, stdin=subprocess.DEVNULL,
                                            stdout=log, stderr=log, start_new_session=True)
        log.close()

    @staticmethod
    def _address(sfile: Path) -> str:
        try:
            return json.loads(sfile.read_text()).get("address", "")
        except ValueError:
            return ""

    def _workers(self, n: int) -> dict[str, str]:
        """{worker name: address} once ``n`` workers are registered, else {}."""
        from distributed import Client

        with Client(self.address, timeout=30, set_as_default=False) as c:
            info = c.scheduler_info(n_workers=-1)["workers"]
        named = {w["name"]: a for a, w in info.items()}
        return named if len(named) >= n else {}

    def name_of_session(self, sid: int) -> str:
        return next(n for n, p in self.procs.items() if p.pid == sid)

    def kill(self, name: str) -> None:
        """SIGKILL the whole session of one process (a worker: its nanny, worker and task process)."""
        p = self.procs[name]
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(timeout=30)

    def stop(self) -> None:
        for name in list(self.procs):
            self.kill(name)


@pytest.fixture
def cluster(tmp_path):
    env = dict(os.environ, TOY_ONCE_MARKER=str(tmp_path / "once.marker"), TOY_ONCE_SLEEP="120")
    env.pop("SPECTRAL_STAGES", None)
    c = Cluster(tmp_path / "dask", env)
    try:
        yield c.start()
    finally:
        c.stop()  # also what a start that failed half-way had started


def _scans(root: Path, names: tuple[str, ...]) -> str:
    d = root / "scans"
    d.mkdir(parents=True, exist_ok=True)
    for n in names:
        (d / f"{n}.obj").write_text(CUBE)
    (root / "empty.yaml").write_text("")
    return f"meshes:{d}"


def _cli(root: Path, stages: str, cache: Path, *args: str, popen: bool = False):
    env = dict(os.environ, SPECTRAL_STAGES=stages, SPECTRAL_CACHE=str(cache), SPECTRAL_REPORTS=str(root / "reports"))
    argv = [sys.executable, "-m", "pipeline", *args, "--params", str(root / "empty.yaml")]
    if popen:
        return subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
    return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def _artifacts(cache: Path) -> dict[tuple[str, str], dict[str, bytes]]:
    """{(stage, key): {file: content}} of every visible artifact, without meta.json and log.txt
    (they hold times, pids and the worker)."""
    out = {}
    for meta in cache.glob("*/*/meta.json"):
        d = meta.parent
        if d.name.startswith("."):
            continue
        out[(d.parent.name, d.name)] = {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*"))
                                       if p.is_file() and p.name not in ("meta.json", "log.txt")}
    return out


def _ref_keys(cache: Path) -> dict[str, dict[str, str]]:
    (refs,) = cache.glob("refs/*.json")
    return {s: {st: e["key"] for st, e in v.items()} for s, v in json.loads(refs.read_text()).items()}


def _partials(cache: Path) -> list[Path]:
    return [p for p in cache.rglob(".tmp-*")] + [p for p in cache.rglob(".old-*")]


# ----------------------------------------------------------------------------- real processes
@needs_dask
@pytest.mark.slow
def test_dask_run_equals_a_local_run(cluster, tmp_path):
    spec = _scans(tmp_path, ("alice", "bob"))
    r = _cli(tmp_path, TOY, tmp_path / "dask-cache", "run", spec, "--executor", "dask", "--scheduler", cluster.address)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ran 6 task(s)" in r.stdout
    local = _cli(tmp_path, TOY, tmp_path / "local-cache", "run", spec, "-j", "2")
    assert local.returncode == 0, local.stderr
    dask_art, local_art = _artifacts(tmp_path / "dask-cache"), _artifacts(tmp_path / "local-cache")
    assert len(dask_art) == 6 and dask_art == local_art             # same keys, same files, byte for byte
    assert _ref_keys(tmp_path / "dask-cache") == _ref_keys(tmp_path / "local-cache")
    metas = {p.parent.name: json.loads(p.read_text()) for p in (tmp_path / "dask-cache").glob("*/*/meta.json")}
    assert {m["worker"] for m in metas.values()} <= set(cluster.workers.values())   # built on the workers
    assert all(m["key"] == key for key, m in metas.items())
    assert not _partials(tmp_path / "dask-cache")
    again = _cli(tmp_path, TOY, tmp_path / "dask-cache", "run", spec, "--executor", "dask", "--scheduler",
                 cluster.address)
    assert again.returncode == 0 and "all fresh: nothing to run" in again.stdout


@needs_dask
@pytest.mark.slow
def test_a_worker_killed_mid_task_is_replaced_by_the_other(cluster, tmp_path):
    spec = _scans(tmp_path, ("s1",))
    cache = tmp_path / "cache"
    p = _cli(tmp_path, ONCE, cache, "run", spec, "--executor", "dask", "--scheduler", cluster.address, popen=True)
    try:
        _until("the first attempt at once/s1 to sleep",
               lambda: (tmp_path / "once.marker").is_file() and list(cache.glob("once/.tmp-*/once.txt")))
        log = _until("the task's log", lambda: next(iter(cache.glob("logs/*/s1/once.log")), None))
        pid = int(_until("the task's pid in its log", lambda: re.findall(r" pid (\d+)", log.read_text()))[0])
        victim = cluster.name_of_session(os.getsid(pid))
        cluster.kill(victim)
        out, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=30)
    assert p.returncode == 0, out + err
    survivor = ({"w1", "w2"} - {victim}).pop()
    (meta_path,) = [m for m in cache.glob("once/*/meta.json") if not m.parent.name.startswith(".")]
    meta = json.loads(meta_path.read_text())
    assert meta["worker"] == cluster.workers[survivor]
    assert (meta_path.parent / "once.txt").read_text() == "hello s1!"
    assert "removed 1 partial folder(s)" in (meta_path.parent / "log.txt").read_text()
    assert not _partials(cache)                                     # nothing partial, anywhere
    status = _cli(tmp_path, ONCE, cache, "status", spec)
    assert "all fresh" in status.stdout, status.stdout


@needs_dask
@pytest.mark.slow
def test_sigint_to_the_client_stops_the_remote_task_before_the_lease_goes(cluster, tmp_path):
    """The client cancels its futures, the worker SIGTERMs the task process (which removes its
    temporary folder), and the client gives its lease back only after the key lock is free."""
    from pipeline.cache import _locked

    spec = _scans(tmp_path, ("s1",))
    cache = tmp_path / "cache"
    p = _cli(tmp_path, ONCE, cache, "run", spec, "--executor", "dask", "--scheduler", cluster.address, popen=True)
    try:
        _until("once/s1 to sleep", lambda: (tmp_path / "once.marker").is_file()
               and list(cache.glob("once/.tmp-*/once.txt")))
        os.kill(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=30)
    assert p.returncode == 130, out + err
    assert "interrupted by SIGINT: stopped 1 running task(s) (once/s1)" in err
    locks = list(cache.glob("once/.locks/*.lock"))
    assert locks and not any(_locked(lk) for lk in locks)          # the remote task had ended
    assert not list(cache.glob("leases/*.json")) and not _partials(cache)
    assert all(q.poll() is None for q in cluster.procs.values())  # the workers live on


@needs_dask
@pytest.mark.slow
def test_local_cluster_runs_the_toy_pipeline(tmp_path):
    spec = _scans(tmp_path, ("alice", "bob"))
    r = _cli(tmp_path, TOY, tmp_path / "cache", "run", spec, "--executor", "local-cluster", "-j", "2",
             "--status-every", "0")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "a LocalCluster of 2 worker(s)" in r.stdout and "ran 6 task(s)" in r.stdout
    local = _cli(tmp_path, TOY, tmp_path / "local", "run", spec)
    assert _artifacts(tmp_path / "cache") == _artifacts(tmp_path / "local")


# ----------------------------------------------------------------------------- no processes
def test_slots_count_the_threads_resource():
    workers = {"a": {"nthreads": 4, "resources": {"threads": 4}}, "b": {"nthreads": 1, "resources": {"threads": 8}},
               "c": {"nthreads": 2, "resources": {}}}
    assert worker_slots(workers, 1) == 4 + 1 + 0
    assert worker_slots(workers, 2) == 2 + 1
    assert worker_slots(workers, 5) == 0 + 1
    check_workers(workers, 8, "tcp://h:1")
    with pytest.raises(ConfigError, match=r"no dask worker offers the resource threads=9 .*--resources threads=C"):
        check_workers(workers, 9, "tcp://h:1")
    with pytest.raises(ConfigError, match="workers offer threads=none"):
        check_workers({"c": workers["c"]}, 1, "tcp://h:1")


def test_options_are_validated():
    with pytest.raises(ConfigError, match="--scheduler: expected tcp://HOST:PORT, got 'h:8786'"):
        DaskOptions(scheduler="h:8786")
    with pytest.raises(ConfigError, match="--task-threads: expected an integer >= 1, got 0"):
        DaskOptions(scheduler="tcp://h:1", task_threads=0)


def test_cli_refuses_options_that_do_not_go_together(tmp_path):
    spec = _scans(tmp_path, ("alice",))
    r = _cli(tmp_path, TOY, tmp_path / "cache", "run", spec, "--executor", "dask")
    assert r.returncode == 2 and "--executor dask needs --scheduler tcp://HOST:PORT" in r.stderr
    r = _cli(tmp_path, TOY, tmp_path / "cache", "run", spec, "--scheduler", "tcp://127.0.0.1:9")
    assert r.returncode == 2 and "needs --executor dask" in r.stderr


def test_a_worker_with_other_code_or_data_refuses_the_key(tmp_path):
    """The task process recomputes the key from what it sees; any difference is named."""
    from pipeline.config import load_config
    from pipeline.keys import make_key
    from pipeline.stage import load_stages
    from tests.toy_pipeline import MODULES, toy

    plan, _ = toy(tmp_path, samples=("s1",), run=False)
    stages = load_stages(MODULES)
    params = load_config(stages, None, [])
    t = plan.tasks[("s1", "b")]
    assert dask_key(t) == f"b-{t.key}"
    assert key_mismatch(stages["b"], params["b"], t) == ""
    other = load_config(stages, None, ["b.times=7"])["b"]        # the worker reads other parameters
    assert "params changed (times: 7 -> 2)" in key_mismatch(stages["b"], other, t)
    t.parts = dict(t.parts, code="0" * 64)                         # the client ran other code
    t.key = make_key(t.parts)
    assert "code changed" in key_mismatch(stages["b"], params["b"], t)
