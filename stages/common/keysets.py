"""Sets of integer keys (edges, triangles, pixels as int64 codes) by sorting.

numpy 2's ``np.unique`` and ``np.isin`` hash int64 keys; on the 10^5-10^6 edge keys of a
512^2 person that took 0.3-1.2 s a call on this machine (load 2-11), against 0.01-0.1 s for
a sort, and ``close_holed`` makes a dozen such calls. These are the sort-based equivalents
that stitch, interpolate and complete share, each checked against numpy's in the tests::

    unique_keys(a)       == np.unique(a)
    unique_inverse(a)    == np.unique(a, return_inverse=True)
    member(a, b)         == np.isin(a, b)
"""
from __future__ import annotations

import numpy as np


def unique_keys(a: np.ndarray) -> np.ndarray:
    """Sorted distinct values of a 1-d integer array (``np.unique(a)``).

    Parameters
    ----------
    a : (n,) int

    Returns
    -------
    (k,) same dtype, ascending
    """
    s = np.sort(np.asarray(a).ravel())
    if len(s) == 0:
        return s
    keep = np.empty(len(s), bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def unique_inverse(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(a, return_inverse=True)`` for a 1-d integer array (inverse: (n,) int64)."""
    a = np.asarray(a).ravel()
    order = np.argsort(a)
    s = a[order]
    if len(s) == 0:
        return s, np.zeros(0, np.int64)
    new = np.empty(len(s), bool)
    new[0] = True
    np.not_equal(s[1:], s[:-1], out=new[1:])
    rank = np.cumsum(new) - 1
    inv = np.empty(len(a), np.int64)
    inv[order] = rank
    return s[new], inv


def member(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each value of ``a``, whether it occurs in ``b`` (``np.isin(a, b)``), any shapes.

    Returns
    -------
    bool array of ``a``'s shape
    """
    a = np.asarray(a)
    flat = a.ravel()
    sb = np.sort(np.asarray(b).ravel())
    if len(sb) == 0 or len(flat) == 0:
        return np.zeros(a.shape, bool)
    order = np.argsort(flat)
    sa = flat[order]
    pos = np.minimum(np.searchsorted(sb, sa), len(sb) - 1)
    out = np.empty(len(flat), bool)
    out[order] = sb[pos] == sa
    return out.reshape(a.shape)
