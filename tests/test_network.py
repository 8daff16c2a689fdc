"""The normal network of paper §3.2 (eq. 1-2): generator, losses, checkpoints, data, training, inference.

All on tiny analytic meshes (capsules: a "clothed" scan and a thinner "body") at 32-64 px.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pipeline.errors import InputError  # noqa: E402
from stages.normals import checkpoint as ckpt  # noqa: E402
from stages.normals.dataset import Augment, MeshPair, NormalDataset, people_in_folder  # noqa: E402
from stages.normals.losses import (VGGPerceptual, angular_error_deg, generator_loss, load_vgg19_features,  # noqa: E402
                                   LossWeights, masked_l1, vgg19_features)
from stages.normals.network import GlobalGenerator, MultiscaleDiscriminator, NetConfig  # noqa: E402

TINY = NetConfig(ngf=8, n_down=2, n_blocks=1)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny networks run fastest on one thread (and do not fight other processes for cores)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _capsules():
    import trimesh

    scan = trimesh.creation.capsule(height=1.2, radius=0.3, count=[24, 24])
    scan.vertices[:, 1] *= 0.7                      # flatter front-to-back, like a person
    scan.vertices[:, 0] += 0.05 * np.sin(6 * scan.vertices[:, 2])   # some "cloth" relief
    body = trimesh.creation.capsule(height=1.1, radius=0.22, count=[24, 24])
    body.vertices[:, 1] *= 0.7
    return (np.asarray(scan.vertices), np.asarray(scan.faces), None), (np.asarray(body.vertices), np.asarray(body.faces), None)


@pytest.fixture(scope="module")
def pair():
    s, b = _capsules()
    return MeshPair(s, b)


@pytest.fixture(scope="module")
def mesh_folder(tmp_path_factory):
    from pipeline.io import write_ply

    d = tmp_path_factory.mktemp("people")
    (Vs, Fs, _), (Vb, Fb, _) = _capsules()
    for k, name in enumerate(("anna", "bert", "cleo")):
        write_ply(d / f"{name}.ply", Vs * (1 + 0.05 * k), Fs)
        write_ply(d / f"{name}_body.ply", Vb * (1 + 0.05 * k), Fb)
    return d


# --------------------------------------------------------------------------- network
def test_generator_outputs_unit_normals_and_mask_logits():
    net = GlobalGenerator(TINY)
    out = net(torch.randn(2, 9, 32, 48))
    assert out["front"].shape == (2, 3, 32, 48) and out["back"].shape == (2, 3, 32, 48)
    assert out["mask_logits"].shape == (2, 2, 32, 48)
    for k in ("front", "back"):
        assert torch.allclose(out[k].norm(dim=1), torch.ones(2, 32, 48), atol=1e-5)


def test_generator_has_pix2pixhd_structure():
    net = GlobalGenerator(NetConfig(ngf=4, n_down=3, n_blocks=2))
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    strided = [m for m in convs if m.stride == (2, 2)]
    ups = [m for m in net.modules() if isinstance(m, torch.nn.ConvTranspose2d)]
    assert len(strided) == 3 and len(ups) == 3
    assert convs[0].kernel_size == (7, 7) and convs[-1].kernel_size == (7, 7)
    assert sum(isinstance(m, torch.nn.InstanceNorm2d) for m in net.modules()) == 1 + 3 + 2 * 2 + 3


def test_generator_rejects_bad_input():
    net = GlobalGenerator(TINY)
    with pytest.raises(ValueError, match=r"\(B, 9, H, W\)"):
        net(torch.zeros(1, 3, 32, 32))
    with pytest.raises(ValueError, match="multiples of 4"):
        net(torch.zeros(1, 9, 30, 32))
    with pytest.raises(ValueError, match="ngf"):
        NetConfig(ngf=0)
    with pytest.raises(ValueError, match="unknown network config keys"):
        NetConfig.from_dict({"ngf": 8, "width": 3})


def test_multiscale_discriminator_runs():
    d = MultiscaleDiscriminator(ndf=4, n_layers=2, num_d=2)
    out = d(torch.randn(1, 15, 32, 32))
    assert len(out) == 2 and len(out[0]) == 4 and out[0][-1].shape[1] == 1
    assert out[1][-1].shape[-1] < out[0][-1].shape[-1]


# --------------------------------------------------------------------------- losses
def test_masked_l1_and_angular_error():
    a = torch.zeros(1, 3, 4, 4)
    a[:, 2] = 1
    b = torch.zeros(1, 3, 4, 4)
    b[:, 0] = 1
    m = torch.zeros(1, 1, 4, 4)
    m[..., :2, :] = 1
    assert float(masked_l1(a, a, m)) == 0.0
    assert float(masked_l1(a, b, m)) == pytest.approx(2.0)
    an, bn = a[0].permute(1, 2, 0).numpy(), b[0].permute(1, 2, 0).numpy()
    assert angular_error_deg(an, bn, m[0, 0].numpy() > 0) == pytest.approx(90.0)
    assert angular_error_deg(an, an, m[0, 0].numpy() > 0) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="pred and target"):
        angular_error_deg(an, bn[:2], m[0, 0].numpy() > 0)


TORCHVISION_VGG19_CONVS = (0, 2, 5, 7, 10, 12, 14, 16, 19, 21, 23, 25, 28, 30, 32, 34)


def test_vgg19_loads_a_torchvision_layout_state_dict(tmp_path):
    feats = vgg19_features()
    assert len(feats) == 37
    keys = {f"features.{i}.{w}" for i in TORCHVISION_VGG19_CONVS for w in ("weight", "bias")}
    sd = {f"features.{k}": v for k, v in feats.state_dict().items()}
    assert set(sd) == keys
    assert sd["features.34.weight"].shape == (512, 512, 3, 3) and sd["features.0.weight"].shape == (64, 3, 3, 3)
    sd["classifier.0.weight"] = torch.zeros(2, 2)               # full vgg19 state dicts carry these too
    torch.save(sd, tmp_path / "vgg19.pth")
    loaded = load_vgg19_features(tmp_path / "vgg19.pth")
    assert torch.equal(loaded[34].weight, feats[34].weight)
    loss = VGGPerceptual(loaded)
    x = torch.rand(1, 3, 32, 32) * 2 - 1
    assert float(loss(x, x)) == 0.0
    assert float(loss(x, -x)) > 0.0
    bad = dict(sd)
    bad["features.5.weight"] = torch.zeros(3, 3, 3, 3)
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(InputError, match="bad.pth.*VGG-19"):
        load_vgg19_features(tmp_path / "bad.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="junk.pth"):
        load_vgg19_features(tmp_path / "junk.pth")


# --------------------------------------------------------------------------- data
def test_dataset_renders_inputs_and_targets(pair):
    ds = NormalDataset([pair], 48)
    b = ds.batch(step=3, batch_size=2, seed=0)
    assert b["input"].shape == (2, 9, 48, 48) and b["mask"].shape == (2, 1, 48, 48)
    m = b["mask"][:, 0] > 0
    assert m.any()
    tf, tb = b["target_front"], b["target_back"]
    np.testing.assert_allclose(np.linalg.norm(tf, axis=1)[m], 1.0, atol=1e-4)
    assert (tf[:, 2][m] > 0).mean() > 0.95 and (tb[:, 2][m] < 0).mean() > 0.95    # DESIGN §2
    assert np.all(b["input"][:, :3][~np.broadcast_to(m[:, None], (2, 3, 48, 48))] == 0)   # background 0
    body = np.abs(b["input"][:, 3:6]).sum(1) > 0
    assert body.any() and not np.any(body & ~m)        # the thinner body lies inside the scan
    again = ds.batch(step=3, batch_size=2, seed=0)
    assert all(np.array_equal(b[k], again[k]) for k in b)   # the batch is a function of (seed, step)
    other = ds.batch(step=4, batch_size=2, seed=0)
    assert not np.array_equal(b["input"], other["input"])


def test_fitted_bodies_replace_the_prior_input_at_the_mixed_rate(tmp_path):
    """A person with a fitted body gets it as the prior (channels 3-8) in about ``fitted_mix`` of
    the views; image and targets stay the scan's; mix 0 gives exactly the batches of before."""
    from stages.normals.dataset import Person, attach_fitted

    s, b = _capsules()
    shifted = (b[0] + np.array([0.06, 0.0, 0.0]), b[1], None)     # a fit off by 6 cm sideways
    plain, fitted = MeshPair(s, b), MeshPair(s, b, fitted=shifted)
    base = NormalDataset([plain], 32).batch(step=1, batch_size=16, seed=0)
    same = NormalDataset([fitted], 32).batch(step=1, batch_size=16, seed=0)     # mix 0 (the default)
    assert all(np.array_equal(base[k], same[k]) for k in base)
    mixed = NormalDataset([fitted], 32, Augment(fitted_mix=0.5)).batch(step=1, batch_size=16, seed=0)
    changed = np.array([not np.array_equal(mixed["input"][i, 3:], base["input"][i, 3:]) for i in range(16)])
    assert 3 <= changed.sum() <= 13                                 # about half, from the rng
    for k in ("target_front", "target_back", "mask"):              # the views and what is learnt stay
        np.testing.assert_array_equal(mixed[k], base[k])
    np.testing.assert_array_equal(mixed["input"][:, :3], base["input"][:, :3])
    always = NormalDataset([fitted], 32, Augment(fitted_mix=1.0)).batch(step=1, batch_size=4, seed=0)
    ref = MeshPair(s, shifted)                                      # the fitted body as the only body
    from stages.normals.dataset import render_sample, view_camera
    cam = view_camera(ref, 32)
    assert np.array_equal(render_sample(fitted, cam, fitted=True)["input"], render_sample(ref, cam)["input"])
    assert not np.array_equal(always["input"][:, 3:], base["input"][:4, 3:])
    with pytest.raises(ValueError, match="fitted_mix"):
        Augment(fitted_mix=1.5)
    with pytest.raises(ValueError, match="fitted body"):
        render_sample(plain, cam, fitted=True)
    (tmp_path / "anna_body.ply").write_bytes(b"")
    people, n = attach_fitted([Person("anna", "a.ply", "a_body.ply"), Person("bert", "b.ply", "b_body.ply")], tmp_path)
    assert n == 1 and people[0].fitted.endswith("anna_body.ply") and people[1].fitted == ""
    with pytest.raises(InputError, match="fitted bodies"):
        attach_fitted(people, tmp_path / "none")


def test_fits_are_copied_by_name_and_never_half_written(tmp_path):
    from stages.normals.train import copy_fits

    src = tmp_path / "cache"
    src.mkdir()
    (src / "a.ply").write_text("ply of anna")
    (src / "c.ply").write_text("ply of cleo")
    dst = tmp_path / "fits"
    dst.mkdir()
    n = copy_fits({"anna": src / "a.ply", "cleo": src / "c.ply"}, {"anna", "bert"}, dst)
    assert n == 1 and sorted(p.name for p in dst.iterdir()) == ["anna_body.ply"]   # no fit, or not asked
    assert (dst / "anna_body.ply").read_text() == "ply of anna"


def test_dataset_keeps_at_most_max_loaded_people_and_the_same_batches(mesh_folder):
    ps = people_in_folder(mesh_folder)
    full = NormalDataset(ps, 32).batch(step=2, batch_size=6, seed=0)
    ds = NormalDataset(ps, 32, max_loaded=1)
    small = ds.batch(step=2, batch_size=6, seed=0)
    assert len(ds._pairs) == 1 and all(np.array_equal(full[k], small[k]) for k in full)
    with pytest.raises(ValueError, match="max_loaded"):
        NormalDataset(ps, 32, max_loaded=0)


def test_people_in_folder(mesh_folder, tmp_path):
    ps = people_in_folder(mesh_folder)
    assert [p.name for p in ps] == ["anna", "bert", "cleo"]
    assert ps[0].body.endswith("anna_body.ply")
    with pytest.raises(InputError, match="_body.ply"):
        people_in_folder(tmp_path)


# --------------------------------------------------------------------------- training
def test_tiny_network_overfits_two_samples(pair):
    torch.manual_seed(0)
    ds = NormalDataset([pair], 64, Augment(yaw_deg=90.0))
    b = ds.batch(0, 2, seed=1)
    tb = {k: torch.from_numpy(v) for k, v in b.items() if k != "image"}
    net = GlobalGenerator(NetConfig(ngf=8, n_down=2, n_blocks=2, prior_skip=False))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(100):
        loss, _ = generator_loss(net(tb["input"]), tb, LossWeights())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def _cfg(tmp_path, **kw):
    from stages.normals.train import TrainConfig

    base = dict(out=str(tmp_path), size=32, ngf=4, n_down=2, n_blocks=1, batch=2, steps=4, lr=1e-3, seed=3,
                log_every=1, grid_every=2, ckpt_every=2, val_yaws=(0.0,), threads=1)
    base.update(kw)
    return TrainConfig(**base)


def test_training_resumes_to_the_same_step_and_weights(pair, tmp_path):
    from stages.normals.train import train

    people = ([pair], [pair])
    full = train(_cfg(tmp_path / "full"), people=people, quiet=True)
    part = train(_cfg(tmp_path / "part"), people=people, quiet=True, until=2)
    assert ckpt.load_checkpoint(part).step == 2
    resumed = train(_cfg(tmp_path / "part"), resume=True, people=people, quiet=True)
    a, b = ckpt.load_checkpoint(full), ckpt.load_checkpoint(resumed)
    assert a.step == b.step == 4
    for k in a.model:
        assert torch.equal(a.model[k], b.model[k]), k
    assert a.optimizer["state"][0]["step"] == b.optimizer["state"][0]["step"]
    with open(tmp_path / "part" / "log.csv") as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == [1, 2, 3, 4]
    assert (tmp_path / "part" / "grids" / "step_000004.png").is_file()
    assert "off" in b.meta["perceptual"]                     # no --vgg: said in the metadata


def test_training_starts_from_an_exported_checkpoint(pair, tmp_path):
    """--init: a run starts from another checkpoint's weights (an exported, float16 one has no
    optimiser to resume), at step 0 with a fresh optimiser; another network is refused."""
    from stages.normals.train import export, train

    people = ([pair], [pair])
    first = train(_cfg(tmp_path / "a"), people=people, quiet=True)
    shipped = export(str(first), str(tmp_path / "shipped.pt"), half=True)
    # one step at learning rate 0 keeps the weights: they are the shipped ones
    start = train(_cfg(tmp_path / "b", init=str(shipped), lr=0.0, steps=1), people=people, quiet=True)
    a, b = ckpt.load_checkpoint(shipped), ckpt.load_checkpoint(start)
    assert b.step == 1 and b.optimizer is not None
    for k in a.model:
        assert torch.equal(a.model[k].float(), b.model[k].float()), k
    tuned = ckpt.load_checkpoint(train(_cfg(tmp_path / "c", init=str(shipped)), people=people, quiet=True))
    assert tuned.step == 4 and any(not torch.equal(a.model[k].float(), tuned.model[k].float()) for k in a.model)
    with pytest.raises(InputError, match="differs from the run's"):
        train(_cfg(tmp_path / "d", ngf=6, init=str(shipped)), people=people, quiet=True)


def test_training_with_gan_and_vgg(pair, tmp_path):
    from stages.normals.train import train

    torch.save({f"features.{k}": v for k, v in vgg19_features().state_dict().items()}, tmp_path / "vgg.pth")
    ck = train(_cfg(tmp_path / "run", steps=2, gan=True, vgg=str(tmp_path / "vgg.pth")), people=([pair], []),
               quiet=True)
    c = ckpt.load_checkpoint(ck)
    assert c.disc is not None and c.meta["gan"] is True and c.meta["perceptual"].startswith("on")
    with open(tmp_path / "run" / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert float(rows[-1]["l_disc"]) > 0 and float(rows[-1]["l_perceptual"]) > 0


def test_cli_trains_on_a_mesh_folder_and_evaluates(mesh_folder, tmp_path):
    from stages.normals.train import evaluate, main

    out = tmp_path / "cli"
    assert main(["--data", str(mesh_folder), "--out", str(out), "--size", "32", "--ngf", "4", "--n-down", "2",
                 "--n-blocks", "1", "--steps", "2", "--batch", "1", "--val-yaws", "0", "--threads", "1"]) == 0
    assert (out / "last.pt").is_file() and (out / "log.csv").is_file() and (out / "config.json").is_file()
    c = ckpt.load_checkpoint(out / "last.pt")
    assert c.meta["val_people"] == ["cleo"] and "cleo" not in c.meta["train_people"]
    recs = evaluate(str(out / "last.pt"), str(mesh_folder), yaws=(0.0,))   # trained people are left out
    assert all(r["case"].startswith(f"{mesh_folder}: 1 people") for r in recs)
    by = {r["method"]: r for r in recs}
    assert by["oracle"]["front_deg"] == pytest.approx(0.0, abs=1e-3)
    assert by["oracle @ S/2"]["front_deg"] > 0.0
    assert 0 < by["body prior"]["front_deg"] < 90 and 0 < by["network"]["back_deg"] < 180


# --------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    net = GlobalGenerator(TINY)
    opt = torch.optim.Adam(net.parameters())
    net(torch.randn(1, 9, 16, 16))["front"].sum().backward()
    opt.step()
    p = ckpt.save_checkpoint(tmp_path / "c.pt", net, step=7, optimizer=opt, meta={"size": 16, "note": "x"})
    c = ckpt.load_checkpoint(p)
    assert c.step == 7 and c.config == TINY and c.meta == {"size": 16, "note": "x"}
    again = c.build()
    x = torch.randn(1, 9, 16, 16)
    net.eval()
    assert torch.equal(net(x)["front"], again(x)["front"])
    opt2 = torch.optim.Adam(again.parameters())
    opt2.load_state_dict(c.optimizer)
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    assert not list(tmp_path.glob(".*part"))                 # no temporary file left behind


def test_corrupt_or_mismatched_checkpoint_is_a_clear_error(tmp_path):
    net = GlobalGenerator(TINY)
    p = ckpt.save_checkpoint(tmp_path / "good.pt", net)
    data = p.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"trunc\.pt.*not a readable normals checkpoint"):
        ckpt.load_checkpoint(tmp_path / "trunc.pt")
    with pytest.raises(InputError, match=r"missing\.pt.*not found"):
        ckpt.load_checkpoint(tmp_path / "missing.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(InputError, match=r"other\.pt.*not a normals checkpoint"):
        ckpt.load_checkpoint(tmp_path / "other.pt")
    obj = torch.load(p, weights_only=True)
    obj["config"] = {**obj["config"], "ngf": 16}               # declares another width than its tensors
    torch.save(obj, tmp_path / "mismatch.pt")
    c = ckpt.load_checkpoint(tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match=r"mismatch\.pt.*do not match"):
        c.build()


# --------------------------------------------------------------------------- inference
def test_predict_normals_gives_unit_normals_inside_the_mask(pair, tmp_path):
    from stages.common.render import shade
    from stages.normals.infer import predict_normals
    from stages.normals.dataset import view_camera

    torch.manual_seed(0)
    p = ckpt.save_checkpoint(tmp_path / "c.pt", GlobalGenerator(TINY), meta={"size": 32})
    cam = view_camera(pair, 80)
    cam = type(cam)(**{**cam.__dict__, "height": 72})        # a non-square image at another resolution
    rs, rb = pair.scan.render(cam), pair.body.render(cam)
    f, b = predict_normals(shade(rs), rs.mask, rb.normal_front, rb.normal_back, str(p))
    assert f.shape == b.shape == (72, 80, 3) and f.dtype == np.float32
    for n in (f, b):
        np.testing.assert_allclose(np.linalg.norm(n[rs.mask], axis=1), 1.0, atol=1e-4)
        assert np.all(n[~rs.mask] == 0)
    with pytest.raises(ValueError, match=r"image must be \(H, W, 3\) uint8"):
        predict_normals(shade(rs).astype(np.float32), rs.mask, rb.normal_front, rb.normal_back, str(p))
    with pytest.raises(ValueError, match="mask must be"):
        predict_normals(shade(rs), rs.mask[:10], rb.normal_front, rb.normal_back, str(p))
    with pytest.raises(InputError, match="nope.pt"):
        predict_normals(shade(rs), rs.mask, rb.normal_front, rb.normal_back, str(tmp_path / "nope.pt"))


def test_shipped_checkpoint_loads_and_predicts(pair):
    from stages.common.render import shade
    from stages.normals.dataset import view_camera
    from stages.normals.infer import default_checkpoint, predict_normals
    from stages.normals.stage import NormalsParams

    path = default_checkpoint()
    assert path.is_file(), f"the shipped checkpoint {path} is missing"
    assert path.stat().st_size <= 20 * 2 ** 20
    c = ckpt.load_checkpoint(path)
    assert c.optimizer is None and c.meta["size"] > 0
    # The default run predicts at the network's own size: no upsampling of its output (the
    # 256^2 network lost 2.2-2.5 degrees to that at the stage's 512^2).
    assert c.meta["size"] == NormalsParams().resolution
    assert c.config.local_ngf > 0
    cam = view_camera(pair, 64)
    rs, rb = pair.scan.render(cam), pair.body.render(cam)
    f, b = predict_normals(shade(rs), rs.mask, rb.normal_front, rb.normal_back, "")
    m = rs.mask
    np.testing.assert_allclose(np.linalg.norm(f[m], axis=1), 1.0, atol=1e-4)
    assert (f[m][:, 2] > 0).mean() > 0.9 and (b[m][:, 2] < 0).mean() > 0.9     # trained: front faces the viewer


# --------------------------------------------------------------------------- issue 12: inference without loss
def test_crop_is_an_integer_multiple_of_the_network_size():
    from stages.normals.infer import FILL_RANGE, crop_box

    m = np.zeros((512, 512), bool)
    m[26:486, 200:330] = True                  # 460 rows: the training framing (0.9) at 512
    top, left, side = crop_box(m, size=256)
    assert side == 512 and (top, left) == (0, 9)
    m2 = m[::2, ::2]                           # the same view at 256: a shift, no resampling
    assert crop_box(m2, size=256)[2] == 256
    small = np.zeros((100, 100), bool)
    small[10:90, 40:60] = True                 # smaller than the network: the fractional fallback
    assert crop_box(small, size=256)[2] == int(np.ceil(80 / 0.9))
    big = np.zeros((1000, 1000), bool)
    big[300:710, 450:550] = True               # 410 px: k = 2 (fill 0.80) is inside the range, k = 1 is not
    side = crop_box(big, size=256)[2]
    assert side == 512 and FILL_RANGE[0] <= 410 / side <= FILL_RANGE[1]


def test_predict_normals_loses_nothing_on_a_view_at_the_network_size(pair, tmp_path):
    """The stage's path (crop, resample, paste) gives the network's own output on a view framed
    as in training at its own size: the ~2 degrees the first version lost came from resampling."""
    from stages.normals.dataset import NormalDataset
    from stages.normals.infer import predict_normals, run_network, run_network_mirrored

    torch.manual_seed(3)
    p = ckpt.save_checkpoint(tmp_path / "c.pt", GlobalGenerator(TINY), meta={"size": 32})
    net = ckpt.load_checkpoint(p).build("cpu")
    for v in NormalDataset([pair], 32).fixed_views((0.0, 90.0)):
        m = v["mask"][0] > 0
        bf, bb = (np.ascontiguousarray(v["input"][c:c + 3].transpose(1, 2, 0)) for c in (3, 6))
        gf = v["target_front"].transpose(1, 2, 0)
        for mirror, run in ((False, run_network), (True, run_network_mirrored)):
            f, b = run(net, v["input"][None])
            pf, pb = predict_normals(v["image"], m, bf, bb, str(p), mirror=mirror)
            assert abs(angular_error_deg(pf, gf, m) - angular_error_deg(f[0], gf, m)) < 0.3


def test_mirrored_inference_is_exactly_mirror_equivariant():
    """Averaging with the mirrored picture's prediction makes the estimator equivariant: the
    prediction of a mirrored input is the mirrored prediction (n_x negated, columns reversed),
    which a random network alone is not."""
    from stages.normals.infer import mirror_input, mirror_normals, run_network, run_network_mirrored

    torch.manual_seed(0)
    net = GlobalGenerator(TINY).eval()
    x = np.random.default_rng(0).normal(size=(2, 9, 32, 32)).astype(np.float32)
    f, b = run_network_mirrored(net, x)
    fm, bm = run_network_mirrored(net, mirror_input(x))
    np.testing.assert_allclose(fm, mirror_normals(f), atol=1e-5)
    np.testing.assert_allclose(bm, mirror_normals(b), atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(f, axis=-1), 1.0, atol=1e-5)
    f0, _ = run_network(net, x)
    f0m, _ = run_network(net, mirror_input(x))
    assert np.abs(f0m - mirror_normals(f0)).max() > 1e-2
    np.testing.assert_array_equal(mirror_input(mirror_input(x)), x)


def test_checkpoint_of_another_resolution_or_without_size_is_named(pair, tmp_path):
    from stages.normals.infer import load_model

    p = ckpt.save_checkpoint(tmp_path / "c64.pt", GlobalGenerator(TINY), meta={"size": 64})
    with pytest.raises(InputError, match=r"c64.pt.*trained at 64\^2, expected 256\^2"):
        load_model(p, "cpu", expect_size=256)
    assert load_model(p, "cpu", expect_size=64)[1].meta["size"] == 64
    q = ckpt.save_checkpoint(tmp_path / "nosize.pt", GlobalGenerator(TINY), meta={})
    with pytest.raises(InputError, match=r"nosize.pt.*training size"):
        load_model(q, "cpu")
    odd = ckpt.save_checkpoint(tmp_path / "odd.pt", GlobalGenerator(TINY), meta={"size": 30})
    with pytest.raises(InputError, match="multiple of 4"):
        load_model(odd, "cpu")


def test_normals_params_default_to_the_network_and_check_themselves():
    from stages.normals.stage import NormalsParams

    assert NormalsParams().source == "network"
    with pytest.raises(ValueError, match=r"normals.resolution must be an integer >= 32, got 8"):
        NormalsParams(resolution=8)
    with pytest.raises(ValueError, match="normals.source must be one of network, files, render"):
        NormalsParams(source="oracle")


def test_config_refuses_a_tiny_resolution_up_front():
    from pipeline.config import load_config
    from pipeline.errors import ConfigError
    from pipeline.stage import load_stages

    with pytest.raises(ConfigError, match="normals.resolution"):
        load_config(load_stages(), None, ["normals.resolution=8"])
    with pytest.raises(ConfigError, match="unknown: oops"):
        load_config(load_stages(), None, ["evaluate.variants=ours,oops"])


def test_export_writes_float16_weights_that_load_as_float32(pair, tmp_path):
    from stages.normals.train import export

    torch.manual_seed(0)
    p = ckpt.save_checkpoint(tmp_path / "full.pt", GlobalGenerator(TINY), step=5, meta={"size": 32},
                             optimizer=torch.optim.Adam(GlobalGenerator(TINY).parameters()))
    q = export(str(p), str(tmp_path / "ship.pt"), half=True)
    raw = torch.load(q, weights_only=True)
    assert all(t.dtype == torch.float16 for t in raw["model"].values() if t.is_floating_point())
    assert raw["optimizer"] is None and q.stat().st_size < p.stat().st_size
    a, b = ckpt.load_checkpoint(p).build("cpu"), ckpt.load_checkpoint(q).build("cpu")
    assert all(t.dtype == torch.float32 for t in b.state_dict().values() if t.is_floating_point())
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        if x.is_floating_point():
            assert torch.allclose(x, y, atol=2e-3 * (1 + x.abs().max())), k


# --------------------------------------------------------------------------- the local enhancer (pix2pixHD's second scale)
LOCAL = NetConfig(ngf=8, n_down=2, n_blocks=1, local_ngf=4, local_blocks=1)


def test_downsample_input_is_the_stages_reduction_of_a_crop(pair):
    """The enhancer's global half sees exactly what the stage gives a global generator for the
    same picture at half the resolution (infer._resize / _resize_normals / sample_arrays)."""
    from stages.normals.dataset import sample_arrays
    from stages.normals.infer import _resize, _resize_normals
    from stages.normals.network import downsample_input

    for v in NormalDataset([pair], 64).fixed_views((0.0, 40.0)):
        m = v["mask"][0] > 0
        bf, bb = (np.ascontiguousarray(v["input"][c:c + 3].transpose(1, 2, 0)) for c in (3, 6))
        want = sample_arrays(_resize(v["image"] * m[..., None], 32), _resize(m.astype(np.float32), 32) > 0.5,
                             _resize_normals(bf, 32), _resize_normals(bb, 32))["input"]
        got = downsample_input(torch.from_numpy(v["input"][None]))[0].numpy()
        assert got.shape == (9, 32, 32)
        np.testing.assert_allclose(got, want, atol=1e-6)


def test_untrained_local_enhancer_is_the_upsampled_global_prediction(pair, tmp_path):
    """Its last layer starts at zero, so an enhancer whose global half holds a global generator's
    weights predicts, through the stage at twice the size, what that generator did upsampled."""
    from stages.normals.infer import predict_normals
    from stages.normals.network import LocalEnhancer, build_generator

    torch.manual_seed(1)
    g = GlobalGenerator(LOCAL.global_part())
    pg = ckpt.save_checkpoint(tmp_path / "g.pt", g, meta={"size": 32})
    enh = build_generator(LOCAL)
    assert isinstance(enh, LocalEnhancer) and LOCAL.multiple == 8
    enh.global_.load_state_dict(g.state_dict())
    pl = ckpt.save_checkpoint(tmp_path / "l.pt", enh, meta={"size": 64})
    assert isinstance(ckpt.load_checkpoint(pl).build(), LocalEnhancer)       # the config round-trips
    for v in NormalDataset([pair], 64).fixed_views((0.0, 90.0)):
        m = v["mask"][0] > 0
        bf, bb = (np.ascontiguousarray(v["input"][c:c + 3].transpose(1, 2, 0)) for c in (3, 6))
        a = predict_normals(v["image"], m, bf, bb, str(pg), mirror=False)
        b = predict_normals(v["image"], m, bf, bb, str(pl), mirror=False)
        for x, y in zip(a, b):
            np.testing.assert_allclose(x, y, atol=2e-5)
    with pytest.raises(ValueError, match="half of ngf"):
        NetConfig(ngf=8, local_ngf=3)
    with pytest.raises(ValueError, match="multiples of 8"):
        enh(torch.zeros(1, 9, 36, 36))


def test_local_enhancer_trains_its_branch_from_a_global_checkpoint(pair, tmp_path):
    """--local-ngf with --init of a global generator: the global half is that generator and stays
    frozen (--freeze-global), the local branch learns (its loss falls on two samples)."""
    from stages.normals.train import export, train

    people = ([pair], [pair])
    first = export(str(train(_cfg(tmp_path / "g", size=32, ngf=8), people=people, quiet=True)), str(tmp_path / "g.pt"))
    cfg = _cfg(tmp_path / "l", size=64, ngf=8, local_ngf=4, local_blocks=1, init=str(first), steps=30, lr=2e-3,
               log_every=1)
    out = ckpt.load_checkpoint(train(cfg, people=people, quiet=True))
    assert out.config == LOCAL and out.meta["size"] == 64
    g = ckpt.load_checkpoint(first)
    for k, t in g.model.items():
        assert torch.equal(out.model["global_." + k].float(), t.float()), k       # frozen
    assert any(float(out.model[k].abs().max()) > 0 for k in out.model if k.startswith("up.") and "weight" in k)
    with open(tmp_path / "l" / "log.csv") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f) if r["loss"]]
    assert np.mean(losses[-5:]) < np.mean(losses[:5])
    with pytest.raises(InputError, match="global half"):
        train(_cfg(tmp_path / "x", size=64, local_ngf=3, ngf=6, init=str(first)), people=people, quiet=True)
