"""Toy ``evaluate`` after ``b`` (for the DVC test): a metrics.json shaped like the real
evaluation's, whose numbers follow ``b.times`` (through the length of b.txt)."""
from dataclasses import dataclass
from pathlib import Path

from pipeline.io import write_json
from pipeline.stage import Inputs, stage


@dataclass(frozen=True)
class EvalParams:
    variants: tuple[str, ...] = ("ours", "linear")
    scale: float = 0.01


@stage(name="evaluate", after=("b",), params=EvalParams, outputs=("metrics.json",))
def run(inputs: Inputs, params: EvalParams, out: Path) -> None:
    """Per variant: chamfer_cm, p2s_cm, normal proportional to the length of b.txt."""
    n = len((inputs["b"] / "b.txt").read_text())
    variants = {v: {"chamfer_cm": params.scale * n * (k + 1), "p2s_cm": params.scale * n * (k + 2),
                    "s2p_cm": params.scale * n * k, "normal": 0.001 * n * (k + 1), "vertices": n}
                for k, v in enumerate(params.variants)}
    write_json(out / "metrics.json", {
        "sample": inputs.sample.name, "dataset": inputs.sample.dataset, "ground_truth": True,
        "protocol": {"n_samples": 10, "seed": 0, "image_size": 8, "registration": "none"},
        "normals": {"source": "render", "label": "toy normals"}, "variants": variants})
