"""Toy stage after ``a``: sleeps ``$TOY_SLEEP`` seconds (to be killed), fails for samples named ``bad*``."""
import os
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError
from pipeline.stage import Inputs, stage


@dataclass(frozen=True)
class BParams:
    times: int = 2


@stage(name="b", after=("a",), params=BParams, outputs=("b.txt", "maybe.txt?"))
def run(inputs: Inputs, params: BParams, out: Path) -> None:
    """Repeat a.txt ``times`` times."""
    src = inputs["a"] / "a.txt"
    if inputs.sample.name.startswith("bad"):
        raise InputError(src, "this toy sample is bad on purpose")
    (out / "b.txt").write_text("partial")
    time.sleep(float(os.environ.get("TOY_SLEEP", "0")))
    (out / "b.txt").write_text(" | ".join([src.read_text()] * params.times))
