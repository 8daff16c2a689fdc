"""Toy stage after ``b``."""
from dataclasses import dataclass
from pathlib import Path

from pipeline.stage import Inputs, stage


@dataclass(frozen=True)
class CParams:
    upper: bool = True


@stage(name="c", after=("b",), params=CParams, outputs=("c.txt",))
def run(inputs: Inputs, params: CParams, out: Path) -> None:
    """Upper-case b.txt."""
    t = (inputs["b"] / "b.txt").read_text()
    (out / "c.txt").write_text(t.upper() if params.upper else t)
