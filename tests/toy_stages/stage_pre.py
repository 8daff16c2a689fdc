"""Toy stage after ``a`` that declares a preload: records whether its module was already
imported when the task started (the runner imports it while ``a`` runs, or a warm process
does), and the pid of the process it ran in."""
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.stage import Inputs, stage

HEAVY = "tests.toy_stages.heavy"


@dataclass(frozen=True)
class PreParams:
    preload: bool = True


def _preload(params: PreParams) -> tuple[str, ...]:
    return (HEAVY,) if params.preload else ()


@stage(name="pre", after=("a",), params=PreParams, outputs=("pre.txt",), preload=_preload)
def run(inputs: Inputs, params: PreParams, out: Path) -> None:
    """Write ``loaded`` or ``not loaded``, then import the module itself."""
    state = "loaded" if HEAVY in sys.modules else "not loaded"
    import tests.toy_stages.heavy  # noqa: F401
    (out / "pre.txt").write_text(f"{state} {os.getpid()}")
