"""Integrating the back normal map: negated normals on the front grid, or the view from a
virtual camera behind the person (the two give the same minimiser; :func:`integrate_back`
negates by default, which lets the front map's integrator be reused).

The back map (DESIGN §2) holds, on the front camera's pixel grid, the normals of the farthest
surface in the *front* camera frame, so n_z < 0 there. Orthographic: it is integrated as seen by
a virtual camera looking from behind (a half turn about the y axis), where those normals face
the camera again, and the depth is mapped back into the front camera frame::

      front camera frame (x right, z to the viewer)      virtual back camera (x' = -x, z' = -z)
             z ^                                                   z' ^
               |   front surface                                      |   back surface
        -------+-------> x                                    --------+-------> x'
               |   back surface  (n_z < 0)                            |   front surface
                                                            column u' = W - 1 - u
      normals  n' = (-n_x, n_y, -n_z)     depth  z = -z'     weights  w_u = 1 - w_u'  (forward in
                                                                     u' is backward in u), w_v = w_v'

Perspective: the far surface is seen along the same rays from the same eye, and the energy of
:mod:`stages.depth.bini` is unchanged under ``n -> -n`` (every residual is linear in n), so the
negated normals are integrated with the same K; the distance along the axis is then that of the
back surface.
"""
from __future__ import annotations

import numpy as np

from .bini import BilateralIntegrator, IntegrationResult


def back_view(normals: np.ndarray, mask: np.ndarray, prior: np.ndarray | None = None,
              perspective: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Front-frame back map -> (normals, mask, prior) as the virtual back camera sees them.

    Parameters
    ----------
    normals : (H, W, 3) float   back normals in the front camera frame (n_z < 0)
    mask : (H, W) bool
    prior : (H, W) float or None   prior depth of the back surface in the front camera convention
    perspective : bool             negate instead of mirroring (see the module docstring)
    """
    n = np.asarray(normals, dtype=np.float64)
    if perspective:
        return -n, np.asarray(mask, bool), prior
    nb = n[:, ::-1].copy()
    nb[..., 0] *= -1.0
    nb[..., 2] *= -1.0
    pb = None if prior is None else -np.asarray(prior, dtype=np.float64)[:, ::-1]
    return nb, np.asarray(mask, bool)[:, ::-1].copy(), pb


def from_back_view(res: IntegrationResult, perspective: bool = False) -> IntegrationResult:
    """Map a result integrated in the back view into the front camera frame (see module docstring)."""
    if perspective:
        return res
    import dataclasses

    return dataclasses.replace(res, depth=-res.depth[:, ::-1], w_u=1.0 - res.w_u[:, ::-1],
                               w_v=res.w_v[:, ::-1], valid=res.valid[:, ::-1])


def integrate_back(normals: np.ndarray, mask: np.ndarray, *, pixel_size: float = 1.0,
                   K: np.ndarray | None = None, prior: np.ndarray | None = None,
                   integrator: BilateralIntegrator | None = None, view: str = "negate",
                   **kwargs) -> IntegrationResult:
    """Bilateral integration of a back normal map; the depth comes back in the front camera frame.

    Parameters are those of :func:`stages.depth.bini.bilateral_integration` (``normals`` with
    n_z < 0, ``prior`` in the front camera convention). Orthographic: ``depth`` is the camera-frame
    z of the back surface (below the front one); perspective: its distance along the axis.

    view : "negate" (default) or "mirror"
        "negate" integrates ``-normals`` on the front camera's own pixel grid (the energy is
        unchanged under n -> -n, and a surface's slopes do not depend on the sign of its normal),
        so an ``integrator`` built for the front mask can be reused; "mirror" integrates in the
        virtual back camera (module docstring; orthographic only, perspective always negates).
        Both give the same minimiser; the iterates differ by the pixel order.
    integrator : BilateralIntegrator or None
        One built for ``mask`` (and the same camera), e.g. the front map's: its pixel graph is
        reused (view "negate" only; a different mask gets a new integrator).
    """
    persp = K is not None
    if view not in ("negate", "mirror"):
        raise ValueError(f"view must be 'negate' or 'mirror', got {view!r}")
    if view == "negate" or persp:
        m = np.asarray(mask, bool)
        if integrator is None or integrator.mask.shape != m.shape or not np.array_equal(integrator.mask, m):
            integrator = BilateralIntegrator(m, pixel_size=pixel_size, K=K)
        return integrator.integrate(-np.asarray(normals, dtype=np.float64), prior=prior, **kwargs)
    nb, mb, pb = back_view(normals, mask, prior, perspective=False)
    if kwargs.get("prior_bounds") is not None:    # z' = -z mirrored: the bounds swap
        lo, hi = kwargs["prior_bounds"]
        kwargs["prior_bounds"] = (-np.asarray(hi, np.float64)[:, ::-1], -np.asarray(lo, np.float64)[:, ::-1])
    res = BilateralIntegrator(mb, pixel_size=pixel_size, K=K).integrate(nb, prior=pb, **kwargs)
    return from_back_view(res, perspective=False)
