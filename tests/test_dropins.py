"""ICON's and ECON's files drop into an ``images:`` sample (issue 16 item 1).

The test writes the files itself, in exactly their formats, from a bundled person:

- normal PNGs as ICON saves them: RGBA uint8, RGB = round((n + 1) / 2 * 255), alpha = coverage,
  interior normals not renormalised (ICON's interpolated vertex normals are ~3 % short) and an
  anti-aliased rim made by rendering at 4x and averaging 4 x 4 blocks over a black (or grey)
  background;
- the SMPL fit as ECON (``NAME_smpl_00.obj``) and ICON (``NAME_smpl.obj``, also in the mirrored
  frame of earlier ICON versions) save it: the render frame of their crop, built here from their
  documented camera (PyTorch3D orthographic camera at (0, 0, 100), NDC = (x, y)) by projecting
  known points to known pixels, not from the code under test.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from data.adapters import ROOT, open_dataset
from pipeline.camera import Camera
from pipeline.errors import InputError
from pipeline.io import read_exr_channel, read_json, read_mask, read_ply, write_mask, write_png
from pipeline.stage import Inputs, load_stages
from stages.common.render import Renderer, shade
from stages.prepare import icon_body
from stages.prepare.stage import PrepareParams, load_scan
from stages.prepare.stage import run as run_prepare

S = 96          # their crop is 512 x 512; any square size has the same normalised frame
SS = 4          # supersampling of the anti-aliased rim
PERSON = ROOT / "data" / "synthetic" / "meshes" / "p01_dress"


# --------------------------------------------------------------------------- their frame, independently
def icon_pixel(P: np.ndarray, size: int) -> np.ndarray:
    """(n, 2) (row v, column u) of render-frame points, from their camera as documented.

    look_at_view_transform(eye=(0, 0, 100), at=0, up=+y) gives view = (-x, y, 100 - z);
    FoVOrthographicCameras(min/max +-100, scale_xyz 100) gives NDC = view (x, y); PyTorch3D's
    NDC +x points left and +y up, pixel centres at 1 - (2i + 1) / size from the left / top edge.
    """
    ndc_x, ndc_y = -P[:, 0], P[:, 1]  # view (-x, y), NDC = view
    u = ((1.0 - ndc_x) * size - 1.0) / 2.0  # +x_ndc is left: column 0 has ndc_x = 1 - 1 / size
    v = ((1.0 - ndc_y) * size - 1.0) / 2.0
    return np.stack([v, u], axis=1)


def world_to_render(V: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The bundled person (metres, +z up, facing -y) placed in their crop frame as their
    pre-processing does: up = +y, facing the camera (+z), 90 % of the crop's height, centred."""
    k = 1.8 / (hi[2] - lo[2])
    c = (lo + hi) / 2
    X = V - c
    return np.stack([X[:, 0], X[:, 2], -X[:, 1]], axis=1) * k


def render_camera(size: int, lo: np.ndarray, hi: np.ndarray) -> Camera:
    """A project Camera for the world person whose pixels are the ones :func:`icon_pixel` gives."""
    k = 1.8 / (hi[2] - lo[2])
    c = (lo + hi) / 2
    T = np.zeros((4, 4))
    T[0, 0], T[1, 2], T[2, 1] = k, k, -k
    T[:3, 3] = -T[:3, :3] @ c
    T[3, 3] = 1.0
    cam = Camera(width=size, height=size, pixel_size=2.0 / size, world_to_camera=tuple(map(tuple, T.tolist())))
    # check against their projection: known points to known pixels
    P = np.array([[0.0, 0.0, 0.0], [0.5, -0.25, 0.3], [-0.9, 0.8, -0.2]])
    x, y = cam.pixel_xy()
    for (v, u), p in zip(icon_pixel(P, size), P):
        vi, ui = int(round(v)), int(round(u))
        assert np.isclose(x[vi, ui] + (u - ui) * 2.0 / size, p[0])
        assert np.isclose(y[vi, ui] - (v - vi) * 2.0 / size, p[1])
    assert np.allclose(world_to_render(P, lo, hi), cam.to_camera(P))
    return cam


def write_obj(path: Path, V: np.ndarray, F: np.ndarray) -> None:
    """An OBJ as trimesh exports their meshes: 'v x y z' lines then 1-based 'f a b c'."""
    lines = [f"v {x:.8f} {y:.8f} {z:.8f}" for x, y, z in V] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


BACKGROUNDS = {"black": 0.0, "grey": 0.5}


def icon_png(n4: np.ndarray, m4: np.ndarray, bg: str, shrink: float = 0.97, outside: str | None = None) -> np.ndarray:
    """ICON's normal PNG from a 4x render: encode, blend with the background ``bg``, average
    blocks; ``outside`` (default ``bg``) is what the file stores where alpha is 0."""
    enc = np.where(m4[..., None], (shrink * n4 + 1.0) / 2.0, BACKGROUNDS[bg])
    block = lambda a: a.reshape(S, SS, S, SS, *a.shape[2:]).mean(axis=(1, 3))  # noqa: E731
    rgb, cov = block(enc), block(m4.astype(float))
    rgb[cov == 0] = BACKGROUNDS[outside or bg]
    return np.dstack([np.round(rgb * 255), np.round(cov * 255)]).clip(0, 255).astype(np.uint8)


def area_normals(r4) -> np.ndarray:
    """The mean normal of the covered part of each pixel (unit; 0 where nothing is covered)."""
    n = np.where(r4.mask[..., None], r4.normal_front, 0.0).reshape(S, SS, S, SS, 3).sum(axis=(1, 3))
    return n / np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-12)


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@pytest.fixture(scope="module")
def person():
    """The scan and body of a bundled person, their renders at 1x and 4x, and the body in their frame."""
    V, F, colors = load_scan(f"{PERSON}.ply")
    Vb, Fb, _ = load_scan(f"{PERSON}_body.ply")
    lo, hi = V.min(0), V.max(0)
    scan = Renderer(V, F, colors)
    r1 = scan.render(render_camera(S, lo, hi))
    r4 = scan.render(render_camera(S * SS, lo, hi))
    body_sil = Renderer(Vb, Fb).render(render_camera(S, lo, hi)).mask
    return {"r1": r1, "r4": r4, "image": shade(r1), "Vr": world_to_render(Vb, lo, hi), "Fb": Fb,
            "body_sil": body_sil}


def _folder(tmp: Path, person, *, normals: str | None = "black", body: str | None = None,
            image_name: str = "me", alpha: bool = False) -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    img = person["image"]
    write_png(tmp / f"{image_name}.png", np.dstack([img, person["r1"].mask * np.uint8(255)]) if alpha else img)
    if normals:
        r4 = person["r4"]
        write_png(tmp / "me_normal_front.png", icon_png(r4.normal_front, r4.mask, normals))
        write_png(tmp / "me_normal_back.png", icon_png(r4.normal_back, r4.mask, normals))
    if body == "econ":
        write_obj(tmp / "me_smpl_00.obj", person["Vr"], person["Fb"])
    elif body == "icon":
        write_obj(tmp / "me_smpl.obj", person["Vr"], person["Fb"])
    elif body == "icon_first":  # (x, -y, z) of the render frame, faces as they were: a mirror image
        write_obj(tmp / "me_smpl.obj", person["Vr"] * [1.0, -1.0, 1.0], person["Fb"])
    elif body == "icon_first_as_body":  # the same file renamed to the project's NAME_body
        write_obj(tmp / "me_body.obj", person["Vr"] * [1.0, -1.0, 1.0], person["Fb"])
    return tmp


def _prepare(folder: Path) -> Path:
    (s,) = open_dataset(f"images:{folder}").samples()
    out = folder / "prep"
    out.mkdir()
    run_prepare(Inputs(s, {}), PrepareParams(), out)
    return out


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


# --------------------------------------------------------------------------- 1. normal PNGs as they are
@pytest.mark.parametrize("bg", ["black", "grey"])
def test_icon_normal_pngs_of_a_person_drop_in(tmp_path, person, bg):
    folder = _folder(tmp_path, person, normals=bg)
    png = read_png_rgba(folder / "me_normal_front.png")
    n = png[..., :3] / 255.0 * 2 - 1
    length = np.linalg.norm(n, axis=2)[png[..., 3] > 0]
    assert length.min() < 0.5 and (np.abs(length - 1) > 0.01).mean() > 0.3  # as bad as ICON's files
    if bg == "black":
        assert length.max() > 1.5
    prep = _prepare(folder)
    mask = read_mask(prep / "mask.png")
    assert np.array_equal(mask, png[..., 3] >= 127.5)  # item 3: the mask is the maps' alpha, where >= 1/2
    rec = read_json(prep / "sample.json")
    assert rec["mask"] == "normal_alpha"
    partial = mask & (png[..., 3] < 255)
    front = rec["normal_maps"]["normal_front"]
    assert front["unblended"] > 0.7 * partial.sum() > 0 and front["renormalised"] > 0
    depth = distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1]
    r1 = person["r1"]
    both = mask & r1.mask
    for side in ("front", "back"):
        got = read_exr_channel(prep / f"normal_{side}_in.exr", "RGB")
        assert np.allclose(np.linalg.norm(got[mask], axis=1), 1, atol=1e-5) and not got[~mask].any()
        err = _angle(got, getattr(r1, f"normal_{side}"))
        assert np.median(err[both & (depth > 3)]) < 2.0, side
        # the rim: the blend with the background undone (the normal at the pixel centre is a
        # little off the mean of the covered part, hence not 0; filled or kept it is ~24 degrees)
        assert np.median(err[both & partial]) < 8.0, (side, np.median(err[both & partial]))


def read_png_rgba(path: Path) -> np.ndarray:
    from pipeline.io import read_png
    img = read_png(path)
    assert img.dtype == np.uint8 and img.shape[2] == 4
    return img.astype(np.float64)


@pytest.mark.parametrize("bg, outside, expect", [("black", None, "unblended"), ("grey", None, "unblended"),
                                                  ("grey", "black", "filled")])
def test_rim_blends_are_undone_or_filled(person, bg, outside, expect):
    """Rim pixels against the mean normal of their covered part: unblended when the file's
    background is the one blended with, filled from inside when it is not (a file that
    stores black where alpha is 0 but blended with grey), never kept as a blend with black."""
    from stages.prepare.checks import clean_normal_map

    r4 = person["r4"]
    png = icon_png(r4.normal_front, r4.mask, bg, shrink=1.0, outside=outside).astype(np.float64)
    n, a = png[..., :3] / 255 * 2 - 1, png[..., 3] / 255
    mask, partial = a > 0, (a > 0) & (a < 1)
    ref = area_normals(r4)
    cm = clean_normal_map(n, mask, mask, "png", coverage=a)
    err = np.median(_angle(cm.normals, ref)[partial])
    if expect == "unblended":
        assert cm.unblended > 0.7 * partial.sum() and err < 1.0, (cm.unblended, partial.sum(), err)
    else:
        assert cm.unblended == 0 and cm.filled >= partial.sum()
        assert err < 25.0, err
    if bg == "black":  # without the coverage the blend is renormalised as it is: far off
        kept = clean_normal_map(n, mask, mask, "png").normals
        assert np.median(_angle(kept, ref)[partial & (np.linalg.norm(n, axis=2) >= 0.5)]) > 15.0


def test_background_of_needs_one_colour():
    from stages.prepare.checks import background_of, unblend

    has = np.zeros((12, 12), bool)
    has[4:8, 4:8] = True
    n = np.full((12, 12, 3), -1.0)
    assert np.allclose(background_of(n, has), [-1, -1, -1])
    n[2, 6] = 0.0  # one pixel of the ring another colour: no single background
    assert background_of(n, has) is None
    assert background_of(n, np.ones((12, 12), bool)) is None  # no pixel outside
    true = np.array([0.6, 0.0, 0.8])
    blend = 0.25 * true + 0.75 * np.array([-1.0, -1.0, -1.0])
    assert np.allclose(unblend(blend[None, None], np.array([[0.25]]), np.array([-1.0, -1.0, -1.0]))[0, 0], true)
    assert np.isnan(unblend(blend[None, None], np.array([[0.0]]), np.zeros(3))).all()


def test_interior_pixels_without_a_normal_are_counted_and_named(tmp_path, person):
    folder = _folder(tmp_path, person)
    png = read_png_rgba(folder / "me_normal_front.png").astype(np.uint8)
    inside = np.argwhere(distance_transform_edt(png[..., 3] == 255) > 6)[:3]
    for v, u in inside:
        png[v, u, :3] = 128  # decodes to |n| ~ 0: no direction
    write_png(folder / "me_normal_front.png", png)
    with pytest.raises(InputError, match=r"3 pixels more than 2 px inside the mask hold no normal") as e:
        _prepare(folder)
    assert e.value.path.endswith("me_normal_front.png") and "|n| < 0.1" in str(e.value)


def _roof(fold_col: int = 80, h: int = 20, w: int = 160) -> tuple[np.ndarray, np.ndarray]:
    """A ridge seen from the front at 4x then averaged, in ICON's PNG form: planes facing
    (-0.9, 0, 0.44) and (+0.9, 0, 0.44) meeting inside pixel column ``fold_col``, so that
    column averages to ~(0, 0, 0.44): a fold. Returns (png (h, w, 4) uint8, the true normals)."""
    u = (np.arange(w * SS) + 0.5) / SS
    a, b = np.array([-0.9, 0.0, 0.44]), np.array([0.9, 0.0, 0.44])
    row = np.where((u < fold_col + 0.5)[:, None], a / np.linalg.norm(a), b / np.linalg.norm(b))
    n4 = np.broadcast_to(row, (h * SS, w * SS, 3))
    n = n4.reshape(h, SS, w, SS, 3).mean(axis=(1, 3))
    png = np.dstack([np.round((n + 1) / 2 * 255), np.full((h, w), 255.0)]).astype(np.uint8)
    png[:, [0, -1], 3] = 0  # a frame outside the mask, so there is an edge
    png[[0, -1], :, 3] = 0
    return png, n


def test_fold_pixels_are_renormalised_not_refused():
    from stages.prepare.checks import clean_normal_map

    png, n_true = _roof()
    n = png[..., :3] / 255 * 2 - 1
    mask = png[..., 3] > 0
    L = np.linalg.norm(n, axis=2)
    assert 0.1 < L[10, 80] < 0.5 and mask[10, 80]  # a fold pixel, 9 px inside
    cm = clean_normal_map(n, mask, mask, "png", coverage=png[..., 3] / 255)
    assert cm.folds > 0 and cm.folds + cm.filled == int((mask & (L < 0.5)).sum())  # near the edge: filled
    assert _angle(cm.normals[10, 80], np.array([0.0, 0.0, 1.0])) < 3.0  # the mean normal of the pixel
    with pytest.raises(Exception, match="hold no normal"):  # an EXR holds unit normals: no folds
        clean_normal_map(np.where(mask[..., None], n, 0), None, mask, "exr")


def test_a_map_of_weak_vectors_is_no_normal_map():
    from stages.prepare.checks import NormalMapError, clean_normal_map

    png, _ = _roof()
    n = (png[..., :3] / 255 * 2 - 1) * 0.4  # |n| 0.4 everywhere: not (n + 1) / 2
    mask = png[..., 3] > 0
    with pytest.raises(NormalMapError, match=r"is the map \(n \+ 1\) / 2 throughout"):
        clean_normal_map(n, mask, mask, "png", coverage=png[..., 3] / 255)


def test_back_map_facing_forward_is_named(tmp_path, person):
    folder = _folder(tmp_path, person)
    (folder / "me_normal_back.png").write_bytes((folder / "me_normal_front.png").read_bytes())
    with pytest.raises(InputError, match="back normal map faces the viewer") as e:
        _prepare(folder)
    assert e.value.path.endswith("me_normal_back.png") and "expected < 0" in str(e.value)


# --------------------------------------------------------------------------- 2. their body meshes
@pytest.mark.parametrize("kind, file, frame", [("econ", "me_smpl_00.obj", "crop"), ("icon", "me_smpl.obj", "crop"),
                                               ("icon_first", "me_smpl.obj", "crop_y_down"),
                                               ("icon_first_as_body", "me_body.obj", "crop_y_down")])
def test_their_body_lands_on_the_mask(tmp_path, person, kind, file, frame):
    folder = _folder(tmp_path, person, body=kind)
    prep = _prepare(folder)
    rec = read_json(prep / "sample.json")["body"]
    assert rec["file"] == file and rec["frame"] == frame
    body = read_ply(prep / "body.ply")
    assert np.allclose(body.V, person["Vr"], atol=1e-6)
    assert signed_volume(body.V, body.F) > 0  # outward faces, as the body was
    cam = Camera.load(prep / "camera.json")
    sil = Renderer(body.V, body.F).render(cam).mask
    true = person["body_sil"]
    assert (sil & true).sum() / (sil | true).sum() > 0.99  # the silhouette matches
    mask = read_mask(prep / "mask.png")
    assert (sil & mask).sum() / sil.sum() > 0.95  # the body lies inside the clothed mask
    vu = np.round(icon_pixel(body.V, S)).astype(int)  # their projection of every vertex: on the mask
    ok = (vu >= 0).all(1) & (vu < S).all(1)
    assert ok.mean() == 1.0 and mask[vu[:, 0], vu[:, 1]].mean() > 0.9


def test_econ_crop_image_finds_its_body(tmp_path, person):
    folder = _folder(tmp_path, person, normals=None, body="econ", image_name="me_crop", alpha=True)
    (s,) = open_dataset(f"images:{folder}").samples()
    assert Path(s.files["body"]).name == "me_smpl_00.obj"
    prep = _prepare(folder)
    assert read_json(prep / "sample.json")["mask"] == "image_alpha" and (prep / "body.ply").exists()


def test_econ_crop_strip_gives_its_left_third(tmp_path, person):
    """ECON's png/<name>_crop.png: crop | normal_F | normal_B, each S x S; the body is the crop's."""
    r1 = person["r1"]
    strip = np.concatenate([person["image"]] + [np.round((getattr(r1, f"normal_{s}") + 1) / 2 * 255).astype(np.uint8)
                                                for s in ("front", "back")], axis=1)
    write_png(tmp_path / "me_crop.png", strip)
    write_mask(tmp_path / "me_crop_mask.png", r1.mask)
    write_obj(tmp_path / "me_smpl_00.obj", person["Vr"], person["Fb"])
    prep = _prepare(tmp_path)
    from pipeline.io import read_png
    assert np.array_equal(read_png(prep / "image.png"), person["image"])
    rec = read_json(prep / "sample.json")
    assert rec["image"] == "econ_crop_left_third" and rec["body"]["frame"] == "crop" and rec["body"]["inside"] > 0.95
    assert Camera.load(prep / "camera.json").width == S


def test_body_of_another_image_is_an_error(tmp_path, person):
    folder = _folder(tmp_path, person)
    write_obj(folder / "me_smpl_00.obj", person["Vr"] * 0.3 + [0.6, 0.5, 0.0], person["Fb"])
    with pytest.raises(InputError, match="the body does not lie on the mask") as e:
        _prepare(folder)
    assert e.value.path.endswith("me_smpl_00.obj") and "512x512 crop" in str(e.value)


# --------------------------------------------------------------------------- 4. a plain photo
def test_plain_photo_has_no_mask(tmp_path, person):
    import cv2

    cv2.imwrite(str(tmp_path / "me.jpg"), person["image"][..., ::-1])
    prep = _prepare(tmp_path)
    assert (prep / "image.png").exists() and (prep / "camera.json").exists()
    assert not (prep / "mask.png").exists() and read_json(prep / "sample.json") == {"mask": "none"}


def test_plain_photo_with_their_body_takes_it_as_saved(tmp_path, person):
    folder = _folder(tmp_path, person, normals=None, body="econ")
    prep = _prepare(folder)
    rec = read_json(prep / "sample.json")
    assert rec["mask"] == "none" and rec["body"]["checked"] is False and rec["body"]["frame"] == "crop"
    assert np.allclose(read_ply(prep / "body.ply").V, person["Vr"], atol=1e-6)


def test_mask_sources_are_recorded(tmp_path, person):
    folder = _folder(tmp_path / "a", person, normals=None, alpha=True)
    assert read_json(_prepare(folder) / "sample.json")["mask"] == "image_alpha"
    folder = _folder(tmp_path / "g", person, normals=None)
    write_mask(folder / "me_mask.png", person["r1"].mask)
    assert read_json(_prepare(folder) / "sample.json")["mask"] == "given"


def test_prepare_declares_mask_optional():
    assert "mask.png?" in load_stages()["prepare"].outputs


# --------------------------------------------------------------------------- kernels
def test_to_camera_frame_undoes_the_mirror():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    assert signed_volume(V, F) > 0
    Vm, Fm = V * [1, -1, 1], F  # as earlier ICON versions saved it
    Vc, Fc = icon_body.to_camera_frame(Vm, Fm, "crop_y_down")
    assert np.allclose(Vc, V) and signed_volume(Vc, Fc) > 0
    Vi, Fi = icon_body.to_camera_frame(V, F, "crop")
    assert np.array_equal(Vi, V) and np.array_equal(Fi, F)
    with pytest.raises(ValueError, match="frame must be one of"):
        icon_body.to_camera_frame(V, F, "opengl")


def _agreement_loop(body, mask):
    both = union = nb = nm = 0
    for b, m in zip(body.ravel(), mask.ravel()):
        both += b and m
        union += b or m
        nb += b
        nm += m
    return both / max(union, 1), both / max(nb, 1), both / max(nm, 1)


def test_agreement_matches_its_loop_reference():
    rng = np.random.default_rng(0)
    body, mask = rng.random((13, 11)) < 0.4, rng.random((13, 11)) < 0.6
    a = icon_body.agreement(body, mask)
    assert np.allclose((a.iou, a.inside, a.cover), _agreement_loop(body, mask))
    z = icon_body.agreement(np.zeros((3, 3), bool), np.zeros((3, 3), bool))
    assert (z.iou, z.inside, z.cover) == (0.0, 0.0, 0.0)


def test_choose_frame_keeps_the_default_unless_the_mirror_fits_clearly():
    mask = np.zeros((10, 10), bool)
    mask[:3] = True  # the top rows
    top = lambda V, F: mask if V[0, 1] > 0 else ~mask  # noqa: E731  a 'renderer' of a point up or down
    V, F = np.array([[0.0, 0.5, 0.0]] * 3), np.array([[0, 1, 2]])
    assert icon_body.choose_frame(V, F, mask, top)[0] == "crop"
    frame, fit = icon_body.choose_frame(V * [1, -1, 1], F, mask, top)
    assert frame == "crop_y_down" and fit.iou == 1.0
    same = lambda V, F: mask  # noqa: E731  both frames fit alike: the documented one stays
    assert icon_body.choose_frame(V, F, mask, same)[0] == "crop"
