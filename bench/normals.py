"""Benchmark of the normal network: held-out angular error, old and new checkpoints in one run.

    .venv/bin/python -m bench.normals [--old PATH|REV:PATH] [--new PATH] [--gen DIR] [--size 512] [--fitted DIR]

For every checkpoint and every held-out set (the generated people a checkpoint was validated on,
never trained on by either checkpoint, and the 8 bundled ``synthetic`` people), at yaw
0 / 90 / 180 / 270, mean angular error inside the scan's mask, in degrees, front / back:

    own @ S      the network on views rendered at its training size S with the training
                 framing, run directly (``run_network``): the network's own error
    own mirrored @ S  the same, averaged with the prediction of the mirrored view
                 (``run_network_mirrored``, what the stage runs by default, ``normals.mirror``)
    stage @ S    the same views through ``predict_normals`` (crop, resample, paste; mirrored):
                 what the pipeline loses by its framing; the target is <= 0.3 degrees over
                 ``own mirrored @ S`` (``loss_vs_own_deg``)
    stage @ R    views rendered at the stage's resolution R (default 512) through
                 ``predict_normals``: the number the pipeline sees (includes the resolution loss
                 from S to R, whose floor is ``oracle @ S`` below)
    oracle @ S   the ground truth rendered at S and upsampled to R: the error of resolution alone
    body prior   the body model's normals alone at R (pixels it does not cover face the camera)

With ``--fitted DIR`` (``<name>_body.ply`` fits, ``python -m stages.normals.train fits``) each set
whose people all have a fit there is scored again with the fitted body as the network's prior
input ("..., fitted bodies, front view", yaw 0 only: the fits are of the front view, as a
photo's is): the prior a photo gets, where the network must not trust it.

``--old`` defaults to the checkpoint shipped before the 512^2 local enhancer (the 256^2 global
generator ``normals_256.pt`` of commit 03828ea, read from git; the 128^2 ``normals_small.pt`` is
``658ee29:stages/normals/weights/normals_small.pt``), ``--new`` to the shipped one. Prints a table and writes
``bench/results/normals.json``.
"""
from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import print_table, write_results

OLD_DEFAULT = "03828ea:stages/normals/weights/normals_256.pt"
YAWS = (0.0, 90.0, 180.0, 270.0)


def resolve(spec: str, tmp: Path) -> Path:
    """A checkpoint path, or ``REV:PATH`` read from git into ``tmp``."""
    if Path(spec).is_file():
        return Path(spec)
    if ":" in spec:
        from pipeline.keys import ROOT

        data = subprocess.run(["git", "show", spec], cwd=ROOT, capture_output=True, check=True).stdout
        out = tmp / (spec.replace(":", "_").replace("/", "_"))
        out.write_bytes(data)
        return out
    raise SystemExit(f"checkpoint {spec!r}: no such file and not REV:PATH")


def _fill(n: np.ndarray, sign: float) -> np.ndarray:
    return np.where((np.abs(n).sum(-1) > 0)[..., None], n, np.array([0, 0, sign], np.float32))


def score(ck_path: Path, people: list, set_name: str, size_r: int, fitted: bool = False,
          yaws: tuple[float, ...] = YAWS) -> list[dict]:
    """Rows of the table for one checkpoint on one list of people (see the module docstring);
    ``fitted``: the people's fitted bodies are the prior input."""
    from stages.normals.dataset import NormalDataset
    from stages.normals.infer import _resize_normals, load_model, predict_normals, run_network, run_network_mirrored
    from stages.normals.losses import angular_error_deg

    model, ck = load_model(ck_path, "cpu")
    S = int(ck.meta["size"])
    acc = {k: ([], []) for k in ("own @ S", "own mirrored @ S", "stage @ S", "stage @ R", "oracle @ S",
                                 "body prior")}
    secs = []
    views_s = NormalDataset(people, S).fixed_views(yaws, fitted=fitted)
    views_r = NormalDataset(people, size_r).fixed_views(yaws, fitted=fitted)
    for vs, vr in zip(views_s, views_r):
        ms = vs["mask"][0] > 0
        gfs, gbs = vs["target_front"].transpose(1, 2, 0), vs["target_back"].transpose(1, 2, 0)
        f, b = run_network(model, vs["input"][None])
        acc["own @ S"][0].append(angular_error_deg(f[0], gfs, ms))
        acc["own @ S"][1].append(angular_error_deg(b[0], gbs, ms))
        f, b = run_network_mirrored(model, vs["input"][None])
        acc["own mirrored @ S"][0].append(angular_error_deg(f[0], gfs, ms))
        acc["own mirrored @ S"][1].append(angular_error_deg(b[0], gbs, ms))
        bf, bb = (np.ascontiguousarray(vs["input"][c:c + 3].transpose(1, 2, 0)) for c in (3, 6))
        pf, pb = predict_normals(vs["image"], ms, bf, bb, str(ck_path))
        acc["stage @ S"][0].append(angular_error_deg(pf, gfs, ms))
        acc["stage @ S"][1].append(angular_error_deg(pb, gbs, ms))
        mr = vr["mask"][0] > 0
        gfr, gbr = vr["target_front"].transpose(1, 2, 0), vr["target_back"].transpose(1, 2, 0)
        bf, bb = (np.ascontiguousarray(vr["input"][c:c + 3].transpose(1, 2, 0)) for c in (3, 6))
        t = time.perf_counter()
        pf, pb = predict_normals(vr["image"], mr, bf, bb, str(ck_path))
        secs.append(time.perf_counter() - t)
        acc["stage @ R"][0].append(angular_error_deg(pf, gfr, mr))
        acc["stage @ R"][1].append(angular_error_deg(pb, gbr, mr))
        if size_r % S == 0:
            lf = _fill(_resize_normals(gfs, size_r), 1.0)
            lb = _fill(_resize_normals(gbs, size_r), -1.0)
            acc["oracle @ S"][0].append(angular_error_deg(lf, gfr, mr))
            acc["oracle @ S"][1].append(angular_error_deg(lb, gbr, mr))
        acc["body prior"][0].append(angular_error_deg(_fill(bf, 1.0), gfr, mr))
        acc["body prior"][1].append(angular_error_deg(_fill(bb, -1.0), gbr, mr))
    rows = []
    for method, (fr, bk) in acc.items():
        if not fr:
            continue
        rows.append({"checkpoint": ck_path.name, "S": S, "held_out": f"{set_name} ({len(people)} x {len(yaws)} views)",
                     "method": method.replace("R", str(size_r)) if method.endswith("@ R") else method,
                     "front_deg": float(np.mean(fr)), "back_deg": float(np.mean(bk)),
                     "front_median_deg": float(np.median(fr)), "back_median_deg": float(np.median(bk)),
                     "s_per_view": float(np.mean(secs)) if method == "stage @ R" else None})
    own, stage = rows[1], rows[2]
    stage["loss_vs_own_deg"] = max(stage["front_deg"] - own["front_deg"], stage["back_deg"] - own["back_deg"])
    return rows


def domain_picture(path: Path, gen: Path | None, size: int = 256) -> Path:
    """PNG: for two bundled people, ``prepare``'s image.png beside training views of the same
    person (the default-light view, then 3 augmented ones), and 4 generated training people:
    the check that the network trains on the image domain the pipeline feeds it."""
    import dataclasses

    from pipeline.io import read_png, write_png
    from stages.normals.dataset import Augment, NormalDataset, Person, people_from_spec
    from stages.prepare.stage import PrepareParams
    from stages.prepare.stage import run as run_prepare
    from data.adapters import open_dataset
    from pipeline.stage import Inputs

    rows = []
    samples = {s.name: s for s in open_dataset("synthetic").samples()}
    people = {p.name: p for p in people_from_spec("synthetic")}
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("p00_skirt", "p03_across"):
            out = Path(tmp) / name
            out.mkdir()
            run_prepare(Inputs(samples[name], {}), dataclasses.replace(PrepareParams(), resolution=size), out)
            prep = read_png(out / "image.png")[..., :3]
            ds = NormalDataset([people[name]], size, Augment())
            fixed = ds.fixed_views((0.0,))[0]["image"]
            aug = [ds.random_sample(0, np.random.default_rng(k))["image"] for k in range(3)]
            rows.append(np.concatenate([prep, fixed] + aug, axis=1))
    if gen is not None and gen.is_dir():
        names = sorted(p.stem for p in gen.glob("gen_*.ply") if not p.stem.endswith("_body"))[:5]
        ppl = [Person(n, str(gen / f"{n}.ply"), str(gen / f"{n}_body.ply")) for n in names]
        ds = NormalDataset(ppl, size, Augment())
        rows.append(np.concatenate([ds.random_sample(i, np.random.default_rng(i))["image"] for i in range(len(ppl))],
                                   axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    write_png(path, np.concatenate(rows, axis=0))
    return path


def held_out_generated(ck_path: Path, gen: Path) -> list:
    """The generated people of ``gen`` named in the checkpoint's ``val_people`` (never trained on)."""
    from stages.normals.checkpoint import load_checkpoint
    from stages.normals.dataset import Person

    ck = load_checkpoint(ck_path)
    names = [n for n in ck.meta.get("val_people", []) if (gen / f"{n}.ply").is_file()]
    return [Person(n, str(gen / f"{n}.ply"), str(gen / f"{n}_body.ply")) for n in names]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--old", default=OLD_DEFAULT, help="checkpoint path or REV:PATH in git")
    ap.add_argument("--new", default="", help="'' = the shipped checkpoint")
    ap.add_argument("--gen", default="cache/train_people2", help="folder of the generated people")
    ap.add_argument("--size", type=int, default=512, help="the stage's resolution R")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default="normals", help="bench/results/<JSON>.json")
    ap.add_argument("--fitted", default="", help="folder of fitted bodies <name>_body.ply: also score with them")
    ap.add_argument("--domain-picture", default="", help="only write this PNG (prepare's images beside training views)")
    a = ap.parse_args(argv)
    if a.domain_picture:
        print(domain_picture(Path(a.domain_picture), Path(a.gen)))
        return 0
    import torch

    from stages.normals.dataset import people_from_spec
    from stages.normals.infer import default_checkpoint

    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        new = Path(a.new) if a.new else default_checkpoint()
        old = resolve(a.old, Path(tmp))
        sets = [("8 bundled synthetic", people_from_spec("synthetic"), False)]    # (name, people, fitted)
        gen = held_out_generated(new, Path(a.gen)) if Path(a.gen).is_dir() else []
        if gen:
            sets.insert(0, (f"{len(gen)} generated held out", gen, False))
        else:
            print(f"no generated held-out people in {a.gen} (python -m stages.normals.train generate ...): "
                  "scoring the bundled people only")
        if a.fitted:
            from stages.normals.dataset import attach_fitted

            for name, people, _ in list(sets):
                withfit, n = attach_fitted(people, a.fitted)
                if n == len(people):
                    sets.append((f"{name}, fitted bodies, front view", withfit, True))
                else:
                    print(f"{name}: {n} of {len(people)} people have a fit in {a.fitted}; not scored with fits")
        rows = []
        for ck in (old, new):
            for name, people, fit in sets:     # the fits are of the front view, as of a photo
                rows += score(ck, people, name, a.size, fitted=fit, yaws=(0.0,) if fit else YAWS)
    cols = ("checkpoint", "S", "held_out", "method", "front_deg", "back_deg", "front_median_deg",
            "back_median_deg", "loss_vs_own_deg", "s_per_view")
    print_table(rows, cols, title=f"normal network: mean angular error inside the mask (deg), stage at {a.size}^2")
    print(write_results(a.json, rows, {"old": a.old, "new": str(new), "size": a.size, "fitted": a.fitted}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
