"""The camera of a sample (``camera.json``) and the pixel <-> camera-frame maps.

Camera frame (DESIGN §2): x right, y up, z towards the viewer. Image: row v down, column u
right; pixel (v, u) has its centre at integer coordinates::

        u ->                          y
      +---------+                     ^
    v |         |                     |
    | |  image  |                     +----> x      (z out of the screen, towards you)
    v |         |
      +---------+

Orthographic (default): the ray of pixel (v, u) is parallel to -z through
``x = cx + (u - (W-1)/2) s``, ``y = cy - (v - (H-1)/2) s``, s = ``pixel_size``. The depth map
holds the camera-frame **z** of the surface (larger = nearer the viewer), so the front map is
above the back map.

Perspective (on request): the eye is at the origin looking along -z; pixel (v, u) sees the
direction ``((u - K[0,2]) / K[0,0], -(v - K[1,2]) / K[1,1], -1)`` and the depth map holds the
distance **d > 0 along the optical axis**: the point is ``d * that direction``.

``world_to_camera`` (4 x 4) takes points of the ground-truth frame (metres) to the camera
frame; evaluation uses its inverse to put reconstructions into the scan's frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Camera:
    """A sample's camera. See the module docstring for the conventions.

    Attributes
    ----------
    width, height : int
    projection : "orthographic" or "perspective"
    pixel_size : float          orthographic: metres per pixel
    center : (2,) float          orthographic: camera-frame (x, y) of the image centre
    K : (3, 3) float or None     perspective intrinsics
    world_to_camera : (4, 4) float
    """

    width: int
    height: int
    projection: str = "orthographic"
    pixel_size: float = 1.0
    center: tuple[float, float] = (0.0, 0.0)
    K: tuple[tuple[float, ...], ...] | None = None
    world_to_camera: tuple[tuple[float, ...], ...] = field(
        default_factory=lambda: tuple(map(tuple, np.eye(4).tolist())))

    def __post_init__(self) -> None:
        if self.projection not in ("orthographic", "perspective"):
            raise ValueError(f"projection must be 'orthographic' or 'perspective', got {self.projection!r}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if self.projection == "perspective" and self.K is None:
            raise ValueError("a perspective camera needs K")

    # ------------------------------------------------------------------ matrices
    @property
    def T(self) -> np.ndarray:
        """(4, 4) float64 world -> camera."""
        return np.asarray(self.world_to_camera, dtype=np.float64)

    @property
    def Kmat(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64)

    def to_camera(self, P: np.ndarray) -> np.ndarray:
        """(n, 3) world points -> (n, 3) camera-frame points."""
        T = self.T
        return np.asarray(P, np.float64) @ T[:3, :3].T + T[:3, 3]

    def to_world(self, P: np.ndarray) -> np.ndarray:
        """(n, 3) camera-frame points -> (n, 3) world points."""
        T = self.T
        return (np.asarray(P, np.float64) - T[:3, 3]) @ T[:3, :3]

    def rotate_to_world(self, N: np.ndarray) -> np.ndarray:
        """(n, 3) camera-frame directions -> world directions."""
        return np.asarray(N, np.float64) @ self.T[:3, :3]

    # ------------------------------------------------------------------ pixels
    def pixel_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """Orthographic: (H, W) camera-frame x and y of every pixel centre."""
        v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        s = self.pixel_size
        return (self.center[0] + (u - (self.width - 1) / 2) * s,
                self.center[1] - (v - (self.height - 1) / 2) * s)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame rays of every pixel, row-major: origins (H*W, 3) and unit directions (H*W, 3).

        Orthographic origins lie on the plane z = ``far`` in front of everything the camera
        frame holds within +-1e3 units; perspective origins are the eye.
        """
        H, W = self.height, self.width
        if self.projection == "orthographic":
            x, y = self.pixel_xy()
            o = np.stack([x.ravel(), y.ravel(), np.full(H * W, 1e3)], axis=1)
            d = np.tile([0.0, 0.0, -1.0], (H * W, 1))
            return o, d
        K = self.Kmat
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        d = np.stack([(u - K[0, 2]) / K[0, 0], -(v - K[1, 2]) / K[1, 1], -np.ones_like(u)], axis=-1).reshape(-1, 3)
        return np.zeros_like(d), d / np.linalg.norm(d, axis=1, keepdims=True)

    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) camera-frame points -> their pixels (n, 2) as (u, v) and depths (n,) (the
        conventions above: orthographic z, perspective the distance along the optical axis)."""
        P = np.asarray(P, np.float64)
        if self.projection == "orthographic":
            s = self.pixel_size
            return np.stack([(P[:, 0] - self.center[0]) / s + (self.width - 1) / 2,
                             (self.center[1] - P[:, 1]) / s + (self.height - 1) / 2], axis=1), P[:, 2].copy()
        K = self.Kmat
        d = -P[:, 2]
        return np.stack([K[0, 0] * P[:, 0] / d + K[0, 2], -K[1, 1] * P[:, 1] / d + K[1, 2]], axis=1), d

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(n, 2) pixels (u, v) at depths (n,) -> (n, 3) camera-frame points (the inverse of
        :meth:`project`; :meth:`backproject` for a whole map)."""
        uv, depth = np.asarray(uv, np.float64), np.asarray(depth, np.float64)
        if self.projection == "orthographic":
            s = self.pixel_size
            return np.stack([self.center[0] + (uv[:, 0] - (self.width - 1) / 2) * s,
                             self.center[1] - (uv[:, 1] - (self.height - 1) / 2) * s, depth], axis=1)
        K = self.Kmat
        return np.stack([depth * (uv[:, 0] - K[0, 2]) / K[0, 0], -depth * (uv[:, 1] - K[1, 2]) / K[1, 1], -depth],
                        axis=1)

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth map (conventions above) -> (H, W, 3) camera-frame points (NaN where depth is)."""
        depth = np.asarray(depth, np.float64)
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth must be ({self.height}, {self.width}), got {depth.shape}")
        if self.projection == "orthographic":
            x, y = self.pixel_xy()
            return np.stack([x, y, depth], axis=-1)
        K = self.Kmat
        v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        return np.stack([depth * (u - K[0, 2]) / K[0, 0], -depth * (v - K[1, 2]) / K[1, 1], -depth], axis=-1)

    # ------------------------------------------------------------------ json
    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"projection": self.projection, "width": self.width, "height": self.height,
                             "world_to_camera": [list(r) for r in self.world_to_camera],
                             "units": "metres"}
        if self.projection == "orthographic":
            d.update(pixel_size=self.pixel_size, center=list(self.center))
        else:
            d["K"] = [list(r) for r in self.K]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any], path: str | Path = "camera.json") -> "Camera":
        try:
            K = d.get("K")
            return cls(width=int(d["width"]), height=int(d["height"]), projection=d.get("projection", "orthographic"),
                       pixel_size=float(d.get("pixel_size", 1.0)), center=tuple(map(float, d.get("center", (0, 0)))),
                       K=None if K is None else tuple(tuple(map(float, r)) for r in K),
                       world_to_camera=tuple(tuple(map(float, r)) for r in d.get("world_to_camera", np.eye(4).tolist())))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(path, f"invalid camera description ({exc})") from None

    @classmethod
    def load(cls, path: str | Path) -> "Camera":
        from .io import read_json
        return cls.from_json(read_json(path), path)

    @staticmethod
    def look_from_front(width: int, height: int, bounds_min: np.ndarray, bounds_max: np.ndarray,
                        yaw_deg: float = 0.0, up: str = "z", front: str = "-y", margin: float = 0.05) -> "Camera":
        """An orthographic camera that frames a person standing along ``up`` and facing ``front``.

        The world is first turned by ``yaw_deg`` about the up axis (ICON renders CAPE at 0, 120
        and 240 degrees this way), then mapped so that up -> camera y and front -> camera z.
        The box (after the turn) is centred with ``margin`` of the image left free.
        """
        axes = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}
        sgn = -1.0 if front.startswith("-") else 1.0
        zc = sgn * np.array(axes[front.lstrip("+-")], float)
        yc = np.array(axes[up], float)
        xc = np.cross(yc, zc)
        R = np.stack([xc, yc, zc])  # rows: camera axes in world coordinates
        a = np.deg2rad(yaw_deg)
        # rotation about the up axis (Rodrigues)
        k = yc
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        Ry = np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx
        R = R @ Ry
        lo, hi = np.asarray(bounds_min, float), np.asarray(bounds_max, float)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        c = corners @ R.T
        cmin, cmax = c.min(0), c.max(0)
        mid = (cmin + cmax) / 2
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -mid  # box centred at the camera-frame origin
        ext = cmax - cmin
        s = max(ext[0] / width, ext[1] / height) / (1 - 2 * margin)
        return Camera(width=width, height=height, pixel_size=float(s), center=(0.0, 0.0),
                      world_to_camera=tuple(map(tuple, T.tolist())))
