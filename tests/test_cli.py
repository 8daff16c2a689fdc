"""The command line on the toy stages (``$SPECTRAL_STAGES``) and a ``meshes:`` dataset."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TOY = "tests.toy_stages.stage_a,tests.toy_stages.stage_b,tests.toy_stages.stage_c"
CUBE = """v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"""


@pytest.fixture
def cli(tmp_path):
    data = tmp_path / "scans"
    data.mkdir()
    for n in ("alice", "bob"):
        (data / f"{n}.obj").write_text(CUBE)
    env = dict(os.environ, SPECTRAL_STAGES=TOY, SPECTRAL_CACHE=str(tmp_path / "cache"),
               SPECTRAL_REPORTS=str(tmp_path / "reports"))
    (tmp_path / "empty.yaml").write_text("")  # an empty params file: all defaults

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "pipeline", *args, "--params", str(tmp_path / "empty.yaml")],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)

    run.spec = f"meshes:{data}"
    run.words = lambda text: " ".join(text.split())
    return run


def test_run_status_show_cycle(cli):
    r = cli("status", cli.spec)
    assert r.returncode == 0, r.stderr
    assert "alice a stale (missing (never run))" in cli.words(r.stdout) and "6 of 6 tasks stale" in r.stdout
    r = cli("run", cli.spec, "--dry-run")
    assert "would run a/alice" in r.stdout and "6 of 6 tasks would run" in r.stdout
    r = cli("run", cli.spec, "-j", "2")
    assert r.returncode == 0, r.stderr
    assert "ran 6 task(s)" in r.stdout
    r = cli("run", cli.spec)
    assert "all fresh: nothing to run" in r.stdout
    r = cli("status", cli.spec)
    assert "all fresh" in r.stdout
    r = cli("show", cli.spec, "bob")
    lines = [ln.split("\t") for ln in r.stdout.splitlines()]
    got = {a for a, _ in lines}
    assert {"a/a.txt", "b/b.txt", "c/c.txt", "c/meta.json", "b/log.txt"} <= got
    assert all(Path(p).is_absolute() and Path(p).is_file() for _, p in lines)
    assert Path(dict(lines)["c/c.txt"]).read_text() == "HELLO BOB | HELLO BOB"
    r = cli("status", cli.spec, "--set", "b.times=3")
    out = cli.words(r.stdout)
    assert "alice a fresh" in out
    assert "alice b stale (params changed (times: 2 -> 3))" in out
    assert "alice c stale (input changed (b))" in out
    r = cli("run", cli.spec, "--set", "b.times=3", "--only", "alice")
    assert r.returncode == 0 and "ran 2 task(s)" in r.stdout
    r = cli("run", cli.spec, "--until", "a", "--force", "a", "--only", "bob")
    assert "ran 1 task(s)" in r.stdout


def test_cli_errors_name_what_is_wrong(cli):
    r = cli("run", "nosuchdataset")
    assert r.returncode == 2 and "nosuchdataset" in r.stderr
    r = cli("run", cli.spec, "--set", "b.bogus=1")
    assert r.returncode == 2 and "unknown key(s) b.bogus" in r.stderr
    r = cli("run", cli.spec, "--only", "carol")
    assert r.returncode == 2 and "unknown sample(s) ['carol']" in r.stderr
    r = cli("run", cli.spec, "--until", "zz")
    assert r.returncode == 2 and "unknown stage 'zz'" in r.stderr


def test_failed_sample_exits_nonzero_with_log_path(cli, tmp_path):
    folder = Path(cli.spec.split(":", 1)[1])
    (folder / "bad_one.obj").write_text(CUBE)
    r = cli("run", cli.spec)
    assert r.returncode == 1
    assert "b/bad_one: " in r.stderr and "this toy sample is bad on purpose" in r.stderr
    assert "log: " in r.stderr and "c/bad_one: skipped: upstream b failed" in r.stderr
    log = [ln.split("log: ", 1)[1] for ln in r.stderr.splitlines() if "log: " in ln][0]
    assert Path(log).is_file() and "InputError" in Path(log).read_text()


# --------------------------------------------------------------------------- progress (issue 17 item 6)
class _T:
    """The fields of a runner Task that the progress bar reads."""

    def __init__(self, stage, state, wall_s=0.0, started=0.0, name="s"):
        self.stage, self.state, self.wall_s, self.started = stage, state, wall_s, started
        self.fresh, self.error, self.id = False, "", f"{stage}/{name}"


class _Plan:
    def __init__(self, tasks):
        self.tasks = {(t.id, i): t for i, t in enumerate(tasks)}


def test_eta_from_the_mean_time_of_each_stage():
    from pipeline.progress import eta_seconds

    tasks = [_T("a", "done", 2.0), _T("a", "done", 4.0), _T("b", "done", 10.0),
             _T("a", "pending"), _T("b", "pending"), _T("c", "pending"),     # c: none finished -> overall mean
             _T("b", "running", started=96.0)]                              # 4 s of its 10 spent
    overall = (2.0 + 4.0 + 10.0) / 3
    assert eta_seconds(tasks, now=100.0, parallel=1) == pytest.approx(3.0 + 10.0 + overall + 6.0)
    assert eta_seconds(tasks, now=100.0, parallel=2) == pytest.approx((3.0 + 10.0 + overall + 6.0) / 2)
    assert eta_seconds([_T("a", "pending"), _T("a", "running")], now=1.0, parallel=1) is None
    assert eta_seconds([_T("a", "done", 1.0), _T("a", "running", started=0.0)], now=5.0, parallel=1) == 0.0


def test_a_piped_run_writes_a_status_line_every_few_seconds():
    import io

    from pipeline.progress import Progress

    now = [0.0]
    out = io.StringIO()
    done, running = _T("a", "done", 2.0, name="x"), _T("a", "running", started=2.0, name="y")
    plan = _Plan([done, running, _T("a", "pending", name="z")])
    bar = Progress(3, stream=out, status_every=5.0, clock=lambda: now[0])
    now[0] = 4.0
    bar.update(plan, None)
    assert out.getvalue() == ""                                    # 4 s < 5 s since the start
    now[0] = 6.0
    bar.update(plan, None)
    line = out.getvalue()
    assert line.count("\n") == 1 and "running a/y 4s" in line and "1/3" in line and "ETA 2s" in line
    bar.update(plan, done)                                         # a finished task: its line
    assert out.getvalue().count("\n") == 2 and "done a/x 2.0s" in out.getvalue()
    now[0] = 8.0
    bar.update(plan, None)
    assert out.getvalue().count("\n") == 2                         # 2 s since the last line
    quiet = io.StringIO()
    bar = Progress(3, stream=quiet, status_every=0, clock=lambda: now[0])
    now[0] = 100.0
    bar.update(plan, None)
    assert quiet.getvalue() == ""


def test_the_terminal_bar_shows_the_eta():
    import io

    from pipeline.progress import Progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    out = Tty()
    plan = _Plan([_T("a", "done", 30.0, name="x"), _T("a", "pending", name="y")])
    Progress(2, stream=out, clock=lambda: 0.0).update(plan, None)
    assert "ETA 30s" in out.getvalue() and out.getvalue().startswith("\r")


def test_a_long_task_is_not_silent_when_piped(cli, tmp_path):
    env_sleep = dict(os.environ, TOY_SLEEP="3")
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", cli.spec, "--only", "alice", "--status-every", "0.5",
                        "--params", str(tmp_path / "empty.yaml")], cwd=ROOT, capture_output=True, text=True,
                       timeout=120, env=dict(env_sleep, SPECTRAL_STAGES=TOY, SPECTRAL_CACHE=str(tmp_path / "cache"),
                                             SPECTRAL_REPORTS=str(tmp_path / "reports")))
    assert r.returncode == 0, r.stderr
    assert re.search(r"\] 1/3 .* running b/alice \d+s", r.stderr), r.stderr


def test_a_dataset_whose_every_sample_fails_still_gets_a_report_of_the_failures(tmp_path):
    """The real stages on a folder whose only scan is unreadable: prepare fails, the run exits
    non-zero, and the report says nothing was reconstructed and why, with no empty metric table."""
    data = tmp_path / "scans"
    data.mkdir()
    (data / "broken.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n")
    env = {k: v for k, v in os.environ.items() if k != "SPECTRAL_STAGES"}
    env.update(SPECTRAL_CACHE=str(tmp_path / "cache"), SPECTRAL_REPORTS=str(tmp_path / "reports"))
    (tmp_path / "empty.yaml").write_text("")
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", f"meshes:{data}", "--params", str(tmp_path / "empty.yaml")],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr
    (md,) = (tmp_path / "reports").glob("*/summary.md")
    text = md.read_text()
    assert "no sample was reconstructed; 1 failed" in text
    assert "## Failed" in text and "broken" in text and "not a readable mesh" in text
    assert "Chamfer (cm)" not in text
    assert (md.parent / "index.html").is_file() and "not a readable mesh" in (md.parent / "index.html").read_text()


def test_thread_defaults_split_the_cores_and_make_openmp_wait_passively(monkeypatch):
    """``python -m pipeline`` sets BLAS / OpenMP threads to cores // jobs and OpenMP's waiting
    threads to sleep (spinning ones slowed the network 3.6x with a second process on the machine)."""
    import pipeline.__main__ as entry

    monkeypatch.setattr(entry.os, "cpu_count", lambda: 8)
    d = entry.thread_defaults(["run", "synthetic", "-j", "4"])
    assert d["OMP_NUM_THREADS"] == d["OPENBLAS_NUM_THREADS"] == d["MKL_NUM_THREADS"] == "2"
    assert d["OMP_WAIT_POLICY"] == "PASSIVE"
    assert entry.thread_defaults(["run", "x", "--jobs=8"])["OMP_NUM_THREADS"] == "1"
    assert entry.thread_defaults(["run", "x"])["OMP_NUM_THREADS"] == "8"
