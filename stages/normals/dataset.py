"""Training samples of the normal network, rendered on the fly from scan + body-prior meshes.

A *person* is a ground-truth scan (clothed, watertight, metres, anny frame: +Z up, facing -Y)
with its body prior (the naked body-model fit). One training sample is one random view::

    scan  --Renderer-->  normal_front, normal_back, mask   (targets)
      |                  shade(light, albedo)  -> RGB image (input)
    body  --Renderer-->  normal_front, normal_back          (input: the prior of eq. 1)
            same camera: Camera.look_from_front(S, S, scan bounds, yaw)

Augmentation (per sample, drawn from a generator seeded by ``(seed, step)``, so a resumed run
sees exactly the batches it would have seen): rotation about the vertical axis (``yaw``), scale
and shift of the framing, light direction, grey albedo or a jitter of the scan's vertex colours,
and, for a person with a *fitted* body (the ``body`` stage's fit to a render of the scan, the
prior a photo gets), that body instead of the true one as the prior input with probability
``fitted_mix``: the network then learns to read the clothed shape from the image where the
prior is off, as it is for every photo (the targets stay the scan's normals).

Arrays of one sample (float32, (C, H, W) channel-first like torch; see :func:`render_sample`):
``input`` (9, S, S) = RGB in [-1, 1] with background 0, body front normals, body back normals;
``target_front``, ``target_back`` (3, S, S) camera-frame unit normals (zeros outside);
``mask`` (1, S, S) in {0, 1}.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import InputError


@dataclass(frozen=True)
class Person:
    """A scan with its body prior (paths to mesh files)."""

    name: str
    scan: str
    body: str
    up: str = "z"          # the frame of the meshes (``dataset.json`` of a ``meshes:`` folder)
    front: str = "-y"
    scale: float = 1.0     # multiplies coordinates into metres
    fitted: str = ""       # a body fitted to a render of the scan (same frame as ``body``), or ""


@dataclass(frozen=True)
class Augment:
    """Ranges of the training augmentation (all uniform).

    yaw_deg : rotation about the vertical axis in [-yaw_deg, yaw_deg] degrees.
    scale : framing scale factor range (>1 = person smaller in the frame).
    shift : image-centre shift, as a fraction of the frame size, in [-shift, shift].
    light_spread : the light direction is (x, y, 1) normalised, x, y in [-spread, spread].
    albedo : grey albedo range (used when the scan has no vertex colours).
    fitted_mix : probability that a person with a fitted body gets it as the prior input of a view
        (drawn from a stream of its own, so the views themselves do not change with it).
    """

    yaw_deg: float = 180.0
    scale: tuple[float, float] = (0.9, 1.15)
    shift: float = 0.04
    light_spread: float = 1.0
    albedo: tuple[float, float] = (0.45, 0.9)
    fitted_mix: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.fitted_mix <= 1.0:
            raise ValueError(f"fitted_mix must be in [0, 1], got {self.fitted_mix}")

    @classmethod
    def none(cls) -> "Augment":
        return cls(yaw_deg=0.0, scale=(1.0, 1.0), shift=0.0, light_spread=0.0, albedo=(0.7, 0.7))


DEFAULT_LIGHT = (0.3, 0.4, 1.0)


# --------------------------------------------------------------------------- people
def people_in_folder(folder: str | Path) -> list[Person]:
    """``<name>.ply`` + ``<name>_body.ply`` pairs in a folder (the ``meshes:`` layout), sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "expected a folder of <name>.ply scans with <name>_body.ply body priors")
    out = []
    for p in sorted(folder.glob("*.ply")):
        if p.stem.endswith("_body"):
            continue
        b = p.with_name(p.stem + "_body.ply")
        if b.is_file():
            out.append(Person(p.stem, str(p), str(b)))
    if not out:
        raise InputError(folder, "no <name>.ply with a matching <name>_body.ply found")
    return out


def people_from_spec(spec: str) -> list[Person]:
    """People of a dataset spec: a folder path, or any adapter spec (``synthetic``, ``meshes:PATH``).

    Adapters are read through ``data.adapters.open_dataset(spec).samples()``; samples that share
    a scan (several views of one person) give one person. Samples without ``scan`` and ``body``
    files are skipped.
    """
    if Path(spec).is_dir():
        return people_in_folder(spec)
    from data.adapters import open_dataset

    seen: dict[str, Person] = {}
    for s in open_dataset(spec).samples():
        scan, body = s.files.get("scan"), s.files.get("body")
        if scan and body and scan not in seen:
            ex = dict(s.extra)
            seen[scan] = Person(Path(scan).stem, str(scan), str(body), up=str(ex.get("up", "z")),
                                front=str(ex.get("front", "-y")), scale=float(ex.get("scale", 1.0)))
    if not seen:
        raise InputError(spec, "dataset has no samples with both a 'scan' and a 'body' mesh")
    return sorted(seen.values(), key=lambda p: p.name)


def attach_fitted(people: list[Person], folder: str | Path) -> tuple[list[Person], int]:
    """Give each person whose fitted body ``folder/<name>_body.ply`` exists that body.

    Returns the new list and how many people got one. The folder is what
    ``stages.normals.train fits`` writes (the ``body`` stage run on the scans' renders).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "expected a folder of fitted bodies <name>_body.ply (stages.normals.train fits)")
    out = [dataclasses.replace(p, fitted=str(folder / f"{p.name}_body.ply"))
           if (folder / f"{p.name}_body.ply").is_file() else p for p in people]
    return out, sum(1 for p in out if p.fitted)


def split_people(people: list[Person], n_val: int) -> tuple[list[Person], list[Person]]:
    """Hold out the last ``n_val`` people (by name) for validation: (train, val)."""
    if n_val < 0 or n_val >= len(people):
        raise ValueError(f"n_val must be in [0, {len(people) - 1}] for {len(people)} people, got {n_val}")
    people = sorted(people, key=lambda p: p.name)
    return people[:len(people) - n_val], people[len(people) - n_val:]


# --------------------------------------------------------------------------- rendering
def _load(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(V, F, colours or None); PLY through the project's reader (keeps colours), else trimesh."""
    from pipeline.io import load_mesh, read_ply

    if path.lower().endswith(".ply"):
        try:
            m = read_ply(path)
            if len(m.F) and len(m.V) and m.F.max() < len(m.V):
                return m.V, m.F, m.colors
        except InputError:
            pass
    m = load_mesh(path)
    return m.V, m.F, None


class MeshPair:
    """The renderers (BVHs built once) of one person's scan and body."""

    def __init__(self, scan: tuple, body: tuple, up: str = "z", front: str = "-y", scale: float = 1.0,
                 fitted: tuple | None = None):
        from stages.common.render import Renderer

        Vs, Fs, Cs = scan
        Vb, Fb, _ = body
        Vs, Vb = np.asarray(Vs, np.float64) * scale, np.asarray(Vb, np.float64) * scale
        self.scan = Renderer(Vs, Fs, Cs)
        self.body = Renderer(Vb, Fb)
        self.fitted = None if fitted is None else Renderer(np.asarray(fitted[0], np.float64) * scale, fitted[1])
        self.bmin, self.bmax = Vs.min(0), Vs.max(0)
        self.up, self.front = up, front
        self.has_colors = Cs is not None

    @classmethod
    def from_person(cls, p: Person) -> "MeshPair":
        return cls(_load(p.scan), _load(p.body), p.up, p.front, p.scale,
                   fitted=_load(p.fitted) if p.fitted else None)


def view_camera(pair: MeshPair, size: int, yaw_deg: float = 0.0, scale: float = 1.0,
                shift: tuple[float, float] = (0.0, 0.0)) -> Camera:
    """The orthographic training camera: ``look_from_front`` on the scan's box, then scaled/shifted."""
    cam = Camera.look_from_front(size, size, pair.bmin, pair.bmax, yaw_deg=yaw_deg, up=pair.up, front=pair.front)
    ext = cam.pixel_size * size
    return dataclasses.replace(cam, pixel_size=cam.pixel_size * scale,
                               center=(shift[0] * ext, shift[1] * ext))


def render_sample(pair: MeshPair, camera: Camera, light=DEFAULT_LIGHT, albedo: float = 0.7,
                  color_gain: float | None = None, fitted: bool = False) -> dict[str, np.ndarray]:
    """One training sample (module docstring) through ``camera``; also ``image`` (S, S, 3) uint8.
    ``fitted``: the prior input is the pair's fitted body (it must have one), not the true body."""
    from stages.common.render import shade

    if fitted and pair.fitted is None:
        raise ValueError("render_sample(fitted=True) needs a MeshPair with a fitted body")
    rs = pair.scan.render(camera)
    rb = (pair.fitted if fitted else pair.body).render(camera)
    colors = None
    if rs.color is not None and color_gain is not None:
        colors = np.clip(rs.color.astype(np.float32) * color_gain, 0, 255).astype(np.uint8)
    image = shade(rs, light=light, albedo=albedo, colors=colors)
    return dict(sample_arrays(image, rs.mask, rb.normal_front, rb.normal_back),
                target_front=np.ascontiguousarray(rs.normal_front.transpose(2, 0, 1), np.float32),
                target_back=np.ascontiguousarray(rs.normal_back.transpose(2, 0, 1), np.float32),
                image=image)


def sample_arrays(image: np.ndarray, mask: np.ndarray, body_front: np.ndarray,
                  body_back: np.ndarray) -> dict[str, np.ndarray]:
    """The network input of eq. (1) from an image, its mask and the body prior's normal renders.

    Parameters
    ----------
    image : (H, W, 3) uint8
    mask : (H, W) bool
    body_front, body_back : (H, W, 3) float32 (zeros off the body)

    Returns
    -------
    ``input`` (9, H, W) float32 and ``mask`` (1, H, W) float32.
    """
    m = mask.astype(np.float32)
    rgb = (image.astype(np.float32) / 127.5 - 1.0) * m[..., None]
    x = np.concatenate([rgb, body_front.astype(np.float32), body_back.astype(np.float32)], axis=2)
    return {"input": np.ascontiguousarray(x.transpose(2, 0, 1)), "mask": m[None]}


class NormalDataset:
    """Random augmented views of a list of people, rendered on the fly at ``size`` x ``size``.

    Parameters
    ----------
    people : list[Person] (loaded lazily) or list[MeshPair] (already loaded)
    size : int
        Square render size (a multiple of the network's ``2 ** n_down``).
    augment : Augment
    max_loaded : int
        People whose renderers are kept loaded (least recently used dropped first). Each holds two
        or three Embree scenes; keeping all 432 training people with their fitted bodies (1296
        scenes in one render worker) made Embree fail to build a scene after ~250 steps.
    """

    def __init__(self, people: list, size: int, augment: Augment = Augment(), max_loaded: int = 160):
        from collections import OrderedDict

        if not people:
            raise ValueError("NormalDataset needs at least one person")
        if max_loaded < 1:
            raise ValueError(f"max_loaded must be >= 1, got {max_loaded}")
        self.people = list(people)
        self.size = int(size)
        self.augment = augment
        self.max_loaded = int(max_loaded)
        self._pairs: "OrderedDict[int, MeshPair]" = OrderedDict()

    def __len__(self) -> int:
        return len(self.people)

    def pair(self, i: int) -> MeshPair:
        p = self.people[i]
        if isinstance(p, MeshPair):
            return p
        if i in self._pairs:
            self._pairs.move_to_end(i)
        else:
            while len(self._pairs) >= self.max_loaded:
                self._pairs.popitem(last=False)
            self._pairs[i] = MeshPair.from_person(p)
        return self._pairs[i]

    def random_sample(self, i: int, rng: np.random.Generator,
                      prior_rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        """An augmented view of person ``i`` (draws from ``rng`` in a fixed order; the choice of
        the fitted body from ``prior_rng``, a stream of its own, so the views stay as they were)."""
        a = self.augment
        yaw = rng.uniform(-a.yaw_deg, a.yaw_deg)
        scale = rng.uniform(*a.scale)
        shift = tuple(rng.uniform(-a.shift, a.shift, 2))
        lxy = rng.uniform(-a.light_spread, a.light_spread, 2)
        albedo = rng.uniform(*a.albedo)
        gain = rng.uniform(0.7, 1.2)
        pair = self.pair(i)
        fitted = (pair.fitted is not None and a.fitted_mix > 0 and prior_rng is not None
                  and prior_rng.uniform() < a.fitted_mix)
        cam = view_camera(pair, self.size, yaw, scale, shift)
        return render_sample(pair, cam, light=(lxy[0], lxy[1], 1.0), albedo=albedo,
                             color_gain=gain if pair.has_colors else None, fitted=fitted)

    def batch(self, step: int, batch_size: int, seed: int) -> dict[str, np.ndarray]:
        """The batch of training step ``step``: a function of (seed, step) only.

        Returns a dict of stacked arrays (B, C, S, S) float32 (``input``, ``target_front``,
        ``target_back``, ``mask``) and ``image`` (B, S, S, 3) uint8.
        """
        rng = np.random.default_rng([int(seed), int(step)])
        prior_rng = np.random.default_rng([int(seed), int(step), 1])
        idx = rng.integers(0, len(self.people), batch_size)
        samples = [self.random_sample(int(i), rng, prior_rng) for i in idx]
        return {k: np.stack([s[k] for s in samples]) for k in samples[0]}

    def fixed_views(self, yaws: tuple[float, ...] = (0.0,), light=DEFAULT_LIGHT,
                    fitted: bool = False) -> list[dict[str, np.ndarray]]:
        """Unaugmented views (evaluation): every person at every yaw, default light, albedo 0.7;
        ``fitted``: with each person's fitted body as the prior (every person must have one)."""
        out = []
        for i in range(len(self.people)):
            pair = self.pair(i)
            for yaw in yaws:
                s = render_sample(pair, view_camera(pair, self.size, yaw), light=light, albedo=0.7,
                                  color_gain=1.0 if pair.has_colors else None, fitted=fitted)
                s["yaw"] = np.float32(yaw)
                s["person"] = i
                out.append(s)
        return out
