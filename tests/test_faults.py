"""Faults: kill -9 at random moments, gc during runs, concurrent runs, signals, a read-only and a
full cache, ``--cache`` naming a file, a missing ``--params`` file, damaged artifacts.

Everything runs the command line on the toy stages (``$SPECTRAL_STAGES``) over a ``meshes:``
folder of tiny scans; stage ``b`` sleeps ``$TOY_SLEEP`` seconds between writing a partial
``b.txt`` and the whole one, which is where a test interrupts it. No assertion depends on a
duration: tests wait for events (a temporary folder appearing, a process ending).
"""
from __future__ import annotations

import dataclasses
import errno
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pytest

from pipeline.cache import Cache, check_outputs, write_json_atomic
from pipeline.config import load_config
from pipeline.errors import ConfigError
from pipeline.stage import Stage

ROOT = Path(__file__).resolve().parent.parent
TOY = "tests.toy_stages.stage_a,tests.toy_stages.stage_b,tests.toy_stages.stage_c"
CUBE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


class Toy:
    """A toy dataset of ``n`` scans and a cache under ``root``; runs the CLI on them."""

    def __init__(self, root: Path, n: int = 4, cache: Path | None = None, reports: Path | None = None):
        self.data = root / "scans"
        self.data.mkdir(parents=True, exist_ok=True)
        for i in range(n):
            (self.data / f"s{i:02d}.obj").write_text(CUBE)
        self.spec = f"meshes:{self.data}"
        self.params = root / "empty.yaml"
        self.params.write_text("")
        self.cache = cache or root / "cache"
        self.reports = reports or root / "reports"
        self.n = n

    def env(self, sleep: float = 0.0) -> dict[str, str]:
        return dict(os.environ, SPECTRAL_STAGES=TOY, SPECTRAL_CACHE=str(self.cache),
                    SPECTRAL_REPORTS=str(self.reports), TOY_SLEEP=str(sleep))

    def argv(self, *args: str) -> list[str]:
        cmd = [sys.executable, "-m", "pipeline", *args]
        if args and args[0] != "gc":
            cmd += ["--params", str(self.params)]
        return cmd

    def run(self, *args: str, sleep: float = 0.0) -> subprocess.CompletedProcess:
        return subprocess.run(self.argv(*args), cwd=ROOT, env=self.env(sleep), capture_output=True, text=True,
                              timeout=300)

    def start(self, *args: str, sleep: float = 0.0) -> subprocess.Popen:
        """The CLI in its own process group (its pid is the group id), as a shell job would be,
        with the default signal dispositions a terminal gives it (under ``nohup`` or a CI runner
        the tests themselves may have inherited SIGINT ignored, which a child would keep)."""
        return subprocess.Popen(self.argv(*args), cwd=ROOT, env=self.env(sleep), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, start_new_session=True,
                                preexec_fn=_default_signals)

    def stale(self, *sets: str) -> list[str]:
        """Task ids ``run --dry-run`` would run."""
        r = self.run("run", self.spec, "--dry-run", *sets)
        assert r.returncode == 0, r.stderr
        return [ln.split()[2] for ln in r.stdout.splitlines() if ln.startswith("would run ")]


def _default_signals() -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)


def visible(cache: Path) -> dict[tuple[str, str], Path]:
    """Every artifact folder a reader can see (``cache/<stage>/<key>``, not hidden)."""
    out = {}
    for sd in (cache.iterdir() if cache.is_dir() else ()):
        if sd.is_dir() and sd.name not in ("refs", "logs", "leases", "reports") and not sd.name.startswith("."):
            out.update({(sd.name, d.name): d for d in sd.iterdir() if d.is_dir() and not d.name.startswith(".")})
    return out


def assert_whole(cache: Path) -> None:
    """No visible artifact is partial: each has a meta.json whose recorded outputs all match,
    and every refs file is valid JSON."""
    for (stage, key), d in visible(cache).items():
        meta = json.loads((d / "meta.json").read_text())  # missing or half-written -> fails here
        assert meta["key"] == key and meta["outputs"], d
        assert check_outputs(d, meta["outputs"]) == "", d
    for p in (cache / "refs").glob("[!.]*.json"):
        json.loads(p.read_text())


def fingerprint(cache: Path) -> dict[tuple[str, str], tuple[int, str]]:
    """(inode, meta.json text) of every visible artifact: a rebuilt artifact changes both."""
    return {k: (d.stat().st_ino, (d / "meta.json").read_text()) for k, d in visible(cache).items()}


def leftovers(folder: Path) -> list[Path]:
    """Temporary folders and half-written files anywhere under ``folder``."""
    return [p for p in folder.rglob("*") if p.name.startswith((".tmp-", ".gc-", ".old-")) or ".part" in p.name]


def wait_for(pred, what: str, proc: subprocess.Popen | None = None, limit: float = 120.0) -> None:
    """Poll until ``pred()``; fails if ``proc`` ends first (the limit only guards a hang)."""
    t_end = time.monotonic() + limit
    while not pred():
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"process ended (rc {proc.returncode}) before {what}:\n{out}\n{err}")
        if time.monotonic() > t_end:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.02)


def b_started(cache: Path) -> bool:
    return bool(list((cache / "b").glob(".tmp-*/b.txt"))) if (cache / "b").is_dir() else False


def group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


# ----------------------------------------------------------------------------- kill -9
@pytest.mark.slow
def test_kill9_at_random_moments_never_leaves_a_partial_artifact_and_the_rerun_redoes_only_killed_work(tmp_path):
    toy = Toy(tmp_path, n=10)
    calib = Toy(tmp_path / "calib", n=10)  # how long an uninterrupted run takes on this machine
    t0 = time.monotonic()
    assert calib.run("run", calib.spec, "-j", "2", sleep=0.12).returncode == 0
    span = time.monotonic() - t0
    rng = random.Random(20261215)
    seen: dict[tuple[str, str], tuple[int, str]] = {}
    epoch, live_kills, hit = 2, 0, {"a": 0, "b": 0, "c": 0}
    for _ in range(60):
        if live_kills >= 22:
            break
        sets = ("--set", f"b.times={epoch}")
        if not toy.stale(*sets):
            epoch += 1  # all built: new work for b and c (a stays fresh)
            sets = ("--set", f"b.times={epoch}")
        before = fingerprint(toy.cache)
        p = toy.start("run", toy.spec, "-j", "2", *sets, sleep=0.12)
        time.sleep(rng.uniform(0.0, span))
        if p.poll() is None:
            live_kills += 1
            for st in hit:  # which stages had a task in flight (or just committed)
                hit[st] += bool(list((toy.cache / st).glob(".tmp-*"))) if (toy.cache / st).is_dir() else 0
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass  # it had finished
        p.communicate()
        wait_for(lambda: group_gone(p.pid), "the killed run's processes to go")
        assert_whole(toy.cache)
        now = fingerprint(toy.cache)
        for k, v in before.items():
            assert now.get(k) == v, f"finished artifact {k} was rebuilt or removed by a later run"
        seen.update(now)
        if live_kills % 4 == 0:  # gc after a killed run drops nothing that status calls fresh
            stale_before = toy.stale(*sets)
            r = toy.run("gc")
            assert r.returncode == 0, r.stderr
            assert toy.stale(*sets) == stale_before, "gc dropped finished tasks of the killed run"
    assert live_kills >= 20, f"only {live_kills} kills hit a live run"
    assert hit["b"] >= 3, f"kills in flight per stage: {hit}"
    sets = ("--set", f"b.times={epoch}")
    todo = toy.stale(*sets)
    before = fingerprint(toy.cache)
    r = toy.run("run", toy.spec, "-j", "2", *sets)
    assert r.returncode == 0, r.stderr
    ran = [ln.split()[1] for ln in r.stdout.splitlines() if ln.startswith("run ")]
    assert ran == todo
    assert (f"ran {len(todo)} task(s)" in r.stdout) if todo else "all fresh" in r.stdout
    after = fingerprint(toy.cache)
    assert all(after[k] == v for k, v in before.items()), "the rerun rebuilt finished work"
    r = toy.run("status", toy.spec, "--verify", *sets)
    assert r.returncode == 0 and "all fresh" in r.stdout and "none damaged" in r.stdout, r.stdout


# ----------------------------------------------------------------------------- gc and concurrency
def test_gc_in_a_loop_during_a_run_removes_nothing_the_run_needs(tmp_path):
    toy = Toy(tmp_path, n=6)
    assert toy.run("run", toy.spec, "--set", "b.times=5").returncode == 0  # garbage once refs move on
    old = set(visible(toy.cache))
    p = toy.start("run", toy.spec, "-j", "2", sleep=0.3)
    n_gc = 0
    while p.poll() is None or n_gc < 3:
        r = toy.run("gc")
        assert r.returncode == 0, r.stderr
        n_gc += 1
    out, err = p.communicate()
    assert p.returncode == 0, err
    assert "all fresh" in toy.run("status", toy.spec).stdout
    r = toy.run("show", toy.spec, "s03")
    paths = dict(ln.split("\t") for ln in r.stdout.splitlines())
    assert Path(paths["c/c.txt"]).read_text() == "HELLO S03 | HELLO S03"
    # the old b and c (times=5) were garbage: gc dropped them, a (shared) stayed
    assert {k for k in old if k[0] in "bc"}.isdisjoint(visible(toy.cache))
    assert {k for k in old if k[0] == "a"} <= set(visible(toy.cache))
    assert not list((toy.cache / "leases").iterdir())


@pytest.mark.parametrize("n_runs", [2, 4])
def test_concurrent_runs_with_gc_build_each_task_once(tmp_path, n_runs):
    toy = Toy(tmp_path, n=4)
    procs = [toy.start("run", toy.spec, "-j", "2", sleep=0.2) for _ in range(n_runs)]
    while any(p.poll() is None for p in procs):
        assert toy.run("gc").returncode == 0
    built = 0
    for p in procs:
        out, err = p.communicate()
        assert p.returncode == 0, err
        m = re.search(r"ran (\d+) task\(s\)", out)
        built += int(m.group(1)) if m else 0
    assert built == 3 * toy.n  # every task built by exactly one run, the others found it made
    r = toy.run("status", toy.spec, "--verify")
    assert r.returncode == 0 and "all fresh" in r.stdout and "none damaged" in r.stdout
    assert "0 cache entries to drop" in toy.run("gc", "--dry-run").stdout
    assert not list((toy.cache / "leases").iterdir()) and not leftovers(toy.cache)


def test_gc_keeps_what_a_live_lease_names_and_ignores_a_dead_runs_lease(tmp_path):
    toy = Toy(tmp_path, n=1)
    assert toy.run("run", toy.spec).returncode == 0
    assert toy.run("run", toy.spec, "--set", "b.times=3").returncode == 0
    c = Cache(toy.cache)
    old_b = sorted(k for (s, k) in visible(toy.cache) if s == "b")
    assert len(old_b) == 2
    named = {("b", k) for k in old_b}
    with c.lease("other") as lease:
        lease.hold(named)
        res = c.gc(dry_run=True)
        assert res.live_runs == (os.getpid(),) and not any(p.parent.name == "b" for p in res.dropped)
        assert res.kept_live == 1
    # the same lease files, but nobody holds the lock (a run killed by SIGKILL): stale
    (toy.cache / "leases" / "999999-dead.lock").write_text("")
    write_json_atomic(toy.cache / "leases" / "999999-dead.json", {"pid": 999999, "keys": sorted(named)})
    res = c.gc()
    assert res.stale_leases == 1 and res.live_runs == ()
    assert sum(p.parent.name == "b" for p in res.dropped) == 1
    assert not list((toy.cache / "leases").iterdir())


def test_gc_refuses_to_guess_when_a_refs_file_is_unreadable(tmp_path):
    toy = Toy(tmp_path, n=2)
    assert toy.run("run", toy.spec).returncode == 0
    before = set(visible(toy.cache))
    refs = next((toy.cache / "refs").glob("*.json"))
    refs.write_text(refs.read_text()[:40])
    r = toy.run("gc")
    assert r.returncode == 2 and "refs file unreadable" in r.stderr and "nothing dropped" in r.stderr
    assert "Traceback" not in r.stderr and set(visible(toy.cache)) == before


# ----------------------------------------------------------------------------- signals
@pytest.mark.parametrize("sig, to_group, code", [
    (signal.SIGINT, True, 130),    # Ctrl-C in a terminal: the whole foreground group gets it
    (signal.SIGINT, False, 130),   # kill -INT <parent>
    (signal.SIGTERM, False, 143),  # kill <parent>: the workers must not run on
])
def test_a_signal_ends_the_process_group_with_one_line_and_no_temporary_folder(tmp_path, sig, to_group, code):
    toy = Toy(tmp_path, n=4)
    p = toy.start("run", toy.spec, "-j", "2", sleep=60)
    wait_for(lambda: b_started(toy.cache), "stage b to start", p)
    if to_group:
        os.killpg(p.pid, sig)
    else:
        os.kill(p.pid, sig)
    out, err = p.communicate(timeout=60)
    assert p.returncode == code, err
    assert "Traceback" not in out + err
    lines = [ln for ln in err.splitlines() if "interrupt" in ln.lower()]
    assert len(lines) == 1 and err.strip().splitlines()[-1] == lines[0], err
    assert f"interrupted by {signal.Signals(sig).name}" in lines[0]
    assert group_gone(p.pid), "a worker of the interrupted run is still alive"
    for log in (toy.cache / "logs").rglob("b.log"):  # each worker stopped cleanly, once
        assert "Traceback" not in log.read_text() and "interrupted by SIG" in log.read_text(), log.read_text()
    assert not leftovers(toy.cache), leftovers(toy.cache)
    assert not list((toy.cache / "leases").iterdir())
    assert_whole(toy.cache)
    assert len(toy.stale()) == 3 * toy.n - len(visible(toy.cache))  # only the unfinished work


# ----------------------------------------------------------------------------- environment
@contextmanager
def mounted(kind: str, src: Path, dst: Path) -> Iterator[Path]:
    """``kind`` "ro": a read-only bind mount of ``src`` at ``dst``; "tmpfs:SIZE": a small tmpfs.
    Skips the test with the reason when this machine does not let us mount."""
    dst.mkdir(parents=True, exist_ok=True)
    if kind == "ro":
        steps = [["mount", "--bind", str(src), str(dst)], ["mount", "-o", "remount,ro,bind", str(dst)]]
    else:
        steps = [["mount", "-t", "tmpfs", "-o", f"size={kind.split(':', 1)[1]}", "tmpfs", str(dst)]]
    done = 0
    try:
        for cmd in steps:
            try:
                r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
            except (OSError, subprocess.SubprocessError) as exc:
                pytest.skip(f"cannot mount here ({exc})")
            if r.returncode != 0:
                pytest.skip(f"cannot mount here: {' '.join(cmd)}: {r.stderr.strip()}")
            done += 1
        if kind == "ro":
            try:
                (dst / ".probe").write_text("x")
                pytest.skip("the read-only bind mount is writable here")
            except OSError:
                pass
        yield dst
    finally:
        if done:
            subprocess.run(["umount", "-l", str(dst)], capture_output=True, timeout=30)


def test_read_only_cache_fails_in_one_line_and_gc_claims_nothing(tmp_path):
    src = tmp_path / "cache"
    toy = Toy(tmp_path, n=2, cache=src)
    assert toy.run("run", toy.spec).returncode == 0
    assert toy.run("run", toy.spec, "--set", "b.times=3").returncode == 0  # the first b, c: garbage
    with mounted("ro", src, tmp_path / "ro") as ro:
        toy.cache = ro
        before = set(visible(ro))
        for args in (("run", toy.spec, "--set", "b.times=4"), ("run", toy.spec, "--set", "b.times=3")):
            r = toy.run(*args)
            assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
            assert r.stderr.count("\n") == 1 and "not writable" in r.stderr and "Read-only" in r.stderr, r.stderr
        r = toy.run("gc")
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert "nothing dropped" in r.stderr and "dropped /" not in r.stdout, r.stdout + r.stderr
        assert set(visible(ro)) == before
        r = toy.run("gc", "--dry-run")
        assert r.returncode == 0 and r.stdout.count("would drop ") == 4 and "4 cache entries to drop" in r.stdout
        r = toy.run("status", toy.spec, "--set", "b.times=3", "--verify")
        assert r.returncode == 0 and "all fresh" in r.stdout


def test_full_cache_stops_in_one_line_leaves_nothing_half_written_and_loses_nothing(tmp_path):
    with mounted("tmpfs:1m", tmp_path, tmp_path / "small") as small:
        toy = Toy(tmp_path, n=4, cache=small / "cache", reports=small / "reports")
        assert toy.run("run", toy.spec, "--until", "a").returncode == 0
        finished = fingerprint(toy.cache)
        p = toy.start("run", toy.spec, "-j", "2", sleep=1.0)
        wait_for(lambda: b_started(toy.cache), "stage b to start", p)
        with open(small / "filler", "wb", buffering=0) as f:  # fill the disk while b is writing
            try:
                while True:
                    f.write(b"\0" * 4096)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
        refs = next((toy.cache / "refs").glob("*.json"))
        with pytest.raises(OSError):  # the refs write itself fails cleanly on a full disk
            Cache(toy.cache).update_refs(refs.stem, {"s00": {"zz": {"key": "k", "parts": {"x": "y" * 8192}}}})
        out, err = p.communicate(timeout=120)
        assert p.returncode == 2, out + err
        assert "Traceback" not in out + err
        last = err.strip().splitlines()[-1]
        assert last.startswith("error: ") and "No space left on device" in last and "run again" in last, err
        assert not leftovers(small), leftovers(small)
        assert not list((toy.cache / "leases").iterdir())
        assert_whole(toy.cache)
        assert all(fingerprint(toy.cache).get(k) == v for k, v in finished.items())
        json.loads(refs.read_text())
        (small / "filler").unlink()
        todo = toy.stale()
        assert todo and not any(t.startswith("a/") for t in todo)
        r = toy.run("run", toy.spec)
        assert r.returncode == 0 and f"ran {len(todo)} task(s)" in r.stdout, r.stdout + r.stderr


def test_report_write_failure_is_one_line_and_leaves_no_tmp_in_reports(tmp_path, monkeypatch, capsys):
    from pipeline import cli

    toy = Toy(tmp_path, n=1)
    for k, v in toy.env().items():
        monkeypatch.setenv(k, v)

    def full_disk_report(plan, cache, adapter, reports, *more):
        tmp = Path(reports) / f".tmp-{adapter.name}-{os.getpid()}"
        tmp.mkdir(parents=True)
        (tmp / "index.html").write_text("<html")
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp / "summary.md"))

    monkeypatch.setattr(cli, "_report", full_disk_report)
    rc = cli.main(["run", toy.spec, "--params", str(toy.params)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: report of") and "No space left on device" in last
    assert not list(toy.reports.iterdir())
    assert "all fresh" in toy.run("status", toy.spec).stdout  # the finished tasks are kept


@pytest.mark.parametrize("cmd", ["run", "status", "gc", "show"])
def test_cache_naming_a_file_is_one_line(tmp_path, cmd):
    toy = Toy(tmp_path, n=1)
    f = tmp_path / "not-a-folder"
    f.write_text("keep me")
    args = {"run": ("run", toy.spec), "status": ("status", toy.spec), "gc": ("gc",),
            "show": ("show", toy.spec, "s00")}[cmd]
    r = toy.run(*args, "--cache", str(f))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(f) in r.stderr and "expected a folder, got a file" in r.stderr
    assert f.read_text() == "keep me"


def test_params_naming_a_missing_file_is_an_error_naming_it(tmp_path):
    toy = Toy(tmp_path, n=1)
    missing = tmp_path / "typo.yaml"
    for cmd in (("run", toy.spec), ("status", toy.spec)):
        r = subprocess.run([sys.executable, "-m", "pipeline", *cmd, "--params", str(missing)], cwd=ROOT,
                           env=toy.env(), capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and f"{missing}: params file not found" in r.stderr, r.stderr
    assert not visible(toy.cache)
    with pytest.raises(ConfigError, match="typo.yaml: params file not found"):
        load_config({}, missing)


def _checked_stage() -> Stage:
    @dataclasses.dataclass(frozen=True)
    class ZParams:
        resolution: int = 256
        variant: str = "ours"

        def __post_init__(self):
            if self.resolution < 64:
                raise ConfigError(f"resolution must be at least 64, got {self.resolution}")
            if self.variant not in ("ours", "linear"):
                raise ValueError(f"unknown variant {self.variant!r}; expected one of ['ours', 'linear']")

    return Stage(name="z", after=(), params=ZParams, outputs=(), run=lambda i, p, o: None,
                 module=__name__, package="tests")


@pytest.mark.parametrize("where, match", [
    ("set", r"--set z\.resolution: z: resolution must be at least 64, got 8"),
    ("file", r"params\.yaml: z: resolution must be at least 64, got 8"),
])
def test_post_init_checks_become_config_errors_naming_the_section(tmp_path, where, match):
    stages = {"z": _checked_stage()}
    f = tmp_path / "params.yaml"
    if where == "set":
        f.write_text("")
        args = (f, ["z.resolution=8"])
    else:
        f.write_text("z:\n  resolution: 8\n")
        args = (f, [])
    with pytest.raises(ConfigError, match=match):
        load_config(stages, *args)
    with pytest.raises(ConfigError, match=r"z: unknown variant 'typo'"):
        load_config(stages, None, ["z.variant=typo"])
    assert load_config(stages, None, ["z.resolution=64"])["z"].resolution == 64


# ----------------------------------------------------------------------------- integrity
def test_verify_finds_a_damaged_artifact_and_run_verify_rebuilds_only_it(tmp_path):
    toy = Toy(tmp_path, n=3)
    assert toy.run("run", toy.spec).returncode == 0
    paths = dict(ln.split("\t") for ln in toy.run("show", toy.spec, "s01").stdout.splitlines())
    b_txt, c_txt = Path(paths["b/b.txt"]), Path(paths["c/c.txt"])
    good = b_txt.read_text()
    meta = json.loads((b_txt.parent / "meta.json").read_text())
    assert meta["outputs"]["b.txt"]["size"] == len(good.encode()) and len(meta["outputs"]["b.txt"]["sha256"]) == 64
    b_txt.write_text(good[:5])                                   # truncated
    c_txt.write_text(c_txt.read_text().lower())                  # same size, other bytes
    assert "all fresh" in toy.run("status", toy.spec).stdout     # plain status trusts the cache (fast)
    r = toy.run("status", toy.spec, "--verify")
    assert r.returncode == 1, r.stdout + r.stderr
    words = " ".join(r.stdout.split())
    assert f"s01 b stale (damaged: b.txt size 5 (recorded {len(good)}))" in words
    assert "s01 c stale (damaged: c.txt sha256 mismatch)" in words
    assert "2 damaged" in r.stdout
    before = fingerprint(toy.cache)
    r = toy.run("run", toy.spec, "--verify")
    assert r.returncode == 0 and "ran 2 task(s)" in r.stdout, r.stdout + r.stderr
    assert b_txt.read_text() == good and c_txt.read_text() == good.upper()
    after = fingerprint(toy.cache)
    assert {k for k in before if before[k] != after[k]} == {("b", b_txt.parent.name), ("c", c_txt.parent.name)}
    r = toy.run("status", toy.spec, "--verify")
    assert r.returncode == 0 and "none damaged" in r.stdout


def _stubborn(ready) -> None:
    """A worker stuck where signals do not reach Python (here: it ignores SIGTERM)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    ready.send(True)
    time.sleep(120)


def test_a_worker_deaf_to_sigterm_is_killed_after_the_grace_time_and_its_folder_removed(tmp_path, monkeypatch):
    import multiprocessing as mp
    from types import SimpleNamespace

    from pipeline import executor

    monkeypatch.setattr(executor, "GRACE_S", 0.2)
    before = signal.getsignal(signal.SIGINT)   # default_int_handler, or SIG_IGN under nohup
    ctx = mp.get_context("fork")
    ready, child_end = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_stubborn, args=(child_end,))
    p.start()
    assert ready.recv()
    cache = Cache(tmp_path)
    task = SimpleNamespace(stage="b", key="k" * 32, id="b/s00", state="running", error="")
    tmp = cache.tmp_dir("b", task.key, pid=p.pid)
    tmp.mkdir(parents=True)
    (tmp / "b.txt").write_text("partial")
    conn, _ = ctx.Pipe(duplex=False)
    stopped = executor._stop_workers({p.sentinel: (p, conn, task)}, cache)
    assert stopped == [task] and task.state == "failed" and task.error == "interrupted"
    assert not p.is_alive() and p.exitcode == -signal.SIGKILL
    assert not tmp.exists()
    assert signal.getsignal(signal.SIGINT) is before  # the caller's handler is back


def test_write_json_that_fails_to_encode_leaves_neither_the_file_nor_a_part_file(tmp_path):
    from pipeline.io import write_json

    target = tmp_path / "meta.json"
    with pytest.raises(TypeError, match="not JSON serialisable"):
        write_json(target, {"ok": 1, "bad": object()})
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []
    write_json(target, {"ok": 1})  # and a good value still lands
    assert [p.name for p in tmp_path.iterdir()] == ["meta.json"]


def test_read_mask_takes_binary_label_and_soft_masks(tmp_path):
    import numpy as np

    from pipeline.io import read_mask, write_png

    inside = np.zeros((6, 8), bool)
    inside[1:5, 2:6] = True
    for name, img in (("binary", inside * 255), ("label", inside * 1)):
        write_png(tmp_path / f"{name}.png", img.astype(np.uint8))
        assert np.array_equal(read_mask(tmp_path / f"{name}.png"), inside), name
    soft = (inside * 255).astype(np.uint8)
    soft[0, 2:6] = 60       # an anti-aliased rim a quarter covered: outside
    soft[5, 2:6] = 128      # half covered: inside
    write_png(tmp_path / "soft.png", soft)
    want = inside.copy()
    want[5, 2:6] = True
    assert np.array_equal(read_mask(tmp_path / "soft.png"), want)
    write_png(tmp_path / "empty.png", np.zeros((6, 8), np.uint8))
    assert not read_mask(tmp_path / "empty.png").any()
