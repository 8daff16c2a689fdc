"""Framework tests: config, cache keys, staleness, failure isolation, locking, SIGKILL safety."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from pipeline.cache import Cache
from pipeline.config import load_config, parse_override
from pipeline.errors import ConfigError
from pipeline.keys import code_files, code_hash
from pipeline.stage import load_stages
from tests.toy_pipeline import MODULES, toy

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


# ----------------------------------------------------------------------------- config
def test_config_defaults_and_override_types():
    stages = load_stages(MODULES)
    p = load_config(stages, None, ["b.times=3", "c.upper=false"])
    assert p["b"].times == 3 and p["c"].upper is False
    assert p["a"].word == "hello"
    with pytest.raises(dataclasses.FrozenInstanceError):
        p["b"].times = 4


@pytest.mark.parametrize("override, match", [
    ("b.nope=1", r"unknown key\(s\) b\.nope"),
    ("zz.k=1", "unknown stage 'zz'"),
    ("b.times=abc", r"b\.times: expected an integer, got 'abc'"),
    ("b.times=1.5", "expected an integer"),
    ("c.upper=3", "expected true/false"),
    ("btimes=3", "STAGE.KEY=VALUE"),
])
def test_config_errors(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(load_stages(MODULES), None, [override])


def test_list_params_take_a_yaml_list_or_comma_separated_words():
    from pipeline.stage import STAGE_MODULES
    stages = load_stages(STAGE_MODULES)
    assert load_config(stages, None, ["complete.variants=[ours, poisson]"])["complete"].variants == ("ours", "poisson")
    assert load_config(stages, None, ["complete.variants=ours,linear"])["complete"].variants == ("ours", "linear")
    assert load_config(stages, None, ["evaluate.variants=ours"])["evaluate"].variants == ("ours",)
    with pytest.raises(ConfigError, match="expected a list, got 3"):
        load_config(stages, None, ["complete.variants=3"])


def test_float_params_take_exponents_without_a_dot():
    from pipeline.stage import STAGE_MODULES
    stages = load_stages(STAGE_MODULES)
    assert load_config(stages, None, ["depth.prior_weight=1e-5"])["depth"].prior_weight == 1e-5
    assert load_config(stages, None, ["depth.prior_weight=2.5E-3"])["depth"].prior_weight == 2.5e-3
    with pytest.raises(ConfigError, match="depth.prior_weight: expected a number, got 'abc'"):
        load_config(stages, None, ["depth.prior_weight=abc"])


def test_config_file_unknown_section_and_key(tmp_path):
    stages = load_stages(MODULES)
    f = tmp_path / "params.yaml"
    f.write_text("a:\n  word: hi\nq:\n  x: 1\n")
    with pytest.raises(ConfigError, match=r"params.yaml: unknown section\(s\) \['q'\]"):
        load_config(stages, f)
    f.write_text("a:\n  wrod: hi\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) a\.wrod; a has word"):
        load_config(stages, f)
    f.write_text("a:\n  word: hi\n")
    assert load_config(stages, f)["a"].word == "hi"


def test_parse_override_yaml_values():
    assert parse_override("normals.resolution=256") == ("normals", "resolution", 256)
    assert parse_override("complete.variants=[ours, linear]") == ("complete", "variants", ["ours", "linear"])


def test_project_params_yaml_is_valid_and_complete():
    """params.yaml validates and names every parameter (so `dvc params diff` sees them all)."""
    import yaml

    stages = load_stages()
    load_config(stages, ROOT / "params.yaml")
    raw = yaml.safe_load((ROOT / "params.yaml").read_text())
    for name, st in stages.items():
        missing = {f.name for f in dataclasses.fields(st.params)} - set(raw.get(name) or {})
        assert not missing, f"params.yaml lacks {name}.{sorted(missing)}: run `python -m pipeline params`"


# ----------------------------------------------------------------------------- runner
def _states(res):
    return {t.id: t.state for t in res.ran}


def test_rerun_is_fresh_and_param_change_reruns_only_downstream(tmp_path):
    plan, res = toy(tmp_path)
    assert res.ok and len(res.ran) == 6
    plan, res = toy(tmp_path)
    assert res.ran == [] and all(t.fresh for t in plan.tasks.values())
    plan, _ = toy(tmp_path, overrides=["b.times=3"], run=False)
    stale = {t.id: t.reason for t in plan.stale}
    assert set(stale) == {"b/s1", "b/s2", "c/s1", "c/s2"}
    assert "params changed (times: 2 -> 3)" in stale["b/s1"]
    assert "input changed (b)" in stale["c/s1"]
    plan, res = toy(tmp_path, overrides=["b.times=3"])
    assert set(_states(res)) == {"b/s1", "b/s2", "c/s1", "c/s2"}
    c = Cache(tmp_path)
    t = plan.tasks[("s1", "c")]
    assert (c.artifact("c", t.key) / "c.txt").read_text() == "HELLO S1 | HELLO S1 | HELLO S1"


def test_meta_json_records_key_parts_and_resources(tmp_path):
    plan, res = toy(tmp_path, samples=("s1",))
    t = plan.tasks[("s1", "b")]
    meta = json.loads((Cache(tmp_path).artifact("b", t.key) / "meta.json").read_text())
    assert meta["key"] == t.key and meta["params"] == {"times": 2}
    assert meta["key_parts"]["inputs"] == {"a": plan.tasks[("s1", "a")].key}
    assert meta["wall_s"] >= 0 and meta["peak_mb"] > 1 and "python" in meta["libraries"]
    assert (Cache(tmp_path).artifact("b", t.key) / "log.txt").is_file()


@pytest.mark.parametrize("preload", [True, False])
def test_runner_preloads_a_stage_module_while_other_tasks_run(tmp_path, monkeypatch, preload):
    """A stage's ``preload`` modules are imported by the runner while the upstream task runs,
    so its forked task finds them loaded; without the declaration the task imports them itself.
    meta.json records the task's resident size at its start (what it shares with the runner)."""
    import sys

    from pipeline.config import load_config
    from pipeline.runner import make_plan, run_plan
    from pipeline.stage import Sample, load_stages

    sys.modules.pop("tests.toy_stages.heavy", None)
    stages = load_stages(("tests.toy_stages.stage_a", "tests.toy_stages.stage_pre"))
    params = load_config(stages, None, [f"pre.preload={str(preload).lower()}"])
    cache = Cache(tmp_path)
    plan = make_plan(stages, params, [Sample("toy", "s1")], cache, "toy")
    assert run_plan(plan, stages, params, cache, jobs=1).ok
    art = cache.artifact("pre", plan.tasks[("s1", "pre")].key)
    assert (art / "pre.txt").read_text().rsplit(" ", 1)[0] == ("loaded" if preload else "not loaded")
    assert ("tests.toy_stages.heavy" in sys.modules) == preload     # imported here, in the runner
    meta = json.loads((art / "meta.json").read_text())
    assert 1 < meta["start_mb"] <= meta["peak_mb"] + 1.0      # (the kernel updates the peak lazily)
    sys.modules.pop("tests.toy_stages.heavy", None)


def _pre_plan(tmp_path):
    from pipeline.config import load_config
    from pipeline.runner import make_plan
    from pipeline.stage import Sample, load_stages

    stages = load_stages(("tests.toy_stages.stage_a", "tests.toy_stages.stage_pre"))
    params = load_config(stages, None, [])
    cache = Cache(tmp_path)
    return stages, params, cache, make_plan(stages, params, [Sample("toy", "s1")], cache, "toy")


@pytest.mark.parametrize("alive", [True, False])
def test_warm_process_runs_the_task_that_preloads_its_modules(tmp_path, alive):
    """A warm process started before the plan imports the slow module and runs the first task
    that preloads it (its pid in the output; the runner itself never imports the module); when
    it has died meanwhile the task is forked as usual and still succeeds."""
    import sys

    from pipeline.executor import start_warm
    from pipeline.runner import run_plan

    sys.modules.pop("tests.toy_stages.heavy", None)
    stages, params, cache, plan = _pre_plan(tmp_path)
    warm = start_warm(stages, params, modules=("tests.toy_stages.heavy", "not_a_module_anywhere"))
    assert warm is not None and warm.modules == {"tests.toy_stages.heavy"}
    pid = warm.proc.pid
    if not alive:
        warm.proc.kill()
        warm.proc.join()
    try:
        assert run_plan(plan, stages, params, cache, jobs=1, warm=warm).ok
    finally:
        warm.close()
    state, ran_in = (cache.artifact("pre", plan.tasks[("s1", "pre")].key) / "pre.txt").read_text().rsplit(" ", 1)
    assert (state, int(ran_in) == pid) == (("loaded", True) if alive else ("not loaded", False))
    assert "tests.toy_stages.heavy" not in sys.modules
    assert not warm.proc.is_alive()


def test_unused_warm_process_ends_on_close(tmp_path):
    """No stage preloads the module: no warm process; one that no task took exits on close."""
    from pipeline.executor import WarmProcess, start_warm

    stages, params, _, _ = _pre_plan(tmp_path)
    assert start_warm(stages, params, modules=("json_nowhere_preloaded",)) is None
    w = WarmProcess(("tests.toy_stages.heavy",))
    assert w.proc.is_alive()
    w.close()
    assert not w.proc.is_alive() and w.proc.exitcode is not None
    assert not w.take(("anything",))                  # a closed one takes no task


def test_early_warm_process_is_kept_only_when_a_stage_needs_it(tmp_path):
    """start_warm_early starts before any stage is loaded, with the installed modules alone;
    ``needed`` says whether the loaded stages preload them (here stage_pre preloads the toy heavy
    module, stage_a alone does not); an early process the runner then uses runs that task."""
    import sys

    from pipeline.executor import start_warm_early
    from pipeline.runner import run_plan

    sys.modules.pop("tests.toy_stages.heavy", None)
    assert start_warm_early(modules=("not_a_module_anywhere",)) is None
    stages, params, cache, plan = _pre_plan(tmp_path)
    warm = start_warm_early(modules=("tests.toy_stages.heavy", "not_a_module_anywhere"))
    try:
        assert warm is not None and warm.modules == {"tests.toy_stages.heavy"}
        only_a = {"a": stages["a"]}
        assert warm.needed(stages, params) and not warm.needed(only_a, params)
        assert run_plan(plan, stages, params, cache, jobs=1, warm=warm).ok
    finally:
        warm.close()
    state, ran_in = (cache.artifact("pre", plan.tasks[("s1", "pre")].key) / "pre.txt").read_text().rsplit(" ", 1)
    assert (state, int(ran_in)) == ("loaded", warm.proc.pid)
    assert "tests.toy_stages.heavy" not in sys.modules


def test_failure_is_isolated_and_reported(tmp_path):
    plan, res = toy(tmp_path, samples=("s1", "bad1", "s2"), jobs=2)
    assert not res.ok
    st = {t.id: t.state for t in plan.tasks.values()}
    assert st["b/bad1"] == "failed" and st["c/bad1"] == "skipped"
    assert st["c/s1"] == "done" and st["c/s2"] == "done"
    bad = plan.tasks[("bad1", "b")]
    assert "a.txt: this toy sample is bad on purpose" in bad.error
    assert "InputError" in Path(bad.log).read_text()
    assert not any(p.name.startswith(".tmp-") for p in (tmp_path / "b").iterdir())


def test_force_reruns_stage_and_downstream(tmp_path):
    toy(tmp_path, samples=("s1",))
    plan, res = toy(tmp_path, samples=("s1",), force=("b",))
    assert set(_states(res)) == {"b/s1", "c/s1"} and res.ok


def test_code_change_makes_stage_stale(tmp_path, monkeypatch):
    pkg = tmp_path / "mypkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("X = 1\n")
    (pkg / "stage_z.py").write_text(textwrap.dedent("""
        from dataclasses import dataclass
        from pipeline.stage import stage
        from pipeline import io
        from . import helper

        @dataclass(frozen=True)
        class P:
            n: int = 1

        @stage(name="z", params=P, outputs=("z.txt",))
        def run(inputs, params, out):
            (out / "z.txt").write_text(str(helper.X))
        """))
    monkeypatch.syspath_prepend(str(tmp_path))
    st = load_stages(("mypkg.stage_z",))["z"]
    files = {f.name for f in code_files(st)}
    assert {"stage_z.py", "helper.py", "io.py", "stage.py", "errors.py"} <= files
    h1 = code_hash(st)
    time.sleep(0.01)
    (pkg / "helper.py").write_text("X = 2\n")
    assert code_hash(st) != h1


def test_imports_found_in_every_statement_body(tmp_path):
    """The code hash's import scan visits statements only: imports nested in functions,
    classes, if / try / except / finally / with / for / while / match bodies are all found, the
    same set a walk of the whole tree finds."""
    import ast

    from pipeline.keys import _imports_of

    src = textwrap.dedent("""
        import a0
        def f():
            import a1
            class C:
                def g(self):
                    from pkg import a2
        if x:
            import a3
        else:
            import a4
        try:
            import a5
        except ImportError:
            import a6
        finally:
            import a7
        with open(p):
            import a8
        for i in y:
            import a9
        while z:
            from . import a10
        match v:
            case 1:
                import a11
        lam = (lambda: 0) if w else None
    """)
    path = tmp_path / "m.py"
    path.write_text(src)
    found = _imports_of(path, "top.m")
    want = {f"a{i}" for i in (0, 1, 3, 4, 5, 6, 7, 8, 9, 11)} | {"pkg", "pkg.a2", "top", "top.a10"}
    assert found == want
    n_walk = sum(isinstance(n, (ast.Import, ast.ImportFrom)) for n in ast.walk(ast.parse(src)))
    assert n_walk == 12


def test_gc_drops_unreferenced(tmp_path):
    toy(tmp_path, samples=("s1",))
    toy(tmp_path, samples=("s1",), overrides=["b.times=5"])  # refs now point at the new b and c
    c = Cache(tmp_path)
    before = {(s, k) for s, k, _ in c.entries()}
    assert len(c.gc(dry_run=True).dropped) == 2
    assert {(s, k) for s, k, _ in c.entries()} == before  # a dry run drops nothing
    dropped = c.gc().dropped
    assert len(dropped) == 2  # the old b and c of s1
    after = {(s, k) for s, k, _ in c.entries()}
    assert after == before - {(p.parent.name, p.name) for p in dropped}
    plan, res = toy(tmp_path, samples=("s1",), overrides=["b.times=5"])
    assert res.ran == []


# ----------------------------------------------------------------------------- processes
def _toy_proc(cache: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([PY, str(ROOT / "tests" / "toy_pipeline.py"), str(cache), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, cwd=ROOT)


def test_two_concurrent_runs_do_not_corrupt_the_cache(tmp_path):
    p1 = _toy_proc(tmp_path, "--sleep", "1.0", "-j", "2")
    p2 = _toy_proc(tmp_path, "--sleep", "1.0", "-j", "2")
    out1, _ = p1.communicate(timeout=120)
    out2, _ = p2.communicate(timeout=120)
    assert p1.returncode == 0 and p2.returncode == 0
    s1, s2 = json.loads(out1.strip().splitlines()[-1]), json.loads(out2.strip().splitlines()[-1])
    # every task was built exactly once; the other run found it made
    for tid in set(s1) | set(s2):
        states = [s.get(tid) for s in (s1, s2)]
        assert states.count("done") == 1, (tid, states)
    plan, _ = toy(tmp_path, run=False)
    c = Cache(tmp_path)
    for t in plan.tasks.values():
        assert t.fresh
        assert json.loads((c.artifact(t.stage, t.key) / "meta.json").read_text())["key"] == t.key
    t = plan.tasks[("s2", "c")]
    assert (c.artifact("c", t.key) / "c.txt").read_text() == "HELLO S2 | HELLO S2"
    assert len(list((tmp_path / "b").glob("[!.]*"))) == 2


def test_sigkill_mid_task_leaves_no_partial_artifact(tmp_path):
    p = _toy_proc(tmp_path, "--sleep", "30", "--samples", "s1")
    deadline = time.time() + 60
    while time.time() < deadline and not list((tmp_path / "b").glob(".tmp-*/b.txt")):
        time.sleep(0.05)
    assert list((tmp_path / "b").glob(".tmp-*/b.txt")), "task b never started"
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    plan, _ = toy(tmp_path, samples=("s1",), run=False)
    c = Cache(tmp_path)
    assert c.exists("a", plan.tasks[("s1", "a")].key)
    assert not c.exists("b", plan.tasks[("s1", "b")].key)
    assert not (c.artifact("b", plan.tasks[("s1", "b")].key)).exists()  # nothing visible
    assert [t.id for t in plan.stale] == ["b/s1", "c/s1"]
    plan, res = toy(tmp_path, samples=("s1",))
    assert _states(res) == {"b/s1": "done", "c/s1": "done"}
    assert not list((tmp_path / "b").glob(".tmp-*"))  # the leftover was cleaned


# ----------------------------------------------------------------------------- dvc
def test_dvc_yaml_matches_registry():
    from pipeline.dvc import dvc_yaml

    committed = (ROOT / "dvc.yaml").read_text()
    assert committed == dvc_yaml(load_stages()), "dvc.yaml drifted: run `python -m pipeline dvc > dvc.yaml`"
    import yaml
    doc = yaml.safe_load(committed)
    assert list(doc["stages"]) == list(load_stages())
