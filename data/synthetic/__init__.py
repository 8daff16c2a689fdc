"""The bundled ``synthetic`` dataset: clothed anny people (see README.md and generate.py).

Importing this package needs neither anny nor the model build; only ``generate`` does.
"""

from pathlib import Path

HERE = Path(__file__).resolve().parent
MESHES = HERE / "meshes"
PICTURES = HERE / "pictures"
SEEDS = HERE / "seeds.json"
