"""Inference with the normal network (paper §3.2, eq. 1): image + body prior -> front/back normals.

:func:`predict_normals` takes the image at any resolution, frames the person the way training
did, runs the network at the checkpoint's training resolution and maps the result back::

    image (H, W) --crop square around the mask bbox (person ~90 % of the side)--> crop (L, L)
          --resize--> (S, S) --network--> (S, S) normals --resize--> (L, L) --paste--> (H, W)
    renormalise, zeros outside ``mask``

The output is in the camera frame of DESIGN §2 (x right, y up, z towards the viewer); the back
map has n_z < 0.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_CHECKPOINT = WEIGHTS_DIR / "normals_small.pt"
FILL = 0.9          # fraction of the crop side the person's silhouette box spans (training framing)

_MODELS: dict = {}


def default_checkpoint() -> Path:
    """The shipped checkpoint in ``stages/normals/weights/``."""
    return DEFAULT_CHECKPOINT


def load_model(checkpoint: str | Path = "", device: str | None = None):
    """(generator in eval mode, Checkpoint) for a checkpoint path ('' = the shipped one), cached."""
    import torch

    from .checkpoint import load_checkpoint

    path = Path(checkpoint) if str(checkpoint) else default_checkpoint()
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    st = path.stat() if path.is_file() else None
    key = (str(path.resolve()), st.st_mtime_ns if st else None, st.st_size if st else None, device)
    if key not in _MODELS:
        ck = load_checkpoint(path)
        _MODELS.clear()
        _MODELS[key] = (ck.build(device), ck)
    return _MODELS[key]


def run_network(model, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Network forward on a batch: x (B, 9, S, S) float32 -> front, back (B, S, S, 3) float32 unit."""
    import torch

    dev = next(model.parameters()).device
    with torch.no_grad():
        out = model(torch.from_numpy(np.ascontiguousarray(x, np.float32)).to(dev))
    f = out["front"].permute(0, 2, 3, 1).cpu().numpy()
    b = out["back"].permute(0, 2, 3, 1).cpu().numpy()
    return f, b


def _check(name: str, a: np.ndarray, shape: tuple, kind: str) -> None:
    ok_kind = {"uint8": a.dtype == np.uint8, "bool": a.dtype == bool,
               "float": np.issubdtype(a.dtype, np.floating)}[kind]
    if a.shape != shape or not ok_kind:
        want = "(H, W" + (", 3)" if len(shape) == 3 else ")")
        raise ValueError(f"{name} must be {want} {kind}{' ' + str(shape) if shape else ''}, "
                         f"got {a.shape} {a.dtype}")


def _unit(n: np.ndarray) -> np.ndarray:
    nrm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.divide(n, nrm, out=np.zeros_like(n), where=nrm > 1e-8)


def crop_box(mask: np.ndarray, fill: float = FILL) -> tuple[int, int, int]:
    """Square crop (top, left, side) centred on the mask's bounding box, the box spanning ``fill``."""
    vs, us = np.nonzero(mask)
    v0, v1, u0, u1 = vs.min(), vs.max() + 1, us.min(), us.max() + 1
    side = int(np.ceil(max(v1 - v0, u1 - u0) / fill))
    top = int(round((v0 + v1) / 2 - side / 2))
    left = int(round((u0 + u1) / 2 - side / 2))
    return top, left, side


def _crop(a: np.ndarray, top: int, left: int, side: int) -> np.ndarray:
    """Crop a (H, W, C) array to (side, side, C), zero-padding outside the image."""
    H, W = a.shape[:2]
    out = np.zeros((side, side) + a.shape[2:], a.dtype)
    v0, u0 = max(top, 0), max(left, 0)
    v1, u1 = min(top + side, H), min(left + side, W)
    if v1 > v0 and u1 > u0:
        out[v0 - top:v1 - top, u0 - left:u1 - left] = a[v0:v1, u0:u1]
    return out


def _resize(a: np.ndarray, size: int) -> np.ndarray:
    import cv2

    interp = cv2.INTER_AREA if a.shape[0] > size else cv2.INTER_LINEAR
    r = cv2.resize(np.ascontiguousarray(a), (size, size), interpolation=interp)
    return r.reshape((size, size) + a.shape[2:])


def _resize_normals(n: np.ndarray, size: int) -> np.ndarray:
    """Resize a normal map with zeros outside its support; re-normalise, keep the support."""
    support = (np.abs(n).sum(-1) > 0).astype(np.float32)
    r = _resize(n.astype(np.float32), size)
    s = _resize(support, size)
    return np.where((s > 0.5)[..., None], _unit(r), 0.0).astype(np.float32)


def predict_normals(image: np.ndarray, mask: np.ndarray, body_front: np.ndarray, body_back: np.ndarray,
                    checkpoint: str = "", device: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Front and back normal maps of the person in ``image`` (paper eq. 1).

    Parameters
    ----------
    image : (H, W, 3) uint8
        RGB image of the person.
    mask : (H, W) bool
        The person's silhouette.
    body_front, body_back : (H, W, 3) float32
        Normal renders of the body prior in the image's camera frame (zeros off the body).
    checkpoint : str
        Path of a normals checkpoint; '' = the shipped default in ``stages/normals/weights/``.
    device : str or None
        torch device; default CUDA when available, else CPU.

    Returns
    -------
    front, back : (H, W, 3) float32
        Unit normals inside ``mask`` (camera frame; back n_z < 0), zeros outside.

    Raises
    ------
    ValueError
        On arrays of the wrong shape or dtype.
    pipeline.errors.InputError
        When the checkpoint is missing, corrupt or mismatched.
    """
    from .dataset import sample_arrays

    image, mask = np.asarray(image), np.asarray(mask)
    body_front, body_back = np.asarray(body_front), np.asarray(body_back)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    H, W = image.shape[:2]
    _check("mask", mask, (H, W), "bool")
    _check("body_front", body_front, (H, W, 3), "float")
    _check("body_back", body_back, (H, W, 3), "float")
    model, ck = load_model(checkpoint, device)
    front = np.zeros((H, W, 3), np.float32)
    back = np.zeros((H, W, 3), np.float32)
    if not mask.any():
        return front, back
    S = int(ck.meta.get("size", 128))
    top, left, side = crop_box(mask)
    img_c = _resize(_crop(image * mask[..., None], top, left, side), S)
    m_c = _resize(_crop(mask.astype(np.float32), top, left, side), S) > 0.5
    bf_c = _resize_normals(_crop(np.nan_to_num(body_front).astype(np.float32), top, left, side), S)
    bb_c = _resize_normals(_crop(np.nan_to_num(body_back).astype(np.float32), top, left, side), S)
    x = sample_arrays(img_c, m_c, bf_c, bb_c)["input"][None]
    f, b = run_network(model, x)
    for out, pred, sign in ((front, f[0], 1.0), (back, b[0], -1.0)):
        full = np.zeros((side, side, 3), np.float32)
        full[:] = _resize(pred, side)
        # paste the crop back into the frame
        v0, u0 = max(top, 0), max(left, 0)
        v1, u1 = min(top + side, H), min(left + side, W)
        out[v0:v1, u0:u1] = full[v0 - top:v1 - top, u0 - left:u1 - left]
        n = _unit(out)
        degenerate = np.linalg.norm(n, axis=-1) < 0.5
        n[degenerate] = (0.0, 0.0, sign)
        n[~mask] = 0.0
        out[:] = n
    return front, back
