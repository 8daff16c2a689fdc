"""The CAPE test set, laid out as the ICON / ECON benchmark has it.

CAPE (Ma et al., CVPR 2020, https://cape.is.tue.mpg.de/) cannot be redistributed; register
there, get the benchmark split the way ICON's ``docs/evaluation.md`` describes, and place it as::

    data/cape/                 (or any folder, as the dataset spec cape:PATH)
      pose.txt | all.txt       subject list, one name per line ("#" comments, blank lines skipped)
      scans/<subject>.obj      clothed scans, metres, +Y up, facing +Z (the SMPL frame)
      smpl/<subject>.obj       SMPL body fits, same frame

ICON's own benchmark folder is laid out the same way (its ``all.txt`` lines read ``cape/<subject>``;
the ``cape/`` prefix is dropped) and carries the renders that ICON's, ECON's and the paper's
numbers come from, beside or inside the folder::

    cape_3views/<subject>/render/NNN.png, mask/NNN.png, calib/NNN.txt     (NNN = 000, 120, 240)

When a subject has them, its samples use those images, masks and cameras (``data.icon``: the
calib, the dataset scale factor applied to the scan first: ``scale`` in ``<root>/dataset.json``,
else ICON's 100, else 1 when 100 does not project the scan onto the mask; ``prepare`` checks the
projection against the mask and says which scale it took), so the numbers stand beside theirs;
only without them does ``prepare`` render its own, and ``sample.json`` says which (``views``:
``icon`` or ``rendered``).

As ICON does, every subject is seen at 0, 120 and 240 degrees about the vertical axis, so
one subject gives 3 samples ``<subject>_000``, ``<subject>_120``, ``<subject>_240``::

             +Y (up)
              |
              |            yaw turns the person about +Y before the front view;
              +----- +X    the camera looks along -Z at a person facing +Z
             /
           +Z (front, towards the camera)

``pose.txt`` is used when both lists exist (the ``subset`` argument picks one explicitly).
Subject names become sample names as :func:`data.adapters.unique_names` makes them (letters of
any script kept, clashes told apart by ``-2``, ...). The dataset's name is ``cape`` for the
default folder and list, else a slug plus a hash of the resolved folder (and subset), as
:mod:`data.adapters` describes.
"""
from __future__ import annotations

from pathlib import Path

from pipeline.errors import InputError
from pipeline.stage import Sample

from . import icon
from .adapters import Adapter, unique_names

YAWS = (0, 120, 240)
SUBJECT_LISTS = ("pose.txt", "all.txt")
MESH_EXTS = (".obj", ".ply")


def read_subject_list(path: Path) -> list[str]:
    """Subject names of a list file: one per line, stripped; blank lines and ``#`` comments skipped."""
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read the subject list ({exc})") from None
    names = [ln.split("#", 1)[0].strip() for ln in lines]
    names = [n.split("/", 1)[1] if "/" in n else n for n in names if n]   # ICON's "cape/<subject>"
    if not names:
        raise InputError(path, "the subject list is empty; expected one CAPE subject name per line")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(path, f"subjects listed twice: {dup[:5]}")
    return names


class CapeAdapter(Adapter):
    """CAPE as ICON / ECON benchmark it: 3 samples (0, 120, 240 degrees) per subject.

    Parameters
    ----------
    root : Path
        The folder with ``scans/``, ``smpl/`` and ``pose.txt`` or ``all.txt``.
    subset : "pose", "all" or None
        Which subject list; None takes ``pose.txt`` if present, else ``all.txt``.
    spec : str or None
        The dataset spec; default ``cape`` for ``data/cape`` and ``cape:<root>`` otherwise.
    """

    dataset = "cape"          # ICON's name of the dataset: <dataset>_<N>views, "<dataset>/<subject>" lines

    def __init__(self, root: Path, subset: str | None = None, spec: str | None = None):
        self.root = Path(root)
        if subset not in (None, "pose", "all"):
            raise ValueError(f"subset must be 'pose', 'all' or None, got {subset!r}")
        self.subset = subset
        default = Path(__file__).resolve().parent / "cape"
        if spec is None:
            spec = "cape" if self.root.resolve() == default else f"cape:{self.root}"
        identity = f"cape:{self.root.resolve()}" + (f"#{subset}" if subset else "")
        super().__init__(spec, "cape" if self.root.resolve() == default and subset is None else identity)

    def subject_list(self) -> Path:
        """The subject list file to read (see the class docstring)."""
        if not self.root.is_dir():
            raise InputError(self.root, "CAPE folder not found; expected scans/, smpl/ and pose.txt or all.txt "
                                        "(see data/cape.py for where to get CAPE)")
        names = SUBJECT_LISTS if self.subset is None else (f"{self.subset}.txt",)
        for n in names:
            if (self.root / n).is_file():
                return self.root / n
        raise InputError(self.root / names[0], f"CAPE subject list not found; expected {' or '.join(names)} "
                                               f"in {self.root}")

    def _mesh(self, folder: str, subject: str, what: str) -> Path:
        for ext in MESH_EXTS:
            p = self.root / folder / f"{subject}{ext}"
            if p.is_file():
                return p
        raise InputError(self.root / folder / f"{subject}.obj",
                         f"{what} of CAPE subject {subject!r} not found (listed in {self.subject_list().name})")

    def calib_scale(self) -> float | None:
        """``scale`` of ``<root>/dataset.json`` (ICON's factor before its calibs), or None."""
        import json

        p = self.root / "dataset.json"
        if not p.is_file():
            return None
        try:
            v = json.loads(p.read_text()).get("scale")
        except (OSError, ValueError, AttributeError) as exc:
            raise InputError(p, f"cannot read dataset.json ({exc})") from None
        if v is None:
            return None
        if not isinstance(v, (int, float)) or not v > 0:
            raise InputError(p, f"'scale' must be a positive number (ICON's factor before its calibs), got {v!r}")
        return float(v)

    def samples(self) -> list[Sample]:
        """3 samples per listed subject, ``Sample(files={"scan", "body"[, "image", "mask", "calib"]},
        extra={yaw_deg, up, front[, calib_scale]})``; the image files when ICON's views exist."""
        out: list[Sample] = []
        subjects = read_subject_list(self.subject_list())
        scale = self.calib_scale()
        for subject, base in zip(subjects, unique_names(subjects)):
            scan = self._mesh("scans", subject, "scan")
            body = self._mesh("smpl", subject, "SMPL body fit")
            views = icon.views_folder(self.root, self.dataset, subject)
            for yaw in YAWS:
                files = {"scan": str(scan.resolve()), "body": str(body.resolve())}
                extra = {"yaw_deg": float(yaw), "up": "y", "front": "+z"}
                given = icon.view_files(views, yaw) if views is not None else None
                if given:
                    files.update(given)
                    extra["calib_scale"] = scale
                out.append(Sample(dataset=self.spec, name=f"{base}_{yaw:03d}", files=files, extra=extra))
        return out


class Thuman2Adapter(CapeAdapter):
    """THuman2.0 as ICON lays it out: ``all.txt`` (``thuman2/<subject>`` lines), ``scans/<subject>/
    <subject>.obj`` (or ``scans/<subject>.obj``), a body mesh ``smplx/<subject>.obj`` or
    ``smpl/<subject>.obj``, and the renders ``thuman2_<N>views/<subject>/{render,mask,calib}/NNN``.

    One sample per rendered view (``<subject>_NNN``) when the views exist, else the 3 yaws of CAPE
    rendered by ``prepare``. For training (``stages.normals.train --data thuman2:PATH``) and
    evaluation alike.
    """

    dataset = "thuman2"

    def __init__(self, root: Path, spec: str | None = None):
        Adapter.__init__(self, spec or f"thuman2:{root}", f"thuman2:{Path(root).resolve()}")
        self.root = Path(root)
        self.subset = None

    def subject_list(self) -> Path:
        if not (self.root / "all.txt").is_file():
            raise InputError(self.root / "all.txt", "THuman2.0 subject list not found; expected all.txt with "
                                                    "one subject per line (ICON's layout)")
        return self.root / "all.txt"

    def _scan(self, subject: str) -> Path:
        for p in [self.root / "scans" / subject / f"{subject}{e}" for e in MESH_EXTS] + \
                 [self.root / "scans" / f"{subject}{e}" for e in MESH_EXTS]:
            if p.is_file():
                return p
        raise InputError(self.root / "scans" / subject / f"{subject}.obj", f"scan of THuman2.0 subject {subject!r} not found")

    def _body(self, subject: str) -> Path | None:
        for folder in ("smplx", "smpl"):
            for e in MESH_EXTS:
                p = self.root / folder / f"{subject}{e}"
                if p.is_file():
                    return p
        return None

    def samples(self) -> list[Sample]:
        out: list[Sample] = []
        subjects = read_subject_list(self.subject_list())
        scale = self.calib_scale()
        for subject, base in zip(subjects, unique_names(subjects)):
            scan, body = self._scan(subject), self._body(subject)
            files0 = {"scan": str(scan.resolve())} | ({"body": str(body.resolve())} if body else {})
            views = icon.views_folder(self.root, self.dataset, subject)
            yaws = sorted(int(p.stem) for p in (views / "calib").glob("*.txt") if p.stem.isdigit()) if views else []
            for yaw in yaws or list(YAWS):
                given = icon.view_files(views, yaw) if views is not None else None
                extra = {"yaw_deg": float(yaw), "up": "y", "front": "+z"}
                files = dict(files0)
                if given:
                    files.update(given)
                    extra["calib_scale"] = scale
                out.append(Sample(dataset=self.spec, name=f"{base}_{yaw:03d}", files=files, extra=extra))
        return out
