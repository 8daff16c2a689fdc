"""The command line on the toy stages (``$SPECTRAL_STAGES``) and a ``meshes:`` dataset."""
from __future__ import annotations

import os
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
