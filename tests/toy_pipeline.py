"""Run the toy stages on toy samples; a subprocess entry point for the framework tests.

    python tests/toy_pipeline.py CACHE [--sleep S] [-j N] [--samples s1,s2] [--force b]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.cache import Cache  # noqa: E402
from pipeline.config import load_config  # noqa: E402
from pipeline.runner import make_plan, run_plan  # noqa: E402
from pipeline.stage import Sample, load_stages  # noqa: E402

MODULES = ("tests.toy_stages.stage_a", "tests.toy_stages.stage_b", "tests.toy_stages.stage_c")


def toy(cache: str, samples=("s1", "s2"), overrides=(), jobs=1, force=(), run=True):
    stages = load_stages(MODULES)
    params = load_config(stages, None, overrides)
    smp = [Sample("toy", n) for n in samples]
    c = Cache(cache)
    plan = make_plan(stages, params, smp, c, "toy", force=force)
    if not run:
        return plan, None
    return plan, run_plan(plan, stages, params, c, jobs=jobs)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--sleep", type=float, default=0.0)
    ap.add_argument("-j", type=int, default=1)
    ap.add_argument("--samples", default="s1,s2")
    a = ap.parse_args()
    os.environ["TOY_SLEEP"] = str(a.sleep)
    plan, res = toy(a.cache, a.samples.split(","), jobs=a.j)
    print(json.dumps({t.id: t.state for t in res.ran}), flush=True)
    sys.exit(0 if res.ok else 1)
