"""Dataset adapters: a dataset spec (``synthetic``, ``meshes:PATH``, ``images:PATH``, ``cape``)
becomes a list of :class:`pipeline.stage.Sample`.

Specs
-----
``synthetic``
    The bundled people, ``data/synthetic/meshes/<name>.ply`` with ``<name>_body.ply`` beside
    each (read like ``meshes:``).
``meshes:PATH``
    A folder of scans ``NAME.obj|.ply|.off``; an optional ``NAME_body.obj|.ply|.off`` beside a
    scan is its body prior (and not a sample itself). ``Sample.files = {"scan": ..., "body": ...}``.
    Scans are assumed in metres, +Z up, facing -Y (the anny frame). A ``dataset.json`` in the
    folder changes that for every scan of the folder, e.g.::

        {"up": "y", "front": "+z", "scale": 0.001, "yaw_deg": 0.0}

    ``up`` is one of x / y / z, ``front`` one of +-x / +-y / +-z (the direction the person
    faces), ``scale`` multiplies the coordinates into metres (0.001 for millimetres), and
    ``yaw_deg`` turns the person about ``up`` before the front view. They land in
    ``Sample.extra``.
``images:PATH``
    In-the-wild images, no ground truth: ``NAME.png`` (or .jpg), optional ``NAME_mask.png``
    (otherwise the image's alpha channel is the mask), optional normal maps from another tool
    ``NAME_normal_front.{exr,png}`` / ``NAME_normal_back.{exr,png}`` in the ICON / ECON
    convention (DESIGN §2; EXR wins when both exist), optional ``NAME_body.{obj,ply,off}``
    in the image's camera frame.
``cape`` / ``cape:PATH``
    CAPE, read by :mod:`data.cape` (``CapeAdapter``) from ``data/cape/`` or ``PATH``.

Adding a dataset is one line in :data:`ADAPTERS`.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Callable

from pipeline.errors import ConfigError, InputError
from pipeline.stage import Sample

ROOT = Path(__file__).resolve().parents[1]
MESH_EXTS = (".obj", ".ply", ".off")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
NORMAL_EXTS = (".exr", ".png")  # the lossless float form first when both exist
_AUX_SUFFIXES = ("_mask", "_normal_front", "_normal_back", "_body")
_DATASET_JSON_KEYS = {"up": str, "front": str, "scale": (int, float), "yaw_deg": (int, float)}


def slug(text: str) -> str:
    """A file-system safe version of ``text``: runs of other characters become one ``-``."""
    s = re.sub(r"[^A-Za-z0-9._]+", "-", text).strip("-.")
    return s or "dataset"


class Adapter:
    """A dataset: its spec, a file-system safe name and its samples."""

    def __init__(self, spec: str):
        self.spec = spec

    @property
    def name(self) -> str:
        """File-system safe slug of the spec (``meshes:/data/x`` -> ``meshes-data-x``)."""
        return slug(self.spec)

    def samples(self) -> list[Sample]:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.spec!r})"


def _folder(path: Path, spec: str) -> Path:
    if not path.is_dir():
        raise InputError(path, f"dataset folder of {spec!r} not found")
    return path


def _find(folder: Path, stem: str, exts: tuple[str, ...]) -> Path | None:
    for ext in exts:
        for cand in (folder / f"{stem}{ext}", folder / f"{stem}{ext.upper()}"):
            if cand.is_file():
                return cand
    return None


def _unique_names(paths: list[Path], folder: Path) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for p in paths:
        n = slug(p.stem)
        if n in out:
            raise InputError(folder, f"two samples would be named {n!r}: {out[n].name} and {p.name}")
        out[n] = p
    return out


class MeshFolderAdapter(Adapter):
    """``meshes:PATH`` (and ``synthetic``): a folder of scans with optional ``NAME_body.*`` priors."""

    def __init__(self, spec: str, folder: Path):
        super().__init__(spec)
        self.folder = folder

    def frame(self) -> dict[str, Any]:
        """The folder's frame settings: defaults overridden by ``dataset.json`` (validated)."""
        extra: dict[str, Any] = {"yaw_deg": 0.0, "up": "z", "front": "-y", "scale": 1.0}
        js = self.folder / "dataset.json"
        if js.is_file():
            from pipeline.io import read_json

            d = read_json(js)
            if not isinstance(d, dict):
                raise InputError(js, f"expected a JSON object, got {type(d).__name__}")
            unknown = sorted(set(d) - set(_DATASET_JSON_KEYS))
            if unknown:
                raise InputError(js, f"unknown keys {unknown}; expected some of {sorted(_DATASET_JSON_KEYS)}")
            for k, v in d.items():
                if not isinstance(v, _DATASET_JSON_KEYS[k]) or isinstance(v, bool):
                    raise InputError(js, f"{k!r} has the wrong type: got {v!r}")
            extra.update(d)
            if extra["up"] not in ("x", "y", "z"):
                raise InputError(js, f"'up' must be x, y or z, got {extra['up']!r}")
            if extra["front"].lstrip("+-") not in ("x", "y", "z") or len(extra["front"]) > 2:
                raise InputError(js, f"'front' must be one of +-x, +-y, +-z, got {extra['front']!r}")
            if extra["front"].lstrip("+-") == extra["up"]:
                raise InputError(js, f"'front' {extra['front']!r} must differ from 'up' {extra['up']!r}")
            if not extra["scale"] > 0:
                raise InputError(js, f"'scale' must be positive, got {extra['scale']!r}")
            extra["scale"] = float(extra["scale"])
            extra["yaw_deg"] = float(extra["yaw_deg"])
        return extra

    def samples(self) -> list[Sample]:
        folder = _folder(self.folder, self.spec)
        scans = sorted(p for p in folder.iterdir()
                       if p.is_file() and p.suffix.lower() in MESH_EXTS and not p.stem.endswith("_body"))
        if not scans:
            raise InputError(folder, f"no scans ({', '.join(MESH_EXTS)}) in the dataset folder of {self.spec!r}")
        extra = self.frame()
        out = []
        for name, scan in _unique_names(scans, folder).items():
            files = {"scan": str(scan.resolve())}
            body = _find(folder, f"{scan.stem}_body", MESH_EXTS)
            if body is not None:
                files["body"] = str(body.resolve())
            out.append(Sample(dataset=self.spec, name=name, files=files, extra=dict(extra)))
        return out


class ImageFolderAdapter(Adapter):
    """``images:PATH``: images with optional masks, normal maps and body priors; no ground truth."""

    def __init__(self, spec: str, folder: Path):
        super().__init__(spec)
        self.folder = folder

    def samples(self) -> list[Sample]:
        folder = _folder(self.folder, self.spec)
        images = sorted(p for p in folder.iterdir()
                        if p.is_file() and p.suffix.lower() in IMAGE_EXTS and not p.stem.endswith(_AUX_SUFFIXES))
        if not images:
            raise InputError(folder, f"no images ({', '.join(IMAGE_EXTS)}) in the dataset folder of {self.spec!r}")
        out = []
        for name, img in _unique_names(images, folder).items():
            files = {"image": str(img.resolve())}
            for role, exts in (("mask", (".png",)), ("normal_front", NORMAL_EXTS), ("normal_back", NORMAL_EXTS),
                               ("body", MESH_EXTS)):
                p = _find(folder, f"{img.stem}_{role}", exts)
                if p is not None:
                    files[role] = str(p.resolve())
            out.append(Sample(dataset=self.spec, name=name, files=files, extra={}))
        return out


def _resolve(arg: str) -> Path:
    p = Path(arg).expanduser()
    if not p.is_absolute() and not p.exists() and (ROOT / p).exists():
        p = ROOT / p
    return p.resolve()


def _need_path(kind: str, arg: str | None) -> str:
    if not arg:
        raise ConfigError(f"dataset {kind!r} needs a folder: write '{kind}:PATH'")
    return arg


def _synthetic(spec: str, arg: str | None) -> Adapter:
    if arg:
        raise ConfigError(f"dataset 'synthetic' takes no argument, got {spec!r}")
    return MeshFolderAdapter(spec, ROOT / "data" / "synthetic" / "meshes")


def _cape(spec: str, arg: str | None) -> Adapter:
    if not (ROOT / "data" / "cape.py").is_file():
        raise ConfigError(f"dataset {spec!r}: the CAPE adapter data/cape.py does not exist in this tree")
    from data.cape import CapeAdapter

    root = _resolve(arg) if arg else ROOT / "data" / "cape"
    try:
        return CapeAdapter(root, spec=spec)  # keep the user's spelling as Sample.dataset
    except TypeError:
        return CapeAdapter(root)


#: dataset kind -> factory(spec, argument after the colon or None)
ADAPTERS: dict[str, Callable[[str, str | None], Adapter]] = {
    "synthetic": _synthetic,
    "meshes": lambda spec, arg: MeshFolderAdapter(spec, _resolve(_need_path("meshes", arg))),
    "images": lambda spec, arg: ImageFolderAdapter(spec, _resolve(_need_path("images", arg))),
    "cape": _cape,
}


def open_dataset(spec: str) -> Adapter:
    """The adapter of a dataset spec ``KIND`` or ``KIND:ARG``.

    Raises
    ------
    ConfigError
        For an unknown kind (the message lists the known ones) or a missing argument.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"dataset spec must be a non-empty string, got {spec!r}")
    kind, sep, arg = spec.strip().partition(":")
    if kind not in ADAPTERS:
        known = ", ".join(f"{k}:PATH" if k in ("meshes", "images") else k for k in ADAPTERS)
        raise ConfigError(f"unknown dataset {spec!r}; known datasets: {known}")
    return ADAPTERS[kind](spec.strip(), arg if sep else None)
