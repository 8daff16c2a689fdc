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
    In-the-wild images, no ground truth: ``NAME.png`` (or .jpg), optional ``NAME_mask.png``,
    optional normal maps from another tool ``NAME_normal_front.{exr,png}`` /
    ``NAME_normal_back.{exr,png}`` in the ICON / ECON convention (DESIGN §2; EXR wins when both
    exist), optional ``NAME_body.{obj,ply,off}`` in the image's camera frame (else ECON's
    ``NAME_smpl_00.obj`` or ICON's ``NAME_smpl.obj``; ``NAME`` less a ``_crop``). The sample's
    mask is the first of: ``NAME_mask.png``, the image's alpha channel, the front map's alpha,
    the back map's alpha; it is the silhouette of the image and of both maps (see
    :mod:`stages.prepare.stage`).
``cape`` / ``cape:PATH``
    CAPE, read by :mod:`data.cape` (``CapeAdapter``) from ``data/cape/`` or ``PATH``.

Dataset identity
----------------
``Adapter.name`` names the dataset's report folder (``reports/<name>/``), its refs
(``cache/refs/<name>.json``) and logs. It is built from the *resolved* spec (kind and absolute
folder), so two specs name the same dataset exactly when they read the same folder::

    synthetic                      -> synthetic              built-in: no hash
    cape                           -> cape                   built-in (data/cape, default list)
    meshes:/d/x y                  -> meshes-d-x-y-<8 hex>   slug + sha256 of "meshes:/d/x y"
    meshes:/d/x-y                  -> meshes-d-x-y-<8 hex>   same slug, another hash
    cape:/data/CAPE                -> cape-data-CAPE-<8 hex>

A hashed name always ends in ``-`` and 8 hex digits, so it never equals a built-in name, and the
built-in names are distinct from each other; a slug longer than 48 characters keeps the kind
and the end of the path.

Sample names
------------
A sample is named by the :func:`slug` of its file's stem, which keeps letters and digits of
every script (``my scan é.ply`` -> ``my-scan-é``, ``人.ply`` -> ``人``). Stems whose slugs
clash (``a.ply`` and ``a.obj``; ``a b.ply`` and ``a-b.ply``; ``Bob`` and ``bob``, which would
share a folder on a case-insensitive disk) are told apart by :func:`unique_names`: a stem that
already is its slug keeps it, then file-name order; the others get ``-2``, ``-3``, ...
``--only`` takes a sample name or the stem (or file name) as written: :meth:`Adapter.select`.

Adding a dataset is one line in :data:`ADAPTERS`.
"""
from __future__ import annotations

import hashlib
import re
import unicodedata
from pathlib import Path
from typing import Any, Callable, Sequence

from pipeline.errors import ConfigError, InputError
from pipeline.stage import Sample

ROOT = Path(__file__).resolve().parents[1]
MESH_EXTS = (".obj", ".ply", ".off")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
NORMAL_EXTS = (".exr", ".png")  # the lossless float form first when both exist
_AUX_SUFFIXES = ("_mask", "_normal_front", "_normal_back", "_body")
ICON_BODY_SUFFIXES = ("_smpl_00", "_smpl")  # ECON's first person, ICON's fit: bodies when no NAME_body
_DATASET_JSON_KEYS = {"up": str, "front": str, "scale": (int, float), "yaw_deg": (int, float)}
BUILTIN_NAMES = ("synthetic", "cape")  # identities that are their own name (no hash)
HASH_LEN = 8
SLUG_MAX = 48
_SOURCE_ROLES = ("scan", "image")  # the file a sample is made from, for --only by stem


def nfc(text: str) -> str:
    """``text`` in Unicode normal form C (macOS writes file names decomposed, NFD)."""
    return unicodedata.normalize("NFC", text)


def slug(text: str, fallback: str = "dataset") -> str:
    """A file-system safe version of ``text`` that keeps letters and digits of every script.

    The text is NFC-normalised; every run of characters other than letters, digits, ``_`` and
    ``.`` becomes one ``-``; leading and trailing ``-`` and ``.`` are dropped; ``fallback`` when
    nothing is left. ``meshes:/a b/c`` -> ``meshes-a-b-c``, ``my scan é`` -> ``my-scan-é``,
    ``人`` -> ``人``.
    """
    s = re.sub(r"[^\w.]+", "-", nfc(text)).strip("-.")
    return s or fallback


def dataset_name(identity: str) -> str:
    """The name of a dataset from its resolved spec: built-ins as they are, else slug + hash.

    Parameters
    ----------
    identity : str
        The resolved spec, e.g. ``meshes:/abs/folder`` (see the module docstring).

    Returns
    -------
    str
        ``identity`` itself for a built-in name, else ``<slug>-<first 8 hex of sha256>``.
    """
    if identity in BUILTIN_NAMES:
        return identity
    digest = hashlib.sha256(identity.encode("utf-8")).hexdigest()[:HASH_LEN]
    s = slug(identity)
    if len(s) > SLUG_MAX:
        kind = slug(identity.partition(":")[0])
        s = f"{kind}-{s[len(s) - (SLUG_MAX - len(kind) - 1):].lstrip('-.')}"
    return f"{s}-{digest}"


def unique_names(stems: Sequence[str], fallback: str = "sample") -> list[str]:
    """Sample names for file stems: their slugs, made unique (case-insensitively).

    Parameters
    ----------
    stems : sequence of str
        File stems in a fixed order (file-name order).
    fallback : str
        The slug of a stem with no letter or digit.

    Returns
    -------
    list of str, one per stem. Within a group of stems with the same slug (compared with
    ``str.casefold``) the first stem that already is its slug keeps the slug, else the first
    stem; the others get ``-2``, ``-3``, ... skipping every name another stem has. The result
    depends only on the stems, so a rerun names every sample the same way.
    """
    bases = [slug(s, fallback) for s in stems]
    groups: dict[str, list[int]] = {}
    for i, b in enumerate(bases):
        groups.setdefault(b.casefold(), []).append(i)
    used = set(groups)
    names = list(bases)
    for idx in groups.values():
        idx = sorted(idx, key=lambda i: (nfc(stems[i]) != bases[i], i))
        k = 2
        for i in idx[1:]:
            while f"{bases[i]}-{k}".casefold() in used:
                k += 1
            names[i] = f"{bases[i]}-{k}"
            used.add(names[i].casefold())
    return names


def _source_names(sample: Sample) -> set[str]:
    """Stems and file names (NFC) of the file a sample is made from (``scan`` or ``image``)."""
    out: set[str] = set()
    for role in _SOURCE_ROLES:
        if sample.files.get(role):
            p = Path(sample.files[role])
            out |= {nfc(p.stem), nfc(p.name)}
    return out


class Adapter:
    """A dataset: its spec, its identity (resolved spec), a file-system safe name, its samples.

    Parameters
    ----------
    spec : str
        The spec as the user wrote it (kept as ``Sample.dataset``).
    identity : str or None
        The resolved spec that :attr:`name` is made from; default ``spec``.
    """

    def __init__(self, spec: str, identity: str | None = None):
        self.spec = spec
        self.identity = spec if identity is None else identity

    @property
    def name(self) -> str:
        """``synthetic`` / ``cape``, else slug + hash of the resolved spec (``meshes-d-x-y-3f2a9c1b``)."""
        return dataset_name(self.identity)

    def samples(self) -> list[Sample]:
        raise NotImplementedError

    def select(self, names: Sequence[str], samples: Sequence[Sample] | None = None) -> list[Sample]:
        """The samples that ``names`` pick (``--only``), in dataset order.

        Parameters
        ----------
        names : sequence of str
            Each a sample name, or the stem or file name of the file a sample is made from, as
            written (``my scan é`` or ``my scan é.ply`` for the sample ``my-scan-é``). A stem picks
            every sample made from that file (the 3 views of a CAPE subject); a sample name
            wins over a stem.
        samples : sequence of Sample or None
            The dataset's samples when already listed; default ``self.samples()``.

        Raises
        ------
        InputError
            For a name that picks nothing; the message lists the valid names.
        """
        samples = list(self.samples() if samples is None else samples)
        picked: set[int] = set()
        unknown: list[str] = []
        for token in names:
            t = nfc(str(token))
            hits = [i for i, s in enumerate(samples) if s.name == t]
            hits = hits or [i for i, s in enumerate(samples) if t in _source_names(s)]
            if not hits:
                unknown.append(token)
            picked.update(hits)
        if unknown:
            listed = []
            for s in samples[:40]:
                stems = {Path(s.files[r]).name for r in _SOURCE_ROLES if s.files.get(r)}
                listed.append(s.name if all(nfc(Path(f).stem) == s.name for f in stems)
                              else f"{s.name} ({', '.join(sorted(stems))})")
            more = f" and {len(samples) - 40} more" if len(samples) > 40 else ""
            raise InputError(self.spec, f"--only: unknown sample(s) {unknown}; expected a sample name or a file "
                                        f"stem as written; samples are {listed}{more}")
        return [s for i, s in enumerate(samples) if i in picked]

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


def _named(paths: list[Path]) -> list[tuple[str, Path]]:
    """(sample name, path) for files in file-name order, names by :func:`unique_names`."""
    paths = sorted(paths, key=lambda p: p.name)
    return list(zip(unique_names([p.stem for p in paths]), paths))


class MeshFolderAdapter(Adapter):
    """``meshes:PATH`` (and ``synthetic``): a folder of scans with optional ``NAME_body.*`` priors."""

    def __init__(self, spec: str, folder: Path, identity: str | None = None):
        super().__init__(spec, f"meshes:{Path(folder).resolve()}" if identity is None else identity)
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
        scans = [p for p in folder.iterdir()
                 if p.is_file() and p.suffix.lower() in MESH_EXTS and not p.stem.endswith("_body")]
        if not scans:
            raise InputError(folder, f"no scans ({', '.join(MESH_EXTS)}) in the dataset folder of {self.spec!r}")
        extra = self.frame()
        out = []
        for name, scan in _named(scans):
            files = {"scan": str(scan.resolve())}
            body = _find(folder, f"{scan.stem}_body", MESH_EXTS)
            if body is not None:
                files["body"] = str(body.resolve())
            out.append(Sample(dataset=self.spec, name=name, files=files, extra=dict(extra)))
        return out


class ImageFolderAdapter(Adapter):
    """``images:PATH``: images with optional masks, normal maps and body priors; no ground truth."""

    def __init__(self, spec: str, folder: Path, identity: str | None = None):
        super().__init__(spec, f"images:{Path(folder).resolve()}" if identity is None else identity)
        self.folder = folder

    def samples(self) -> list[Sample]:
        folder = _folder(self.folder, self.spec)
        images = [p for p in folder.iterdir()
                  if p.is_file() and p.suffix.lower() in IMAGE_EXTS and not p.stem.endswith(_AUX_SUFFIXES)]
        if not images:
            raise InputError(folder, f"no images ({', '.join(IMAGE_EXTS)}) in the dataset folder of {self.spec!r}")
        out = []
        for name, img in _named(images):
            files = {"image": str(img.resolve())}
            for role, exts in (("mask", (".png",)), ("normal_front", NORMAL_EXTS), ("normal_back", NORMAL_EXTS),
                               ("body", MESH_EXTS)):
                p = _find(folder, f"{img.stem}_{role}", exts)
                if p is not None:
                    files[role] = str(p.resolve())
            if "body" not in files:  # ICON's / ECON's fit under its own name (stages/prepare/icon_body.py)
                base = img.stem[:-len("_crop")] if img.stem.endswith("_crop") else img.stem
                p = next(filter(None, (_find(folder, f"{base}{s}", (".obj",)) for s in ICON_BODY_SUFFIXES)), None)
                if p is not None:
                    files["body"] = str(p.resolve())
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
    return MeshFolderAdapter(spec, ROOT / "data" / "synthetic" / "meshes", identity="synthetic")


def _cape(spec: str, arg: str | None) -> Adapter:
    if not (ROOT / "data" / "cape.py").is_file():
        raise ConfigError(f"dataset {spec!r}: the CAPE adapter data/cape.py does not exist in this tree")
    from data.cape import CapeAdapter

    root = _resolve(arg) if arg else ROOT / "data" / "cape"
    return CapeAdapter(root, spec=spec)  # keep the user's spelling as Sample.dataset


def _thuman2(spec: str, arg: str | None) -> Adapter:
    from data.cape import Thuman2Adapter

    return Thuman2Adapter(_resolve(arg) if arg else ROOT / "data" / "thuman2", spec=spec)


#: dataset kind -> factory(spec, argument after the colon or None)
ADAPTERS: dict[str, Callable[[str, str | None], Adapter]] = {
    "synthetic": _synthetic,
    "meshes": lambda spec, arg: MeshFolderAdapter(spec, _resolve(_need_path("meshes", arg))),
    "images": lambda spec, arg: ImageFolderAdapter(spec, _resolve(_need_path("images", arg))),
    "cape": _cape,
    "thuman2": _thuman2,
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
