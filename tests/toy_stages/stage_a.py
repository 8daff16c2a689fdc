"""Toy root stage: writes the sample name and a parameter."""
from dataclasses import dataclass
from pathlib import Path

from pipeline.stage import Inputs, stage


@dataclass(frozen=True)
class AParams:
    word: str = "hello"


@stage(name="a", params=AParams, outputs=("a.txt",))
def run(inputs: Inputs, params: AParams, out: Path) -> None:
    """Write ``<word> <sample>``."""
    (out / "a.txt").write_text(f"{params.word} {inputs.sample.name}")
