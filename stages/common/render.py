"""Ray-cast renderer: front/back normal maps, depth maps, masks and a shaded image of a mesh.

One ray per pixel (``Camera.rays()``), cast with embree (``embreex``, the engine under trimesh's
``RayMeshIntersector``, called directly: its float64 <-> float32 wrapping doubled the cost of
a cast). Each ray is cast twice: once forwards from in front of the mesh (its first hit is the
**front** surface) and once backwards from behind the mesh along the reversed ray (its first
hit is the **farthest** hit along the original ray, the **back** surface). Embree returns the
ray parameter and the barycentric coordinates of each hit; as trimesh does, the mesh is moved
to its box corner and scaled to ~100 units first, so float32 precision does not depend on the
units, and the ray parameter is then recomputed in float64 on the plane of the hit triangle::

        camera / eye                                 front hit        back hit
           o ----------------------------------------->| ............ |<------------ o
           forward ray: first hit = nearest            |   (inside)   |   reversed ray from
                                                       |              |   behind the mesh

Both hits of pixel (v, u) lie on the same camera ray, so the front and back maps share one
pixel grid (DESIGN §2). A pixel is in the mask when both casts hit; embree misses a grazing ray
in one direction only very rarely, and such a pixel is dropped from both maps, so the front and
back masks coincide pixel for pixel by construction.

Normals are the mesh's **outward** normals (its winding), never flipped towards the viewer: on
a closed, consistently wound mesh the front hit is where the ray enters (n_z > 0 in the camera
frame) and the back hit where it leaves (n_z < 0). Smooth normals interpolate area-weighted
vertex normals with the barycentric coordinates of the hit; ``smooth=False`` gives face normals.

Depth follows the :mod:`pipeline.camera` conventions: orthographic maps hold the camera-frame
z of the hit (front above back), perspective maps the positive distance along the optical axis.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.camera import Camera
from stages.common.meshcheck import bounds, check_mesh


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Render:
    """What :meth:`Renderer.render` returns (all on the camera's (H, W) pixel grid).

    Attributes
    ----------
    mask : (H, W) bool
        Pixels whose ray hits the mesh; the front and back maps share it.
    normal_front : (H, W, 3) float32
        Unit normals of the nearest hit in the camera frame (x right, y up, z towards the
        viewer); zeros outside the mask.
    normal_back : (H, W, 3) float32
        Unit normals of the farthest hit along the same ray, same frame; zeros outside.
    depth_front, depth_back : (H, W) float32
        Depth of the hits in the Camera conventions; NaN outside the mask.
    face_front, face_back : (H, W) int64
        Index of the hit triangle, -1 outside the mask.
    color : (H, W, 3) uint8 or None
        Vertex colours interpolated at the front hit (black outside), when the mesh has them.
    """

    mask: np.ndarray
    normal_front: np.ndarray
    normal_back: np.ndarray
    depth_front: np.ndarray
    depth_back: np.ndarray
    face_front: np.ndarray
    face_back: np.ndarray
    color: np.ndarray | None = None


@dataclass(frozen=True)
class Hits:
    """What :meth:`Renderer.front_hits` returns: the front hit of every pixel of the mask.

    Attributes
    ----------
    pixels : (k,) int64          flat indices ``v * W + u`` of the mask's pixels, increasing
    face : (k,) int64            the hit triangle
    bary : (k, 3) float64        barycentric weights of the hit in it (for its corners F[face])
    normal : (k, 3) float64      camera-frame unit normal there (as ``Render.normal_front``)
    """

    pixels: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    normal: np.ndarray


# --------------------------------------------------------------------------- helpers
def _mul(P: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``P @ M.T`` for (k, 3) P and (3, 3) M, by broadcasting. Measured here for 512² points:
    ``@`` 0.06 s, ``np.dot`` 0.002 s on an idle machine but 0.2 s when its BLAS threads compete
    with other processes, broadcasting a steady ~0.01 s."""
    return P[:, 0:1] * M[:, 0] + P[:, 1:2] * M[:, 1] + P[:, 2:3] * M[:, 2]


def vertex_normals(V: np.ndarray, F: np.ndarray, cross: np.ndarray | None = None) -> np.ndarray:
    """Area-weighted vertex normals (sum of the incident faces' cross products, normalised).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    cross : (m, 3) float64 or None   the faces' edge cross products, if already computed
                                     (:func:`_face_cross`)

    Returns
    -------
    (n, 3) float64 unit normals, oriented by the winding of F (zeros at isolated vertices).
    """
    c = _face_cross(V, F) if cross is None else cross  # |c| = 2 * area
    N = np.zeros_like(V)
    for k in range(3):
        for j in range(3):
            N[:, j] += np.bincount(F[:, k], weights=c[:, j], minlength=len(V))
    nrm = np.linalg.norm(N, axis=1, keepdims=True)
    return np.divide(N, nrm, out=np.zeros_like(N), where=nrm > 0)


def _face_cross(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m, 3) ``(V1 - V0) x (V2 - V0)`` of every face (twice its area times its unit normal)."""
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def _face_normals(V: np.ndarray, F: np.ndarray, cross: np.ndarray | None = None) -> np.ndarray:
    c = _face_cross(V, F) if cross is None else cross
    nrm = np.linalg.norm(c, axis=1, keepdims=True)
    return np.divide(c, nrm, out=np.zeros_like(c), where=nrm > 0)


def ortho_pixels(camera: Camera, lo: np.ndarray, hi: np.ndarray, ext: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pixels of an orthographic ``camera`` whose ray passes within ``1e-4 * ext`` of the
    camera-frame box [lo, hi] in x and y: (flat indices (k,), row-major, of the rectangle they
    form; its pixel-centre x (nu,) and y (nv,)), with :meth:`Camera.pixel_xy`'s expressions.

    embree casts in float32 on the mesh scaled to ~100 units: 1e-4 of the extent is thousands of
    times its rounding, so no ray outside that margin can hit."""
    pad = 1e-4 * ext
    H, W, s = camera.height, camera.width, camera.pixel_size
    x = camera.center[0] + (np.arange(W, dtype=np.float64) - (W - 1) / 2) * s
    y = camera.center[1] - (np.arange(H, dtype=np.float64) - (H - 1) / 2) * s
    us = np.flatnonzero((x >= lo[0] - pad) & (x <= hi[0] + pad))
    vs = np.flatnonzero((y >= lo[1] - pad) & (y <= hi[1] + pad))
    return (vs[:, None] * W + us[None, :]).ravel(), x[us], y[vs]


def _unit(a: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return np.divide(a, n, out=np.zeros_like(a), where=n > 0)


# --------------------------------------------------------------------------- the Embree scene
ENGINES = ("auto", "direct", "embreex")
# the cache keys hash the Python modules a stage imports, not this C file: its digest stands here
# so that an edit of it changes this module too (tests/test_render.py checks that they agree)
EMBREE_CAST_SHA256 = "abcb951e3f45c419"
_state: dict = {}


def _embree_direct():
    """The compiled caller of Embree (``embree_cast.c``, linked against the Embree library that the
    embreex wheel bundles, built on first use by :mod:`stages.common.native`), or None (one warning)."""
    if "lib" in _state:
        return _state["lib"]
    import ctypes
    from pathlib import Path

    from stages.common import native

    lib = None
    try:
        import embreex

        libdir = Path(embreex.__file__).resolve().parent.parent / "embreex.libs"
        found = sorted(libdir.glob("libembree4*.so*"))
        if not found:
            raise OSError(f"no libembree4 beside embreex (looked in {libdir})")
        links = ("-L" + str(libdir), "-l:" + found[0].name, "-Wl,-rpath," + str(libdir))
        lib = native.load_library(Path(__file__).with_name("embree_cast.c"), "Embree cast kernel", libs=links)
    except (ImportError, OSError) as e:
        import warnings

        warnings.warn(f"compiled Embree cast kernel unavailable, using embreex: {e}", RuntimeWarning, stacklevel=2)
    if lib is not None:
        P, i64 = ctypes.c_void_p, ctypes.c_int64
        lib.es_new.argtypes = [i64, P, i64, P]
        lib.es_new.restype = P
        lib.es_free.argtypes = [P]
        lib.es_free.restype = None
        lib.es_cast.argtypes = [P, i64, P, P, P, P, P, P]
        lib.es_cast.restype = None
    _state["lib"] = lib
    return lib


# --------------------------------------------------------------------------- renderer
class Renderer:
    """Ray-cast renderer of one mesh; builds the embree BVH once, renders any camera.

    ``engine``: "auto" (default) calls Embree through a small compiled kernel
    (``embree_cast.c``: the mesh is copied into Embree in C; embreex copies it in a Python-level
    loop, ~0.25 s for 150k vertices) and falls back to embreex where that cannot be built;
    "direct" or "embreex" force one. Both build the same scene and cast the same rays (the
    tests check that the hits agree bit for bit).

    Parameters
    ----------
    V : (n, 3) float
        Vertices in the world frame (the frame ``camera.world_to_camera`` maps from).
    F : (m, 3) int
        Triangles; their winding defines the outward normals.
    colors : (n, 3) uint8 or None
        Optional vertex colours, interpolated at the front hit into ``Render.color``.

    Examples
    --------
    >>> r = Renderer(V, F)
    >>> out = r.render(Camera.look_from_front(512, 512, V.min(0), V.max(0)))
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, colors: np.ndarray | None = None, engine: str = "auto"):
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        self.V, self.F = check_mesh(V, F)
        if colors is not None:
            colors = np.asarray(colors)
            if colors.ndim != 2 or colors.shape[0] != len(self.V) or colors.shape[1] < 3:
                raise ValueError(f"colors must be ({len(self.V)}, 3) uint8, got {colors.shape} {colors.dtype}")
            colors = colors[:, :3].astype(np.float64)
        self.colors = colors
        self._cross_cache = None
        self._face_normals = None
        self._vertex_normals = None
        # embree works in float32: shift the mesh to its box corner and scale it to ~100 units,
        # as trimesh's RayMeshIntersector does, so that precision does not depend on the units
        lo, hi = bounds(self.V)
        self._origin = lo
        self._scale = 100.0 / max(float((hi - lo).max()), 1e-12)
        Vs = np.ascontiguousarray((self.V - self._origin) * self._scale, dtype=np.float32)
        Fs = np.ascontiguousarray(self.F, dtype=np.int32)
        lib = _embree_direct() if engine in ("auto", "direct") else None
        if engine == "direct" and lib is None:
            raise RuntimeError("engine='direct' asked for, but the Embree cast kernel could not be built")
        self._lib, self._handle, self._scene = lib, None, None
        if lib is not None:
            self._handle = lib.es_new(len(Vs), Vs.ctypes.data, len(Fs), Fs.ctypes.data)
            if not self._handle:
                raise MemoryError("Embree could not build the scene")
            self.engine = "direct"
        else:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            self._scene = rtcore_scene.EmbreeScene()
            TriangleMesh(scene=self._scene, vertices=Vs, indices=Fs)
            self.engine = "embreex"

    @property
    def _cross(self) -> np.ndarray:
        """(m, 3) edge cross products of the faces, computed on first use."""
        if self._cross_cache is None:
            self._cross_cache = _face_cross(self.V, self.F)
        return self._cross_cache

    @property
    def face_normals(self) -> np.ndarray:
        """(m, 3) unit face normals (zeros for degenerate faces), computed on first use."""
        if self._face_normals is None:
            self._face_normals = _face_normals(self.V, self.F, self._cross)
        return self._face_normals

    @property
    def vertex_normals(self) -> np.ndarray:
        """(n, 3) area-weighted unit vertex normals, computed on first use (smooth shading)."""
        if self._vertex_normals is None:
            self._vertex_normals = vertex_normals(self.V, self.F, self._cross)
        return self._vertex_normals

    def cast(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of world rays ``o + t d`` (k, 3) for pictures: (face (k,) int64, -1 for a
        miss; barycentric weights (k, 3) float64), embree's float32 cast without refinement."""
        face, _, w = self._cast(np.asarray(o, np.float64), np.asarray(d, np.float64), refine=False)
        return face, w

    def __del__(self):
        if getattr(self, "_handle", None):
            self._lib.es_free(self._handle)
            self._handle = None

    # ------------------------------------------------------------------ casting
    def _run(self, os_: np.ndarray, ds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Embree's first hits of (k, 3) float32 rays in the scaled frame: face (-1: miss), u, v, tfar."""
        if self._handle:
            k = len(os_)
            prim = np.empty(k, np.int32)
            u, v, tfar = (np.empty(k, np.float32) for _ in range(3))
            self._lib.es_cast(self._handle, k, os_.ctypes.data, ds.ctypes.data, prim.ctypes.data, u.ctypes.data,
                              v.ctypes.data, tfar.ctypes.data)
            return prim.astype(np.int64), u, v, tfar
        res = self._scene.run(os_, ds, output=1)
        face = np.asarray(res["primID"]).astype(np.int64)
        face[np.asarray(res["geomID"]) < 0] = -1
        return face, res["u"], res["v"], res["tfar"]

    def _cast(self, o: np.ndarray, d: np.ndarray, refine: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hits of world rays ``o + t d`` (d need not be unit); ``refine=False`` leaves t as
        embree gives it (float32 accuracy), for callers that need the hit triangle only.

        Returns
        -------
        face : (k,) int64, -1 for a miss
        t : (k,) float64, the world ray parameter of the hit
        w : (k, 3) float64 barycentric weights of the hit in its triangle
        """
        if len(o) == 0:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3))
        os_ = np.ascontiguousarray((o - self._origin) * self._scale, dtype=np.float32)
        ds = np.ascontiguousarray(d, dtype=np.float32)
        face, u, v, tfar = self._run(os_, ds)
        u = np.asarray(u, np.float64)
        v = np.asarray(v, np.float64)
        t = np.asarray(tfar, np.float64) / self._scale
        if not refine:
            return face, t, np.stack([1.0 - u - v, u, v], axis=1)
        # refine t in float64 on the plane of the hit triangle (embree's float32 t is ~1e-5 off)
        k = np.flatnonzero(face >= 0)
        n = self.face_normals[face[k]]
        den = np.einsum("ij,ij->i", n, d[k])
        ok = np.abs(den) > 1e-12 * np.linalg.norm(d[k], axis=1)
        t_plane = np.einsum("ij,ij->i", n, self.V[self.F[face[k], 0]] - o[k]) / np.where(ok, den, 1.0)
        t[k] = np.where(ok, t_plane, t[k])
        return face, t, np.stack([1.0 - u - v, u, v], axis=1)

    def _rays(self, camera: Camera) -> dict[str, np.ndarray]:
        """Forward and reversed rays of the pixels that can see the mesh, in both frames.

        Returns ``pix``, the flat indices of those pixels (orthographic: the ones whose ray
        passes within a margin of the box of the mesh's projection; every other ray misses;
        perspective: all), their camera-frame origins ``oc_f``, ``oc_b`` and direction ``dc``
        (forward rays run along ``dc``, reversed ones along ``-dc``) and their world images
        ``ow_f``, ``ow_b``, ``dw = A^-1 dc`` (not normalised), so that a world point
        ``ow + t dw`` is the camera point ``oc + t dc`` for the same t, for any affine
        ``world_to_camera`` (A, b). Every quantity is computed per ray, so a ray gets the same
        numbers whichever others are cast with it.
        """
        T = camera.T
        A, b = T[:3, :3], T[:3, 3]
        Ainv = np.linalg.inv(A)
        Vc = _mul(self.V, A) + b  # mesh in the camera frame
        lo, hi = bounds(Vc)
        ext = float(np.linalg.norm(hi - lo)) + 1e-9
        if camera.projection == "orthographic":
            # the pixels within a margin of the mesh's projection (ortho_pixels) form a rectangle
            # (x grows with u, y falls with v); their rays are those of Camera.rays(), the same
            # numbers (pixel_xy's expressions, one pixel at a time)
            pix, xs, ys = ortho_pixels(camera, lo, hi, ext)
            o = np.stack([np.tile(xs, len(ys)), np.repeat(ys, len(xs)), np.full(len(pix), 1e3)], axis=1)
            d = np.broadcast_to(np.array([0.0, 0.0, -1.0]), (len(pix), 3))
            oc_f = o.copy()
            oc_f[:, 2] = hi[2] + 0.01 * ext
            oc_b = o.copy()
            oc_b[:, 2] = lo[2] - 0.01 * ext
            ow_f = _mul(oc_f - b, Ainv)
            ow_b = ow_f + (oc_b[0, 2] - oc_f[0, 2]) * Ainv[:, 2][None, :] if len(pix) else ow_f.copy()
            dw = np.broadcast_to(_mul(d[:1], Ainv), d.shape)   # the same direction for every ray
        else:
            o, d = camera.rays()
            pix = np.arange(len(o))
            far = float(np.linalg.norm(Vc, axis=1).max()) + 0.01 * ext
            oc_f = o
            oc_b = o + far * d
            ow_f = np.broadcast_to(_mul(oc_f[:1] - b, Ainv), o.shape)
            ow_b = _mul(oc_b - b, Ainv)
            dw = _mul(d, Ainv)
        return dict(pix=pix, oc_f=oc_f, oc_b=oc_b, dc=d, ow_f=ow_f, ow_b=ow_b, dw=dw, Ainv=Ainv)

    def _hits(self, camera: Camera, need_t: bool = True) -> tuple[dict[str, np.ndarray], dict[str, tuple], np.ndarray]:
        """Rays, both casts of the pixels hit from both sides, and those pixels' flat indices.

        The forward cast runs over the rays of :meth:`_rays`, the reversed cast only over the
        rays the forward one hit (a pixel is in the mask when both hit). Returns
        ``(rays, {"front": (face, t, w), "back": (face, t, w)}, idx)``, the casts restricted to
        the rays of the mask (``rays`` restricted to them too) and ``idx`` their flat pixel indices.
        ``need_t=False``: the ray parameters are left unrefined (embree's float32; for normals only).
        """
        R = self._rays(camera)
        dw = R["dw"]
        f_face, f_t, f_w = self._cast(R["ow_f"], dw, need_t)
        j = np.flatnonzero(f_face >= 0)
        b_face, b_t, b_w = self._cast(np.ascontiguousarray(R["ow_b"][j]), -dw[j], need_t)
        k = np.flatnonzero(b_face >= 0)
        sel = j[k]
        casts = {"front": (f_face[sel], f_t[sel], f_w[sel]), "back": (b_face[k], b_t[k], b_w[k])}
        rays = {key: (val[sel] if key in ("oc_f", "oc_b", "dc") else val) for key, val in R.items()}
        return rays, casts, R["pix"][sel]

    def _normals(self, face: np.ndarray, w: np.ndarray, Ainv: np.ndarray, smooth: bool) -> np.ndarray:
        """(k, 3) camera-frame unit normals at hits (face, barycentric w)."""
        if smooth:
            nw = np.einsum("ij,ijk->ik", w, self.vertex_normals[self.F[face]])
        else:
            nw = self.face_normals[face]
        return _unit(_mul(nw, Ainv.T))  # normals transform with the inverse transpose: n_c = A^-T n_w

    def render(self, camera: Camera, smooth: bool = True) -> Render:
        """Render front and back maps through ``camera``.

        Parameters
        ----------
        camera : Camera
            Orthographic or perspective; any resolution.
        smooth : bool
            Interpolated area-weighted vertex normals (default) or face normals.

        Returns
        -------
        Render
        """
        H, W = camera.height, camera.width
        R, casts, idx = self._hits(camera)
        Ainv = R["Ainv"]
        hit = np.zeros(H * W, bool)
        hit[idx] = True
        out = {}
        for side, sgn in (("front", 1.0), ("back", -1.0)):
            face, t, w = casts[side]
            nc = self._normals(face, w, Ainv, smooth)
            zc = R["oc_" + side[0]][:, 2] + sgn * t * R["dc"][:, 2]
            depth = zc if camera.projection == "orthographic" else -zc
            nmap = np.zeros((H * W, 3), np.float32)
            nmap[idx] = nc
            dmap = np.full(H * W, np.nan, np.float32)
            dmap[idx] = depth
            fmap = np.full(H * W, -1, np.int64)
            fmap[idx] = face
            out[side] = (nmap.reshape(H, W, 3), dmap.reshape(H, W), fmap.reshape(H, W))
            if side == "front" and self.colors is not None:
                col = np.zeros((H * W, 3), np.uint8)
                c = np.einsum("ij,ijk->ik", np.clip(w, 0, 1), self.colors[self.F[face]])
                col[idx] = np.clip(c + 0.5, 0, 255).astype(np.uint8)
                out["color"] = col.reshape(H, W, 3)
        return Render(mask=hit.reshape(H, W), normal_front=out["front"][0], normal_back=out["back"][0],
                      depth_front=out["front"][1], depth_back=out["back"][1],
                      face_front=out["front"][2], face_back=out["back"][2], color=out.get("color"))

    def front_hits(self, camera: Camera, smooth: bool = True) -> Hits:
        """The front hits of the pixels of the mask (see :class:`Hits`), without the maps of :meth:`render`."""
        R, casts, idx = self._hits(camera, need_t=False)
        face, _, w = casts["front"]
        return Hits(pixels=idx, face=face, bary=w, normal=self._normals(face, w, R["Ainv"], smooth))

    def first_hits(self, camera: Camera, smooth: bool = False) -> Hits:
        """:meth:`front_hits` with flat or smooth normals from the forward cast alone (the reversed
        ray of a pixel hits whenever the forward one does, so the pixels are the same) and
        embree's float32 ray parameter left unrefined: for pictures, about half the casting."""
        R = self._rays(camera)
        face, _, w = self._cast(R["ow_f"], R["dw"], refine=False)
        k = np.flatnonzero(face >= 0)
        return Hits(pixels=R["pix"][k], face=face[k], bary=w[k], normal=self._normals(face[k], w[k], R["Ainv"], smooth))

    def normal_image(self, camera: Camera, smooth: bool = True) -> np.ndarray:
        """The evaluation normal image (DESIGN §4) through ``camera``: (H, W, 3) float32,
        ``(n + 1) / 2`` inside the mask, 0 outside; the ``normal_front`` and ``mask`` of
        :meth:`render`, the same numbers, without its other maps."""
        H, W = camera.height, camera.width
        h = self.front_hits(camera, smooth)
        img = np.zeros((H * W, 3), np.float32)
        img[h.pixels] = (h.normal.astype(np.float32) + 1.0) * 0.5
        return img.reshape(H, W, 3)


def render(V: np.ndarray, F: np.ndarray, camera: Camera, smooth: bool = True,
           colors: np.ndarray | None = None) -> Render:
    """One-call form of :class:`Renderer` (builds the BVH, renders once)."""
    return Renderer(V, F, colors).render(camera, smooth=smooth)


def render_reference(V: np.ndarray, F: np.ndarray, camera: Camera) -> Render:
    """Slow, obviously-correct reference: every hit along every ray (``intersects_location`` with
    ``multiple_hits``), nearest = front, farthest = back; face normals. For tests and benchmarks."""
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    V, F = check_mesh(V, F)
    H, W = camera.height, camera.width
    o, d = camera.rays()
    T = camera.T
    A, t = T[:3, :3], T[:3, 3]
    Ainv = np.linalg.inv(A)
    ow, dw = _mul(o - t, Ainv), _unit(_mul(d, Ainv))
    mesh = trimesh.Trimesh(V, F, process=False, validate=False)
    loc, ray, tri = RayMeshIntersector(mesh).intersects_location(ow, dw, multiple_hits=True)
    s = np.einsum("ij,ij->i", loc - ow[ray], dw[ray])  # distance along the ray
    fn = _face_normals(V, F)
    mask = np.zeros(H * W, bool)
    mask[ray] = True
    res = {}
    for side, pick in (("front", np.argmin), ("back", np.argmax)):
        nmap = np.zeros((H * W, 3), np.float32)
        dmap = np.full(H * W, np.nan, np.float32)
        fmap = np.full(H * W, -1, np.int64)
        order = np.lexsort((s if pick is np.argmin else -s, ray))
        r_sorted = ray[order]
        first = order[np.r_[True, r_sorted[1:] != r_sorted[:-1]]]
        Pc = _mul(loc[first], A) + t
        dmap[ray[first]] = Pc[:, 2] if camera.projection == "orthographic" else -Pc[:, 2]
        fmap[ray[first]] = tri[first]
        nmap[ray[first]] = _unit(_mul(fn[tri[first]], Ainv.T))
        res[side] = (nmap.reshape(H, W, 3), dmap.reshape(H, W), fmap.reshape(H, W))
    return Render(mask=mask.reshape(H, W), normal_front=res["front"][0], normal_back=res["back"][0],
                  depth_front=res["front"][1], depth_back=res["back"][1],
                  face_front=res["front"][2], face_back=res["back"][2])


# --------------------------------------------------------------------------- images
def shade(render: Render, light: tuple[float, float, float] = (0.3, 0.4, 1.0), albedo: float = 0.7,
          colors: np.ndarray | None = None, ambient: float = 0.15) -> np.ndarray:
    """Lambertian shading of the front surface under one fixed directional light.

    ``I = c * (ambient + (1 - ambient) * max(0, n . l))`` per pixel, with ``c`` the albedo
    colour: ``colors`` if given, else ``render.color`` (vertex colours) when present, else the
    grey ``albedo``. Background black.

    Parameters
    ----------
    render : Render
    light : (3,) float
        Direction towards the light in the camera frame (normalised here).
    albedo : float in [0, 1]
        Grey albedo used when there are no colours.
    colors : (H, W, 3) uint8 or None
        Per-pixel albedo colours.
    ambient : float in [0, 1]

    Returns
    -------
    (H, W, 3) uint8
    """
    n = render.normal_front
    H, W = render.mask.shape
    l = np.asarray(light, np.float64)
    if l.shape != (3,) or not np.linalg.norm(l) > 0:
        raise ValueError(f"light must be a non-zero (3,) vector, got {l!r}")
    l = l / np.linalg.norm(l)
    lam = np.clip(n[..., 0] * l[0] + n[..., 1] * l[1] + n[..., 2] * l[2], 0.0, None)
    I = ambient + (1.0 - ambient) * lam
    if colors is None:
        colors = render.color
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (H, W, 3):
            raise ValueError(f"colors must be ({H}, {W}, 3) uint8, got {colors.shape} {colors.dtype}")
        c = colors.astype(np.float64) / 255.0
    else:
        c = np.full((H, W, 3), float(albedo))
    img = np.clip(c * I[..., None] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    img[~render.mask] = 0
    return img


def normal_image(V: np.ndarray, F: np.ndarray, camera: Camera, smooth: bool = True) -> np.ndarray:
    """The evaluation normal image of DESIGN §4: front normals mapped to [0, 1], background 0.

    Returns
    -------
    (H, W, 3) float32, ``(n + 1) / 2`` inside the mask, 0 outside.
    """
    return Renderer(V, F).normal_image(camera, smooth=smooth)
