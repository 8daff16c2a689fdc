"""Reading ``normals.json``: where the normal maps of a sample came from.

The normals stage writes the record (:func:`stages.normals.stage.provenance`, plus the body
prior's ``prior_source``); ``depth`` (exact rendered maps skip the rim term and the band),
``stitch`` (a fitted prior sets relative offsets only) and ``evaluate`` (every number says which
normals it rests on) read it here, with one contract:

- no folder or no file (artifacts of an older version): the ``unknown`` record;
- a file that is not a JSON object with a non-empty ``source``: :class:`pipeline.errors.InputError`
  naming the file (a damaged cache entry is an error, not a silent "unknown").
"""
from __future__ import annotations

from pathlib import Path

from pipeline.errors import InputError
from pipeline.io import read_json

FILENAME = "normals.json"
UNKNOWN = {"source": "unknown", "label": "normals of unknown source"}


def read_provenance(normals_dir: Path | None) -> dict:
    """The ``normals.json`` record in ``normals_dir`` (a new dict), or a copy of :data:`UNKNOWN`.

    Raises
    ------
    InputError
        the file is there but is not valid JSON, not an object, or has no ``source``.
    """
    if normals_dir is None:
        return dict(UNKNOWN)
    p = Path(normals_dir) / FILENAME
    if not p.is_file():
        return dict(UNKNOWN)
    d = read_json(p)
    if not isinstance(d, dict):
        raise InputError(p, f"expected a JSON object, got {type(d).__name__}")
    if not isinstance(d.get("source"), str) or not d["source"]:
        raise InputError(p, f"expected a non-empty string 'source', got {d.get('source')!r}")
    return d
