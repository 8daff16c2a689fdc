"""The pixel graph of a mask: unknowns, one-sided difference edges, connected components.

Every pixel inside the mask is one unknown (row-major order). Two 4-neighbours that are both
inside the mask share an *edge*; the edge is the forward difference of its first pixel and the
backward difference of its second one (Cao et al. 2022, the one-sided differences of eq. 3)::

        u ->                         forward  difference of p along u:  z[q] - z[p]
      +---+---+---+                  backward difference of q along u:  z[q] - z[p]
    v | p | q |   |      edge (p, q)
    | +---+---+---+                  the same edge, seen from its two ends, with the two
    v | r |   |   |      edge (p, r)  pixels' own normals (and so their own weights)
      +---+---+---+

Row ``v`` grows downwards, so the vertical difference is ``z[v + 1] - z[v]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PixelGraph:
    """Unknowns and edges of a mask.

    Attributes
    ----------
    mask : (H, W) bool
    index : (H, W) int64         unknown of each pixel, -1 outside the mask
    v, u : (N,) int64            pixel coordinates of the unknowns
    edges_u : (Eu, 2) int64      horizontal edges (p, right neighbour of p)
    edges_v : (Ev, 2) int64      vertical edges (p, lower neighbour of p)
    fwd_u, bwd_u : (N,) int64    edge of the forward / backward u-difference of each pixel, -1 if none
    fwd_v, bwd_v : (N,) int64    the same along v
    labels : (N,) int64          connected component (4-neighbourhood) of each unknown, 0-based
    n_components : int
    """

    mask: np.ndarray
    index: np.ndarray
    v: np.ndarray
    u: np.ndarray
    edges_u: np.ndarray
    edges_v: np.ndarray
    fwd_u: np.ndarray
    bwd_u: np.ndarray
    fwd_v: np.ndarray
    bwd_v: np.ndarray
    labels: np.ndarray
    n_components: int

    @property
    def n(self) -> int:
        return int(self.v.size)

    def degree(self) -> np.ndarray:
        """(N,) int64 number of edges at each unknown (0 for an isolated pixel)."""
        return ((self.fwd_u >= 0).astype(np.int64) + (self.bwd_u >= 0) + (self.fwd_v >= 0) + (self.bwd_v >= 0))

    def component_sizes(self) -> np.ndarray:
        """(n_components,) int64 number of pixels of each component."""
        return np.bincount(self.labels, minlength=self.n_components)

    def scatter(self, values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """(N,) values of the unknowns -> (H, W) float64 image, ``fill`` outside the mask."""
        img = np.full(self.mask.shape, fill, dtype=np.float64)
        img[self.mask] = values
        return img


def pixel_graph(mask: np.ndarray) -> PixelGraph:
    """Build the :class:`PixelGraph` of a boolean mask.

    Parameters
    ----------
    mask : (H, W) bool

    Returns
    -------
    PixelGraph
    """
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    H, W = mask.shape
    index = np.full((H, W), -1, dtype=np.int64)
    n = int(mask.sum())
    index[mask] = np.arange(n, dtype=np.int64)
    v, u = np.nonzero(mask)

    both_u = mask[:, :-1] & mask[:, 1:]
    edges_u = np.stack([index[:, :-1][both_u], index[:, 1:][both_u]], axis=1)
    both_v = mask[:-1, :] & mask[1:, :]
    edges_v = np.stack([index[:-1, :][both_v], index[1:, :][both_v]], axis=1)

    def ends(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fwd = np.full(n, -1, dtype=np.int64)
        bwd = np.full(n, -1, dtype=np.int64)
        e = np.arange(len(edges), dtype=np.int64)
        fwd[edges[:, 0]] = e
        bwd[edges[:, 1]] = e
        return fwd, bwd

    fwd_u, bwd_u = ends(edges_u)
    fwd_v, bwd_v = ends(edges_v)
    lab, ncomp = ndimage.label(mask, structure=[[0, 1, 0], [1, 1, 1], [0, 1, 0]])
    labels = (lab[mask] - 1).astype(np.int64)
    return PixelGraph(mask=mask, index=index, v=v.astype(np.int64), u=u.astype(np.int64),
                      edges_u=edges_u.astype(np.int64).reshape(-1, 2), edges_v=edges_v.astype(np.int64).reshape(-1, 2),
                      fwd_u=fwd_u, bwd_u=bwd_u, fwd_v=fwd_v, bwd_v=bwd_v, labels=labels, n_components=int(ncomp))
