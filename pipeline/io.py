"""Artifact readers and writers: EXR, PNG, PLY, JSON.

Every writer writes to a temporary name beside the target and renames it into place, so a
reader never sees half a file. Every reader raises :class:`~pipeline.errors.InputError` naming
the file when it is missing, unreadable or malformed.

Conventions (DESIGN §2)::

    image arrays (H, W, C), row v grows downwards, column u rightwards
    normal maps  float32 (H, W, 3) in the camera frame: x right, y up, z towards the viewer
    normal PNG   RGB = (n + 1) / 2, alpha = mask (ICON / ECON normal_F / normal_B form)
    depth EXR    float32, one channel "Z", NaN outside the mask
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import InputError


# --------------------------------------------------------------------------- atomic writes
def _tmp_beside(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part" + path.suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def _commit(tmp: Path, path: Path) -> None:
    os.chmod(tmp, 0o644)  # mkstemp makes 0600; artifacts are meant to be shared and served
    os.replace(tmp, path)


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON (numpy scalars and arrays converted)."""
    path = Path(path)
    tmp = _tmp_beside(path)
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, default=_json_default, allow_nan=True)
            f.write("\n")
        _commit(tmp, path)
    finally:
        if tmp.exists():  # a value json cannot encode leaves no ``.part`` file behind
            tmp.unlink()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_json(path: str | Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None


# --------------------------------------------------------------------------- EXR
def write_exr(path: str | Path, channels: Mapping[str, np.ndarray]) -> None:
    """Write float32 channels to an EXR file.

    Parameters
    ----------
    channels : mapping
        ``{"Z": (H, W) float}`` for one channel, ``{"RGB": (H, W, 3) float}`` for a colour
        triple; arrays are converted to contiguous float32 (OpenEXR silently writes garbage
        for non-contiguous input and refuses float64).
    """
    import OpenEXR

    path = Path(path)
    data = {}
    for name, arr in channels.items():
        a = np.ascontiguousarray(np.asarray(arr, dtype=np.float32))
        if a.ndim == 3 and a.shape[2] not in (3, 4):
            raise ValueError(f"EXR channel {name!r} must be (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
        data[name] = a
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    tmp = _tmp_beside(path)
    try:
        OpenEXR.File(header, data).write(str(tmp))
        _commit(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_exr(path: str | Path) -> dict[str, np.ndarray]:
    """Read every channel of an EXR file as float32 arrays (``"RGB"`` comes back (H, W, 3))."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        with OpenEXR.File(str(path)) as f:
            return {k: np.array(c.pixels, dtype=np.float32) for k, c in f.channels().items()}
    except Exception as exc:  # OpenEXR raises plain RuntimeError / OSError
        raise InputError(path, f"not a readable EXR file ({exc})") from None


def read_exr_channel(path: str | Path, name: str) -> np.ndarray:
    """Read one channel (``"Z"``, ``"RGB"``, ...) of an EXR file."""
    chans = read_exr(path)
    if name not in chans:
        raise InputError(path, f"expected an EXR channel {name!r}, got channels {sorted(chans)}")
    return chans[name]


# --------------------------------------------------------------------------- PNG
def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write an (H, W), (H, W, 3) RGB or (H, W, 4) RGBA uint8/uint16 image."""
    import cv2

    path = Path(path)
    img = np.asarray(img)
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG image must be uint8 or uint16, got {img.dtype}")
    if img.ndim == 3:
        if img.shape[2] == 3:
            img = img[..., ::-1]
        elif img.shape[2] == 4:
            img = img[..., [2, 1, 0, 3]]
        else:
            raise ValueError(f"PNG image must have 1, 3 or 4 channels, got {img.shape}")
    tmp = _tmp_beside(path)
    try:
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
        if not ok:
            raise OSError(f"could not encode PNG {path}")
        tmp.write_bytes(buf.tobytes())
        _commit(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_png(path: str | Path) -> np.ndarray:
    """Read a PNG (or any image OpenCV reads) as RGB / RGBA / gray, dtype as stored."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError(path, "not a readable image")
    if img.ndim == 3:
        img = img[..., [2, 1, 0, 3]] if img.shape[2] == 4 else img[..., ::-1]
    return np.ascontiguousarray(img)


def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask image: (H, W) bool (alpha for an RGBA image, the brightest channel for RGB).

    Inside is where the value is at least half the image's largest value: a binary mask (0/255,
    or a 0/1 label image) reads as itself, and a soft, anti-aliased one as the pixels at least
    half covered, as prepare reads an alpha channel (the half-covered rim taken as inside widens
    the silhouette by half a pixel, which cost ~1 cm Chamfer on ICON-format maps at 256^2).
    """
    img = read_png(path)
    if img.ndim == 3:
        img = img[..., 3] if img.shape[2] == 4 else img.max(axis=2)
    top = int(img.max()) if img.size else 0
    return img >= top / 2.0 if top > 0 else np.zeros(img.shape, dtype=bool)


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    write_png(path, (np.asarray(mask, dtype=bool) * 255).astype(np.uint8))


# --------------------------------------------------------------------------- normal maps
def normals_to_png(normals: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) normals + (H, W) mask -> (H, W, 4) uint8 RGBA, RGB = (n + 1) / 2, A = mask."""
    rgb = np.clip((np.nan_to_num(normals) + 1.0) * 0.5 * 255.0 + 0.5, 0, 255).astype(np.uint8)
    rgb[~mask] = 0
    return np.dstack([rgb, (mask * 255).astype(np.uint8)])


def png_to_normals(img: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Inverse of :func:`normals_to_png` for uint8 or uint16 RGB(A): (normals (H, W, 3), mask or None)."""
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    n = img[..., :3].astype(np.float32) / scale * 2.0 - 1.0
    mask = img[..., 3] > 0 if img.ndim == 3 and img.shape[2] == 4 else None
    return n, mask


def read_normal_map(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a normal map from EXR (channel ``RGB``) or PNG (ICON form).

    Returns
    -------
    normals : (H, W, 3) float32, camera frame
    mask : (H, W) bool or None when the file carries none (PNG without alpha, EXR)
    """
    path = Path(path)
    if path.suffix.lower() == ".exr":
        return read_exr_channel(path, "RGB"), None
    img = read_png(path)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise InputError(path, f"normal map must be an RGB or RGBA image, got shape {img.shape}")
    return png_to_normals(img)


# --------------------------------------------------------------------------- PLY
@dataclass
class PlyMesh:
    """A triangle mesh with optional per-vertex properties.

    Attributes
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    vertex : dict name -> (n,) array   extra per-vertex properties (e.g. ``interpolated``)
    colors : (n, 3) uint8 or None
    """

    V: np.ndarray
    F: np.ndarray
    vertex: dict[str, np.ndarray] = field(default_factory=dict)
    colors: np.ndarray | None = None


_PLY_TYPES = {np.dtype("float32"): "float", np.dtype("float64"): "double", np.dtype("uint8"): "uchar",
              np.dtype("int32"): "int", np.dtype("uint32"): "uint", np.dtype("int8"): "char",
              np.dtype("int16"): "short", np.dtype("uint16"): "ushort"}
_PLY_NAMES = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1", "uint8": "u1",
              "char": "i1", "int8": "i1", "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
              "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4"}


QUALITY_FLAG = "interpolated"  # the vertex flag also written as the vertex ``quality`` scalar


def with_quality(vertex: Mapping[str, np.ndarray] | None) -> dict[str, np.ndarray]:
    """``vertex`` with ``quality`` (float32, 1.0 where the flag is set) right after the
    :data:`QUALITY_FLAG` property, when that flag is given and no ``quality`` is.

    MeshLab / pymeshlab and trimesh read a PLY vertex ``quality`` scalar; other custom
    properties are dropped by most tools (pymeshlab, pyvista, open3d), so the interpolated set
    *p* stays visible there. The project's reader returns both properties.
    """
    out: dict[str, np.ndarray] = {}
    for name, arr in (vertex or {}).items():
        out[name] = arr
        if name == QUALITY_FLAG and "quality" not in (vertex or {}):
            out["quality"] = (np.asarray(arr) > 0).astype(np.float32)
    return out


def write_ply(path: str | Path, V: np.ndarray, F: np.ndarray, vertex: Mapping[str, np.ndarray] | None = None,
              colors: np.ndarray | None = None, float64: bool = False) -> None:
    """Write a binary little-endian PLY with optional per-vertex properties and colours.

    Parameters
    ----------
    V : (n, 3) float
    F : (m, 3) int
    vertex : name -> (n,) array, written as extra vertex properties (bool becomes uchar); an
        ``interpolated`` flag is also written as the vertex ``quality`` (:func:`with_quality`)
    colors : (n, 3) uint8, written as red/green/blue
    float64 : write coordinates as double (default float32, as DESIGN §2 allows)
    """
    path = Path(path)
    vertex = with_quality(vertex)
    V = np.asarray(V)
    F = np.asarray(F)
    n = len(V)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"V must be (n, 3), got {V.shape}")
    if F.size and (F.ndim != 2 or F.shape[1] != 3):
        raise ValueError(f"F must be (m, 3), got {F.shape}")
    fields = [("x", "f8" if float64 else "f4"), ("y", "f8" if float64 else "f4"), ("z", "f8" if float64 else "f4")]
    cols = [V[:, 0], V[:, 1], V[:, 2]]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8).reshape(n, -1)[:, :3]
        for i, nm in enumerate(("red", "green", "blue")):
            fields.append((nm, "u1"))
            cols.append(c[:, i])
    for name, arr in (vertex or {}).items():
        a = np.asarray(arr)
        if a.shape != (n,):
            raise ValueError(f"vertex property {name!r} must be ({n},), got {a.shape}")
        if a.dtype == bool:
            a = a.astype(np.uint8)
        if a.dtype == np.int64:
            a = a.astype(np.int32)
        if a.dtype not in _PLY_TYPES:
            a = a.astype(np.float32)
        fields.append((name, a.dtype.str.lstrip("<>|=")))
        cols.append(a)
    vdt = np.dtype([(nm, "<" + t) for nm, t in fields])
    vrec = np.empty(n, dtype=vdt)
    for (nm, _), c in zip(fields, cols):
        vrec[nm] = c
    fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    frec = np.empty(len(F), dtype=fdt)
    frec["n"] = 3
    frec["i"] = F.reshape(-1, 3)
    head = ["ply", "format binary_little_endian 1.0", "comment spectral-human", f"element vertex {n}"]
    for nm, t in fields:
        head.append(f"property {_PLY_TYPES[np.dtype(t)]} {nm}")
    head += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    tmp = _tmp_beside(path)
    try:
        with open(tmp, "wb") as f:
            f.write(("\n".join(head) + "\n").encode("ascii"))
            f.write(vrec.tobytes())
            f.write(frec.tobytes())
        _commit(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_ply(path: str | Path) -> PlyMesh:
    """Read a PLY written by :func:`write_ply` (binary little-endian, triangles); other
    layouts and formats go through :func:`load_mesh`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    with open(path, "rb") as f:
        raw = f.read()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise InputError(path, "not a PLY file (no 'ply' magic or 'end_header')")
    header = raw[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        m = load_mesh(path)
        return PlyMesh(m.V, m.F)
    elems: list[tuple[str, int, list]] = []
    for line in header:
        tok = line.split()
        if tok[:1] == ["element"]:
            elems.append((tok[1], int(tok[2]), []))
        elif tok[:1] == ["property"] and elems:
            elems[-1][2].append(tok[1:])
    off = end + len(b"end_header\n")
    V = F = None
    props: dict[str, np.ndarray] = {}
    colors = None
    try:
        for name, count, plist in elems:
            if name == "vertex":
                dt = np.dtype([(p[1], "<" + _PLY_NAMES[p[0]]) for p in plist])
                rec = np.frombuffer(raw, dtype=dt, count=count, offset=off)
                off += dt.itemsize * count
                V = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
                names = [p[1] for p in plist]
                if all(c in names for c in ("red", "green", "blue")):
                    colors = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1).astype(np.uint8)
                for p in names:
                    if p not in ("x", "y", "z", "red", "green", "blue", "alpha"):
                        props[p] = np.array(rec[p])
            elif name == "face":
                if len(plist) != 1 or plist[0][0] != "list":
                    raise ValueError("unsupported face layout")
                cnt_t, idx_t = _PLY_NAMES[plist[0][1]], _PLY_NAMES[plist[0][2]]
                dt = np.dtype([("n", "<" + cnt_t), ("i", "<" + idx_t, (3,))])
                rec = np.frombuffer(raw, dtype=dt, count=count, offset=off)
                if count and not np.all(rec["n"] == 3):
                    raise ValueError("only triangle faces are supported")
                off += dt.itemsize * count
                F = rec["i"].astype(np.int64)
            else:
                raise ValueError(f"unsupported element {name!r}")
    except (ValueError, KeyError) as exc:
        raise InputError(path, f"malformed PLY ({exc})") from None
    if V is None:
        raise InputError(path, "PLY has no vertex element")
    return PlyMesh(V, np.zeros((0, 3), np.int64) if F is None else F, props, colors)


@dataclass
class Mesh:
    """A plain triangle mesh: V (n, 3) float64, F (m, 3) int64."""

    V: np.ndarray
    F: np.ndarray


def load_mesh(path: str | Path) -> Mesh:
    """Load any triangle mesh trimesh reads (.obj, .ply, .off, .stl, ...), scenes concatenated.

    Raises
    ------
    InputError
        When the file is missing, unreadable, or holds no triangles.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "mesh file not found")
    if path.stat().st_size == 0:
        raise InputError(path, "mesh file is empty (0 bytes)")
    try:
        m = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:
        raise InputError(path, f"not a readable mesh ({type(exc).__name__}: {exc})") from None
    V = np.asarray(getattr(m, "vertices", np.zeros((0, 3))), dtype=np.float64)
    F = np.asarray(getattr(m, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(V) == 0 or len(F) == 0:
        raise InputError(path, f"mesh has no triangles (got {len(V)} vertices, {len(F)} faces)")
    if not np.all(np.isfinite(V)):
        raise InputError(path, "mesh has non-finite vertex coordinates")
    return Mesh(V, F)
