"""Inference with the normal network (paper §3.2, eq. 1): image + body prior -> front/back normals.

:func:`predict_normals` takes the image at any resolution, frames the person the way training
did, runs the network at the checkpoint's training resolution S and maps the result back::

    image (H, W) --square crop of side k*S around the mask bbox--> crop (kS, kS)
          --k x k box average--> (S, S) --network--> (S, S) normals --x k--> (kS, kS) --paste--> (H, W)
    renormalise, zeros outside ``mask``

The crop side is an integer multiple k of S whenever that frames the person inside the
training range (its box spanning 0.78-1.0 of the side: the training camera puts it at 0.9 and
scales the framing by 0.9-1.15), so an image already at S is only shifted, never resampled,
and a larger one is reduced by an exact box filter. Only when no integer k fits (an image
smaller than S, or a person far off the range) is the crop resized by a fractional factor.
That resampling, not the network, is what cost ~2 degrees in the first version (crop ~S·1.02
resized to S and back: every edge pixel blurred twice).

The output is in the camera frame of DESIGN §2 (x right, y up, z towards the viewer); the back
map has n_z < 0.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_CHECKPOINT = WEIGHTS_DIR / "normals_512.pt"
# the same network fine-tuned with bodies fitted to photos as its prior input (its card:
# weights/README.md); the stage takes it for a sample whose body the body stage fitted
FITTED_CHECKPOINT = WEIGHTS_DIR / "normals_512_fitted.pt"
FILL = 0.9          # fraction of the crop side the person's silhouette box spans (training framing)

_MODELS: dict = {}


def default_checkpoint() -> Path:
    """The shipped checkpoint in ``stages/normals/weights/``."""
    return DEFAULT_CHECKPOINT


def checkpoint_for(checkpoint: str | Path, fitted_checkpoint: str | Path, prior_source: str) -> str:
    """The ``normals.checkpoint`` value that predicts a sample whose body prior is ``prior_source``
    ("given" or "fitted").

    A given body takes ``checkpoint``. A fitted one takes ``fitted_checkpoint`` when set (a path,
    or "same" for ``checkpoint``); left '' it takes :data:`FITTED_CHECKPOINT` while
    ``checkpoint`` is the shipped one too, and ``checkpoint`` otherwise (a network of one's own
    is used for every sample unless a fitted one is named beside it).
    """
    if prior_source != "fitted" or str(fitted_checkpoint) == "same":
        return str(checkpoint)
    if str(fitted_checkpoint):
        return str(fitted_checkpoint)
    if str(checkpoint) and resolve_checkpoint(checkpoint).resolve() != DEFAULT_CHECKPOINT.resolve():
        return str(checkpoint)
    return str(FITTED_CHECKPOINT)


def resolve_checkpoint(checkpoint: str | Path = "") -> Path:
    """The checkpoint file a ``normals.checkpoint`` value names ('' = the shipped one)."""
    return Path(checkpoint) if str(checkpoint) else default_checkpoint()


def load_model(checkpoint: str | Path = "", device: str | None = None, expect_size: int = 0):
    """(generator in eval mode, Checkpoint) for a checkpoint path ('' = the shipped one), cached.

    ``expect_size`` > 0: the checkpoint must have been trained at that resolution (else an
    InputError naming the file, the expected and the found size).
    """
    import torch

    from pipeline.errors import InputError

    from .checkpoint import load_checkpoint

    path = resolve_checkpoint(checkpoint)
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    st = path.stat() if path.is_file() else None
    key = (str(path.resolve()), st.st_mtime_ns if st else None, st.st_size if st else None, device)
    if key not in _MODELS:
        ck = load_checkpoint(path)
        size = ck.meta.get("size")
        if not isinstance(size, int) or size < ck.config.multiple or size % ck.config.multiple:
            raise InputError(path, f"normals checkpoint must record its training size (meta['size'], a positive "
                                   f"multiple of {ck.config.multiple}), got {size!r}")
        _MODELS.clear()
        _MODELS[key] = (ck.build(device), ck)
    model, ck = _MODELS[key]
    if expect_size and int(ck.meta["size"]) != int(expect_size):
        raise InputError(path, f"normals checkpoint trained at {ck.meta['size']}^2, expected {expect_size}^2 "
                               f"(normals.network_size); set normals.network_size=0 to take the checkpoint's own")
    return model, ck


def checkpoint_info(checkpoint: str | Path = "", expect_size: int = 0) -> dict:
    """``{"checkpoint": file name, "checkpoint_sha256", "network_size", "checkpoint_step"}`` of the
    checkpoint a ``normals.checkpoint`` value names (validated as :func:`load_model` does)."""
    import hashlib

    path = resolve_checkpoint(checkpoint)
    _, ck = load_model(path, "cpu", expect_size)
    return {"checkpoint": path.name, "checkpoint_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "network_size": int(ck.meta["size"]), "checkpoint_step": int(ck.step)}


def run_network(model, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Network forward on a batch: x (B, 9, S, S) float32 -> front, back (B, S, S, 3) float32 unit."""
    import torch

    dev = next(model.parameters()).device
    with torch.no_grad():
        out = model(torch.from_numpy(np.ascontiguousarray(x, np.float32)).to(dev))
    f = out["front"].permute(0, 2, 3, 1).cpu().numpy()
    b = out["back"].permute(0, 2, 3, 1).cpu().numpy()
    return f, b


def mirror_input(x: np.ndarray) -> np.ndarray:
    """The network input of the left-right mirrored picture: (B, 9, S, S) -> (B, 9, S, S).

    Columns reversed; the body prior's normals (channels 3-5 and 6-8) get their x component
    negated, as mirroring the scene about the camera's y-z plane does to a normal.
    """
    y = np.ascontiguousarray(x[..., ::-1])
    y[:, 3] *= -1.0
    y[:, 6] *= -1.0
    return y


def mirror_normals(n: np.ndarray) -> np.ndarray:
    """Mirror predicted normal maps back: (B, S, S, 3) -> (B, S, S, 3), columns reversed, n_x negated."""
    m = np.ascontiguousarray(n[:, :, ::-1])
    m[..., 0] *= -1.0
    return m


def run_network_mirrored(model, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`run_network` averaged with its prediction of the mirrored picture, mirrored back.

    x (B, 9, S, S) -> front, back (B, S, S, 3) unit. The average is mirror-equivariant by
    construction (the prediction of a mirrored picture is the mirrored prediction), which the
    network alone is only approximately; on the 8 held-out generated people (4 views each) it
    lowers the shipped checkpoint's error at its own size from 6.58 / 6.61 to 6.21 / 6.15 degrees,
    on the 8 bundled people from 7.84 / 7.97 to 7.31 / 7.29, for twice the network time.
    """
    B = x.shape[0]
    f, b = run_network(model, np.concatenate([x, mirror_input(x)]))
    return (_unit(f[:B] + mirror_normals(f[B:])).astype(np.float32),
            _unit(b[:B] + mirror_normals(b[B:])).astype(np.float32))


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


# The training camera frames the person's box at 0.9 of the side and scales that framing by
# 0.9-1.15 (dataset.Augment.scale), so the network has seen boxes spanning 0.78-1.0 of the side.
FILL_RANGE = (0.9 / 1.15, 1.0)


def crop_box(mask: np.ndarray, fill: float = FILL, size: int = 0) -> tuple[int, int, int]:
    """Square crop (top, left, side) centred on the mask's bounding box.

    With ``size`` > 0 the side is the integer multiple k * size whose framing (box extent / side)
    is nearest ``fill`` among those inside :data:`FILL_RANGE`; when none is (an image smaller
    than ``size``, or a person outside the range), or ``size`` is 0, the side spans the box at
    exactly ``fill``.
    """
    vs, us = np.nonzero(mask)
    v0, v1, u0, u1 = vs.min(), vs.max() + 1, us.min(), us.max() + 1
    extent = max(v1 - v0, u1 - u0)
    side = int(np.ceil(extent / fill))
    if size > 0:
        ks = [k for k in range(1, max(2, side // size + 3)) if FILL_RANGE[0] <= extent / (k * size) <= FILL_RANGE[1]]
        if ks:
            side = min(ks, key=lambda k: abs(extent / (k * size) - fill)) * size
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
    """Square (L, L, ...) -> (size, size, ...): an exact k x k box average when L = k * size,
    cv2 area / bilinear otherwise."""
    import cv2

    L = a.shape[0]
    if L == size:
        return a.copy()
    if L > size and L % size == 0:
        k = L // size
        r = a.reshape((size, k, size, k) + a.shape[2:]).astype(np.float32).mean(axis=(1, 3))
        return r.astype(a.dtype) if a.dtype != np.uint8 else np.clip(np.round(r), 0, 255).astype(np.uint8)
    interp = cv2.INTER_AREA if L > size else cv2.INTER_LINEAR
    r = cv2.resize(np.ascontiguousarray(a), (size, size), interpolation=interp)
    return r.reshape((size, size) + a.shape[2:])


def _upsample(n: np.ndarray, side: int) -> np.ndarray:
    """(S, S, 3) -> (side, side, 3) bilinear (pixel centres aligned), renormalised."""
    import cv2

    if n.shape[0] == side:
        return n.copy()
    return _unit(cv2.resize(np.ascontiguousarray(n, np.float32), (side, side), interpolation=cv2.INTER_LINEAR))


def _resize_normals(n: np.ndarray, size: int) -> np.ndarray:
    """Resize a normal map with zeros outside its support; re-normalise, keep the support."""
    support = (np.abs(n).sum(-1) > 0).astype(np.float32)
    r = _resize(n.astype(np.float32), size)
    s = _resize(support, size)
    return np.where((s > 0.5)[..., None], _unit(r), 0.0).astype(np.float32)


def predict_normals(image: np.ndarray, mask: np.ndarray, body_front: np.ndarray, body_back: np.ndarray,
                    checkpoint: str = "", device: str | None = None,
                    expect_size: int = 0, mirror: bool = True) -> tuple[np.ndarray, np.ndarray]:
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
    expect_size : int
        > 0: the training size the checkpoint must have (see :func:`load_model`).
    mirror : bool
        Average with the mirrored picture's prediction (:func:`run_network_mirrored`): on by
        default because it lowers the held-out error by ~0.4-0.6 degrees for ~0.1 s more.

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
    model, ck = load_model(checkpoint, device, expect_size)
    front = np.zeros((H, W, 3), np.float32)
    back = np.zeros((H, W, 3), np.float32)
    if not mask.any():
        return front, back
    S = int(ck.meta["size"])
    top, left, side = crop_box(mask, size=S)
    img_c = _resize(_crop(image * mask[..., None], top, left, side), S)
    m_c = _resize(_crop(mask.astype(np.float32), top, left, side), S) > 0.5
    bf_c = _resize_normals(_crop(np.nan_to_num(body_front).astype(np.float32), top, left, side), S)
    bb_c = _resize_normals(_crop(np.nan_to_num(body_back).astype(np.float32), top, left, side), S)
    x = sample_arrays(img_c, m_c, bf_c, bb_c)["input"][None]
    f, b = (run_network_mirrored if mirror else run_network)(model, x)
    for out, pred, sign in ((front, f[0], 1.0), (back, b[0], -1.0)):
        full = _upsample(pred, side)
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
