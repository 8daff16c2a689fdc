"""The compact body model: a linear-blend-skinning body with a linear shape basis.

Derived once from the anny body model by :mod:`data.export_body_model` and committed as
``stages/body/weights/body_model.npz`` (see the README card there), so nothing at run time
needs anny. The model lives in anny's frame: metres, +Z up, facing -Y, the body's left side
at +X, origin at the pelvis.

Skeleton: :data:`BONES` (19 bones; each merges a group of anny's bones, its joint is the head
of the group's first bone). Kinematics follow the rest-frame convention: every bone's local
rotation ``R_j`` is expressed in axes parallel to the model frame at rest (a rest pose of all
identities is the template), and

    G_root = [R_root, J_root],      G_j = G_parent(j) [R_j, J_j - J_parent(j)]
    A_j = G_j [I, -J_j]             (the skinning transform: rest -> posed)
    v'  = scale * sum_j w_vj A_j v + transl

The shape is ``template + sum_k beta_k shapedirs_k`` (vertices) and
``joints + sum_k beta_k jointdirs_k`` (rest joints); the coefficients are unit-variance over
the sampled phenotypes, so ``sum beta^2`` is a Gaussian prior.

Keypoints: ``regressor`` (33, n) gives BlazePose's 33 landmarks as linear combinations of the
posed vertices; rows of landmarks with no counterpart are zero and ``kp_valid`` is False.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

WEIGHTS = Path(__file__).resolve().parent / "weights" / "body_model.npz"

BONES = ("root", "spine", "chest", "neck", "head",
         "clavicle.L", "upperarm.L", "lowerarm.L", "hand.L",
         "clavicle.R", "upperarm.R", "lowerarm.R", "hand.R",
         "upperleg.L", "lowerleg.L", "foot.L",
         "upperleg.R", "lowerleg.R", "foot.R")
PARENT_NAMES = {"root": None, "spine": "root", "chest": "spine", "neck": "chest", "head": "neck",
                "clavicle.L": "chest", "upperarm.L": "clavicle.L", "lowerarm.L": "upperarm.L",
                "hand.L": "lowerarm.L",
                "clavicle.R": "chest", "upperarm.R": "clavicle.R", "lowerarm.R": "upperarm.R",
                "hand.R": "lowerarm.R",
                "upperleg.L": "root", "lowerleg.L": "upperleg.L", "foot.L": "lowerleg.L",
                "upperleg.R": "root", "lowerleg.R": "upperleg.R", "foot.R": "lowerleg.R"}
PARENTS = np.array([-1 if PARENT_NAMES[b] is None else BONES.index(PARENT_NAMES[b]) for b in BONES], np.int64)

BLAZEPOSE = ("nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
             "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
             "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
             "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip", "right_hip",
             "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel", "right_heel",
             "left_foot_index", "right_foot_index")

_ARRAYS = {  # name -> (dtype kind, ndim)
    "template": ("f", 2), "faces": ("i", 2), "weights": ("f", 2), "joints": ("f", 2),
    "shapedirs": ("f", 3), "jointdirs": ("f", 3), "parents": ("i", 1), "regressor": ("f", 2),
    "kp_valid": ("b", 1), "pheno_from_beta": ("f", 2), "phenotype_labels": ("U", 1),
}


@dataclass(frozen=True)
class BodyModel:
    """The compact model, float64 numpy (shapes: n vertices, m faces, J bones, K shape coefficients).

    template : (n, 3)       rest vertices at the mean shape (metres, anny's frame)
    faces : (m, 3) int64
    weights : (n, J)        skinning weights, rows sum to 1
    joints : (J, 3)         rest joint positions at the mean shape
    shapedirs : (K, n, 3)   vertex offsets per unit coefficient
    jointdirs : (K, J, 3)   joint offsets per unit coefficient
    parents : (J,) int64    parent bone, -1 for the root (parents come before children)
    regressor : (33, n)     BlazePose landmarks from posed vertices (zero rows where invalid)
    kp_valid : (33,) bool
    pheno_from_beta : (K + 1, P)  linear map [beta, 1] -> anny phenotype values (approximate)
    phenotype_labels : (P,) str
    """

    template: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    joints: np.ndarray
    shapedirs: np.ndarray
    jointdirs: np.ndarray
    parents: np.ndarray
    regressor: np.ndarray
    kp_valid: np.ndarray
    pheno_from_beta: np.ndarray
    phenotype_labels: tuple

    @property
    def n_shape(self) -> int:
        return int(self.shapedirs.shape[0])

    @property
    def n_bones(self) -> int:
        return int(self.joints.shape[0])

    def phenotype(self, beta: np.ndarray) -> dict:
        """Approximate anny phenotype values (clipped to [0, 1]) of shape coefficients ``beta`` (K,)."""
        p = np.append(np.asarray(beta, np.float64), 1.0) @ self.pheno_from_beta
        return {k: float(np.clip(v, 0.0, 1.0)) for k, v in zip(self.phenotype_labels, p)}


def load_model(path: str | Path = WEIGHTS) -> BodyModel:
    """Load and validate the compact model.

    Raises
    ------
    InputError
        Missing or unreadable file, a missing array, or arrays whose shapes do not agree.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "the body model file is missing (regenerate it with "
                               "`python -m data.export_body_model`, which needs anny)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(path, f"cannot read the body model ({exc})") from None
    for name, (kind, ndim) in _ARRAYS.items():
        if name not in data:
            raise InputError(path, f"the body model lacks the array {name!r} (has {sorted(data)})")
        a = data[name]
        if a.ndim != ndim or (kind == "f" and a.dtype.kind != "f") or (kind == "i" and a.dtype.kind not in "iu"):
            raise InputError(path, f"array {name!r} must be {ndim}-D of kind {kind!r}, got {a.shape} {a.dtype}")
    f64 = {k: data[k].astype(np.float64) for k in ("template", "weights", "joints", "shapedirs", "jointdirs",
                                                 "regressor", "pheno_from_beta")}
    n, J, K = len(f64["template"]), len(f64["joints"]), len(f64["shapedirs"])
    faces, parents = data["faces"].astype(np.int64), data["parents"].astype(np.int64)
    want = {"template": (n, 3), "weights": (n, J), "joints": (J, 3), "shapedirs": (K, n, 3),
            "jointdirs": (K, J, 3), "regressor": (len(BLAZEPOSE), n), "pheno_from_beta": (K + 1, None)}
    for name, shape in want.items():
        got = f64[name].shape
        if any(w is not None and w != g for w, g in zip(shape, got)) or len(got) != len(shape):
            raise InputError(path, f"array {name!r} must have shape {shape}, got {got}")
    if faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= n:
        raise InputError(path, f"faces must be (m, 3) indices into {n} vertices, got {faces.shape} "
                               f"in {faces.min()}..{faces.max()}")
    if parents.shape != (J,) or parents[0] != -1 or np.any(parents[1:] >= np.arange(1, J)) or np.any(parents[1:] < 0):
        raise InputError(path, f"parents must list each bone's parent before it, got {parents.tolist()}")
    if not all(np.all(np.isfinite(a)) for a in f64.values()):
        raise InputError(path, "the body model holds non-finite values")
    if np.abs(f64["weights"].sum(1) - 1).max() > 1e-2:
        raise InputError(path, "skinning weights must sum to 1 per vertex")
    return BodyModel(faces=faces, parents=parents, kp_valid=data["kp_valid"].astype(bool),
                     phenotype_labels=tuple(str(s) for s in data["phenotype_labels"]), **f64)


# --------------------------------------------------------------------------- numpy reference
def rotation_matrix(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices (Rodrigues), numpy."""
    aa = np.asarray(aa, np.float64)
    th = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = aa / np.maximum(th, 1e-12)
    Kx = np.zeros(aa.shape[:-1] + (3, 3))
    Kx[..., 0, 1], Kx[..., 0, 2] = -k[..., 2], k[..., 1]
    Kx[..., 1, 0], Kx[..., 1, 2] = k[..., 2], -k[..., 0]
    Kx[..., 2, 0], Kx[..., 2, 1] = -k[..., 1], k[..., 0]
    s, c = np.sin(th)[..., None], np.cos(th)[..., None]
    return np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)


def pose_reference(model: BodyModel, beta: np.ndarray, R: np.ndarray, transl=(0.0, 0.0, 0.0),
                   scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slow reference of :func:`pose` for one body: loops over bones and vertices.

    Parameters
    ----------
    beta : (K,) shape coefficients;  R : (J, 3, 3) local rotations;  transl : (3,);  scale : float

    Returns
    -------
    V : (n, 3) posed vertices, keypoints : (33, 3) (NaN where invalid), joints : (J, 3) posed joints
    """
    beta = np.asarray(beta, np.float64)
    Vr = model.template + np.tensordot(beta, model.shapedirs, axes=1)
    Jr = model.joints + np.tensordot(beta, model.jointdirs, axes=1)
    G = []
    for j, p in enumerate(model.parents):
        L = np.eye(4)
        L[:3, :3] = R[j]
        L[:3, 3] = Jr[j] if p < 0 else Jr[j] - Jr[p]
        G.append(L if p < 0 else G[p] @ L)
    A = []
    for j in range(len(G)):
        back = np.eye(4)
        back[:3, 3] = -Jr[j]
        A.append(G[j] @ back)
    V = np.zeros_like(Vr)
    for i in range(len(Vr)):
        M = np.zeros((4, 4))
        for j in np.flatnonzero(model.weights[i]):
            M += model.weights[i, j] * A[j]
        V[i] = M[:3, :3] @ Vr[i] + M[:3, 3]
    V = scale * V + np.asarray(transl, np.float64)
    joints = scale * np.array([g[:3, 3] for g in G]) + np.asarray(transl, np.float64)
    kp = model.regressor @ V
    kp[~model.kp_valid] = np.nan
    return V, kp, joints


# --------------------------------------------------------------------------- torch
class TorchBody:
    """The model's arrays as torch tensors, optionally restricted to a subset of the vertices.

    Parameters
    ----------
    model : BodyModel
    vertices : (s,) int array or None
        Keep only these vertices (the fit poses a subsample; the keypoints' support is always
        kept so the landmarks stay exact). None keeps all.
    dtype : torch dtype; float32 by default because the fit needs no more and runs ~2x faster.
    """

    def __init__(self, model: BodyModel, vertices: np.ndarray | None = None, dtype=None):
        import torch

        dtype = dtype or torch.float32
        self.model = model
        if vertices is None:
            idx = np.arange(len(model.template))
        else:
            support = np.flatnonzero(np.abs(model.regressor).sum(0) > 0)
            idx = np.union1d(np.asarray(vertices, np.int64), support)
        self.index = idx                                   # (s,) rows of the full model kept here
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)  # noqa: E731
        self.template = t(model.template[idx])
        self.weights = t(model.weights[idx])
        self.shapedirs = t(model.shapedirs[:, idx].reshape(model.n_shape, -1))
        self.joints = t(model.joints)
        self.jointdirs = t(model.jointdirs.reshape(model.n_shape, -1))
        self.regressor = t(model.regressor[:, idx])
        self.parents = [int(p) for p in model.parents]
        self.dtype = dtype


def rodrigues(aa):
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices, torch; smooth at zero (eps in the norm)."""
    import torch

    th = torch.sqrt((aa * aa).sum(-1, keepdim=True) + 1e-12)
    k = aa / th
    z = torch.zeros_like(k[..., 0])
    Kx = torch.stack([z, -k[..., 2], k[..., 1], k[..., 2], z, -k[..., 0], -k[..., 1], k[..., 0], z],
                     -1).reshape(aa.shape[:-1] + (3, 3))
    s, c = torch.sin(th)[..., None], torch.cos(th)[..., None]
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    return eye + s * Kx + (1 - c) * (Kx @ Kx)


def rot6d(x):
    """(..., 6) two columns -> (..., 3, 3) rotation (Gram-Schmidt; continuous representation)."""
    import torch

    a, b = x[..., :3], x[..., 3:]
    e1 = a / torch.linalg.norm(a, dim=-1, keepdim=True).clamp_min(1e-9)
    b = b - (e1 * b).sum(-1, keepdim=True) * e1
    e2 = b / torch.linalg.norm(b, dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.stack([e1, e2, torch.cross(e1, e2, dim=-1)], dim=-1)


def pose(body: TorchBody, shape, rotations, transl, scale):
    """Batched LBS forward (pure: tensors in, tensors out).

    Parameters
    ----------
    body : TorchBody
    shape : (B, K) shape coefficients
    rotations : (B, J, 3) axis-angle, (B, J, 6) 6D or (B, J, 3, 3) matrices; local, rest-frame axes
    transl : (B, 3);  scale : (B,) or (B, 1) global scale (applied about the model origin)

    Returns
    -------
    V : (B, s, 3) posed vertices (s = the kept vertices), keypoints : (B, 33, 3) (zeros where the
    model has no counterpart: mask with ``model.kp_valid``), joints : (B, J, 3)
    """
    import torch

    B = shape.shape[0]
    if rotations.shape[-1] == 3 and rotations.dim() == 3:
        R = rodrigues(rotations)
    elif rotations.shape[-1] == 6:
        R = rot6d(rotations)
    else:
        R = rotations
    Vr = body.template[None] + (shape @ body.shapedirs).reshape(B, -1, 3)
    Jr = body.joints[None] + (shape @ body.jointdirs).reshape(B, -1, 3)
    Gr, Gt = [], []                                     # global rotation and joint position per bone
    for j, p in enumerate(body.parents):
        if p < 0:
            Gr.append(R[:, j])
            Gt.append(Jr[:, j])
        else:
            Gr.append(Gr[p] @ R[:, j])
            Gt.append(Gt[p] + (Gr[p] @ (Jr[:, j] - Jr[:, p])[..., None])[..., 0])
    Grot = torch.stack(Gr, 1)                           # (B, J, 3, 3)
    Gpos = torch.stack(Gt, 1)                           # (B, J, 3)
    At = Gpos - (Grot @ Jr[..., None])[..., 0]          # translation of A_j
    A = torch.cat([Grot.reshape(B, -1, 9), At], -1)     # (B, J, 12)
    M = torch.einsum("vj,bjk->bvk", body.weights, A)    # (B, s, 12)
    V = (M[..., :9].reshape(B, -1, 3, 3) @ Vr[..., None])[..., 0] + M[..., 9:]
    scale = scale.reshape(B, 1, 1)
    V = scale * V + transl[:, None]
    joints = scale * Gpos + transl[:, None]
    kp = torch.einsum("kv,bvd->bkd", body.regressor, V)
    return V, kp, joints
