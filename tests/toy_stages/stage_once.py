"""Toy stage after ``a`` for the worker-death test: sleeps once, on the first attempt only.

When ``$TOY_ONCE_MARKER`` names a file that does not exist yet, the task creates it and sleeps
``$TOY_ONCE_SLEEP`` seconds (default 120) between writing a partial ``once.txt`` and the whole
one, which is where a test kills its worker; every later attempt finds the marker and does not
sleep.
"""
import os
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.stage import Inputs, stage


@dataclass(frozen=True)
class OnceParams:
    suffix: str = "!"


@stage(name="once", after=("a",), params=OnceParams, outputs=("once.txt",))
def run(inputs: Inputs, params: OnceParams, out: Path) -> None:
    """``a.txt`` + suffix, after one long sleep on the first attempt."""
    (out / "once.txt").write_text("partial")
    marker = os.environ.get("TOY_ONCE_MARKER")
    if marker:
        try:
            os.close(os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
            time.sleep(float(os.environ.get("TOY_ONCE_SLEEP", "120")))
        except FileExistsError:
            pass
    (out / "once.txt").write_text((inputs["a"] / "a.txt").read_text() + params.suffix)
