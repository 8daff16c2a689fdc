"""The CAPE test set, laid out as the ICON / ECON benchmark has it.

CAPE (Ma et al., CVPR 2020, https://cape.is.tue.mpg.de/) cannot be redistributed; register
there, get the benchmark split the way ICON's ``docs/evaluation.md`` describes, and place it as::

    data/cape/                 (or any folder, as the dataset spec cape:PATH)
      pose.txt | all.txt       subject list, one name per line ("#" comments, blank lines skipped)
      scans/<subject>.obj      clothed scans, metres, +Y up, facing +Z (the SMPL frame)
      smpl/<subject>.obj       SMPL body fits, same frame

As ICON does, every subject is rendered at 0, 120 and 240 degrees about the vertical axis, so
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
    names = [n for n in names if n]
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

    def samples(self) -> list[Sample]:
        """3 samples per listed subject, ``Sample(files={"scan", "body"}, extra={yaw_deg, up, front})``."""
        out: list[Sample] = []
        subjects = read_subject_list(self.subject_list())
        for subject, base in zip(subjects, unique_names(subjects)):
            scan = self._mesh("scans", subject, "scan")
            body = self._mesh("smpl", subject, "SMPL body fit")
            for yaw in YAWS:
                out.append(Sample(dataset=self.spec, name=f"{base}_{yaw:03d}",
                                  files={"scan": str(scan.resolve()), "body": str(body.resolve())},
                                  extra={"yaw_deg": float(yaw), "up": "y", "front": "+z"}))
        return out
