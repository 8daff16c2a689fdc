"""Train, evaluate and export the normal network (paper §3.2, eq. 1-2); also generate people.

    python -m stages.normals.train [train] --data synthetic --out cache/normals_train/run \\
        [--steps 3000 --batch 4 --size 128 --ngf 16 --n-down 3 --n-blocks 6 --vgg VGG19.pth --gan]
    python -m stages.normals.train train --out DIR --resume          # continue DIR/last.pt
    python -m stages.normals.train generate --count 40 --out cache/train_people [--seed 1000]
    python -m stages.normals.train evaluate --checkpoint CK --data meshes:cache/val_people
    python -m stages.normals.train export --checkpoint DIR/last.pt --out stages/normals/weights/normals_512.pt

A training run folder holds ``config.json``, ``log.csv`` (one row per ``--log-every`` steps,
validation errors every ``--ckpt-every``), ``grids/step_XXXXXX.png`` (rows = samples; columns =
image, body front, body back, predicted front, predicted back, true front, true back) and
``last.pt`` (generator + optimiser + discriminator + torch RNG + step). The batch of step t is
a function of (seed, t) only (:meth:`NormalDataset.batch`), so ``--resume`` continues at the
saved step with the saved optimiser state and sees the same data: a resumed run ends with the
same weights as an uninterrupted one.

Held-out people: the last ``--n-val`` people (by name) of ``--data`` are not trained on, or all
people of ``--val-data`` when given.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SUBCOMMANDS = ("train", "generate", "fits", "evaluate", "export")
LOG_FIELDS = ("step", "seconds", "loss", "l_normal", "l_perceptual", "l_mask", "l_adv", "l_fm", "l_disc",
              "body_silhouette_l1", "val_front_deg", "val_back_deg")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (written to ``config.json`` and the checkpoint)."""

    data: str = "synthetic"
    out: str = "cache/normals_train/run"
    val_data: str = ""
    n_val: int = 1
    size: int = 128
    ngf: int = 16
    n_down: int = 3
    n_blocks: int = 6
    prior_skip: bool = True
    batch: int = 4
    steps: int = 3000
    lr: float = 2e-4
    lr_final: float = 0.1          # cosine decay to lr * lr_final
    seed: int = 0
    yaw_deg: float = 180.0
    vgg: str = ""
    gan: bool = True               # pix2pixHD's LSGAN + feature matching (eq. 2's perceptual stand-in without VGG)
    w_normal: float = 1.0
    w_perceptual: float = 1.0
    w_mask: float = 1.0
    w_adv: float = 1.0
    w_fm: float = 10.0
    log_every: int = 10
    grid_every: int = 200
    ckpt_every: int = 200
    val_yaws: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    threads: int = 0               # 0 = torch's default
    device: str = "auto"
    precision: str = "auto"        # auto: fp16 autocast on CUDA, bf16 on a CPU with AVX512-BF16/AMX, else fp32
    workers: int = 0               # processes rendering batches ahead (0 = in the training process)
    prefetch: int = 4              # batches rendered ahead per worker
    init: str = ""                 # start from this checkpoint's weights (same network; a fresh optimiser,
                                   # step 0): fine-tuning a shipped (exported) checkpoint, which has no optimiser;
                                   # with local_ngf > 0 it may also be a global generator, whose weights fill the
                                   # enhancer's global half
    local_ngf: int = 0             # > 0: pix2pixHD's local enhancer at ``size``, the global generator at size / 2
    local_blocks: int = 3
    freeze_global: bool = True     # with local_ngf > 0: train the local branch only (the global half stays as --init)
    fitted: str = ""               # folder of fitted bodies <name>_body.ply (``fits``): priors a photo would get
    fitted_mix: float = 0.0        # probability a training view of a person with a fitted body uses it


def _progress(step: int, total: int, t0: float, start: int, msg: str) -> None:
    done = step - start
    rate = done / max(time.time() - t0, 1e-9)
    eta = (total - step) / rate if rate > 0 else float("inf")
    frac = step / max(total, 1)
    bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
    line = f"[{bar}] {step}/{total} {msg} {rate:.2f} it/s ETA {eta / 60:.1f} min"
    if sys.stderr.isatty():
        sys.stderr.write("\r" + line + ("\n" if step >= total else ""))
    else:
        sys.stderr.write(line + "\n")
    sys.stderr.flush()


def normals_rgb(n: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) normals -> (H, W, 3) uint8 preview, (n + 1) / 2, black outside ``mask``."""
    img = np.clip((n + 1) * 127.5 + 0.5, 0, 255).astype(np.uint8)
    img[~mask] = 0
    return img


def grid_image(batch: dict[str, np.ndarray], front: np.ndarray, back: np.ndarray, rows: int = 4) -> np.ndarray:
    """PNG grid: per sample image | body f | body b | pred f | pred b | true f | true b."""
    out = []
    for i in range(min(rows, len(front))):
        m = batch["mask"][i, 0] > 0
        x = batch["input"][i]
        body = lambda c: normals_rgb(x[c:c + 3].transpose(1, 2, 0), np.abs(x[c:c + 3]).sum(0) > 0)  # noqa: E731
        cols = [batch["image"][i], body(3), body(6), normals_rgb(front[i], m), normals_rgb(back[i], m),
                normals_rgb(batch["target_front"][i].transpose(1, 2, 0), m),
                normals_rgb(batch["target_back"][i].transpose(1, 2, 0), m)]
        out.append(np.concatenate(cols, axis=1))
    return np.concatenate(out, axis=0)


def _people(cfg: TrainConfig):
    """(train, val) people; the training people get their fitted bodies when ``cfg.fitted`` is set
    (validation keeps the true bodies, so its error stays comparable across runs)."""
    from .dataset import attach_fitted, people_from_spec, split_people

    people = people_from_spec(cfg.data)
    if cfg.val_data:
        train, val = people, people_from_spec(cfg.val_data)
    else:
        train, val = split_people(people, min(cfg.n_val, len(people) - 1))
    if cfg.fitted:
        train, _ = attach_fitted(train, cfg.fitted)
    return train, val


def _device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def resolve_precision(name: str, device) -> str:
    """'fp32', 'bf16' or 'fp16' for a ``--precision`` value on ``device``.

    ``auto`` picks fp16 autocast on CUDA (with a gradient scaler) and bf16 autocast on a CPU whose
    oneDNN has native bf16 (AVX512-BF16 / AMX: measured 2.5x faster per step here), else fp32.
    """
    import torch

    if name not in ("auto", "fp32", "bf16", "fp16"):
        raise ValueError(f"precision must be auto, fp32, bf16 or fp16, got {name!r}")
    if name != "auto":
        if name == "fp16" and device.type != "cuda":
            raise ValueError("precision fp16 needs a CUDA device; use bf16 or fp32 on the CPU")
        return name
    if device.type == "cuda":
        return "fp16"
    try:
        ok = bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        ok = False
    return "bf16" if ok else "fp32"


class _Prefetcher:
    """Batches ``ds.batch(step, ...)`` rendered ahead by worker processes, in step order.

    Each batch depends on (seed, step) only, so the workers give exactly what the training
    process would render itself; at most ``workers * depth`` batches wait in memory.
    """

    def __init__(self, people, size: int, augment, batch: int, seed: int, workers: int, depth: int):
        import multiprocessing as mp
        from collections import deque

        self.batch_size, self.seed = batch, seed
        self.pool = mp.get_context("spawn").Pool(workers, initializer=_worker_init, initargs=(people, size, augment))
        self.window = max(1, workers * depth)
        self.pending: "deque" = deque()
        self.next_step = None

    def get(self, step: int) -> dict:
        if self.next_step != step:          # first call or a jump: restart the window
            self.pending.clear()
            self.next_step = step
        while len(self.pending) < self.window:
            self.pending.append(self.pool.apply_async(_worker_batch, (self.next_step, self.batch_size, self.seed)))
            self.next_step += 1
        return self.pending.popleft().get()

    def close(self) -> None:
        self.pool.terminate()
        self.pool.join()


_WORKER_DS = None


def _worker_init(people, size, augment) -> None:
    global _WORKER_DS
    import torch

    from .dataset import NormalDataset

    torch.set_num_threads(1)
    _WORKER_DS = NormalDataset(people, size, augment)


def _worker_batch(step: int, batch: int, seed: int) -> dict:
    return _WORKER_DS.batch(step, batch, seed)


def _lr_at(cfg: TrainConfig, step: int) -> float:
    c = 0.5 * (1 + math.cos(math.pi * min(step, cfg.steps) / max(cfg.steps, 1)))
    return cfg.lr * (cfg.lr_final + (1 - cfg.lr_final) * c)


def train(cfg: TrainConfig, resume: bool = False, people: tuple | None = None, quiet: bool = False,
          until: int | None = None) -> Path:
    """Run (or continue) a training run; returns the path of ``last.pt``.

    ``people`` = (train list, val list) of :class:`Person` or :class:`MeshPair` overrides ``cfg.data``
    (tests pass in-memory meshes). ``until`` stops (with a checkpoint) at that step, as an
    interruption would; the learning-rate schedule still follows ``cfg.steps``.
    """
    import torch

    from pipeline.io import write_json, write_png

    from .checkpoint import load_checkpoint, save_checkpoint
    from .dataset import Augment, NormalDataset
    from .infer import run_network
    from .losses import (LossWeights, VGGPerceptual, angular_error_deg, feature_matching, generator_loss,
                         load_vgg19_features, lsgan_loss)
    from .network import MultiscaleDiscriminator, NetConfig, build_generator, count_parameters

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "grids").mkdir(exist_ok=True)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    dev = _device(cfg.device)

    train_people, val_people = people if people is not None else _people(cfg)
    augment = Augment(yaw_deg=cfg.yaw_deg, fitted_mix=cfg.fitted_mix)
    ds = NormalDataset(train_people, cfg.size, augment)
    val_views = NormalDataset(val_people, cfg.size).fixed_views(cfg.val_yaws) if val_people else []

    torch.manual_seed(cfg.seed)
    net = build_generator(NetConfig(ngf=cfg.ngf, n_down=cfg.n_down, n_blocks=cfg.n_blocks, prior_skip=cfg.prior_skip,
                                    local_ngf=cfg.local_ngf, local_blocks=cfg.local_blocks)).to(dev)
    if cfg.local_ngf and cfg.freeze_global:
        net.global_.requires_grad_(False)
    opt = torch.optim.Adam([q for q in net.parameters() if q.requires_grad], lr=cfg.lr, betas=(0.5, 0.999))
    disc = opt_d = None
    if cfg.gan:
        disc = MultiscaleDiscriminator().to(dev)
        opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.lr, betas=(0.5, 0.999))
    vgg = None
    perceptual = "off: no VGG-19 weights given (--vgg PATH), L_per left out of eq. (2)"
    if cfg.vgg:
        vgg = VGGPerceptual(load_vgg19_features(cfg.vgg)).to(dev)
        perceptual = f"on: VGG-19 weights from {cfg.vgg}"
    weights = LossWeights(cfg.w_normal, cfg.w_perceptual, cfg.w_mask, cfg.w_adv, cfg.w_fm)

    step, elapsed, cpu_elapsed = 0, 0.0, 0.0
    ck_path = out / "last.pt"
    if cfg.init and not resume:
        ick = load_checkpoint(cfg.init)
        target = net
        if cfg.local_ngf and ick.config == net.global_.config:
            target = net.global_                                  # a global generator fills the enhancer's global half
        if ick.config != target.config:
            from pipeline.errors import InputError
            raise InputError(cfg.init, f"checkpoint network {ick.config} differs from the run's {net.config}"
                                       + (f" and from its global half {net.global_.config}" if cfg.local_ngf else ""))
        target.load_state_dict(ick.build("cpu").state_dict())    # float16 weights come back as float32
        say(f"initialised {'the global half ' if target is not net else ''}from {cfg.init} (its step {ick.step}); "
            f"a fresh optimiser at step 0")
    if resume:
        ck = load_checkpoint(ck_path)
        if ck.config != net.config:
            from pipeline.errors import InputError
            raise InputError(ck_path, f"checkpoint network {ck.config} differs from the run's {net.config}")
        net.load_state_dict(ck.model)
        if ck.optimizer is not None:
            opt.load_state_dict(ck.optimizer)
        if disc is not None and ck.disc is not None:
            disc.load_state_dict(ck.disc)
            opt_d.load_state_dict(ck.disc_optimizer)
        if ck.torch_rng is not None:
            torch.set_rng_state(ck.torch_rng)
        step, elapsed = ck.step, float(ck.meta.get("train_seconds", 0.0))
        cpu_elapsed = float(ck.meta.get("train_cpu_seconds", 0.0))
        say(f"resumed {ck_path} at step {step}")
    precision = resolve_precision(cfg.precision, dev)
    amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
    scaler = torch.amp.GradScaler("cuda") if precision == "fp16" else None
    scaler_d = torch.amp.GradScaler("cuda") if precision == "fp16" and disc is not None else None
    net = net.to(memory_format=torch.channels_last)
    if disc is not None:
        disc = disc.to(memory_format=torch.channels_last)
    say(f"normals network: {count_parameters(net):,} trained parameters, {len(ds)} training / {len(val_people)} held-out "
        f"people, {cfg.size}^2, device {dev}, {torch.get_num_threads()} threads, precision {precision}, "
        f"GAN {'on' if disc is not None else 'off'}, {cfg.workers} render workers")
    say(f"perceptual loss {perceptual}")
    if cfg.fitted:
        n_fit = sum(1 for p in train_people if getattr(p, "fitted", ""))
        say(f"fitted bodies from {cfg.fitted}: {n_fit} of {len(train_people)} training people have one; each of "
            f"their views uses it as the prior with probability {cfg.fitted_mix:g}")
    write_json(out / "config.json", {**asdict(cfg), "perceptual": perceptual})

    log_path = out / "log.csv"
    rows = []
    if resume and log_path.is_file():
        with open(log_path) as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
    with open(log_path, "w", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)

    def meta() -> dict[str, Any]:
        return {"size": cfg.size, "data": cfg.data, "train_people": [getattr(p, "name", "?") for p in train_people],
                "val_people": [getattr(p, "name", "?") for p in val_people], "seed": cfg.seed,
                "perceptual": perceptual, "vgg": cfg.vgg or None, "gan": cfg.gan, "train_config": json.dumps(asdict(cfg)),
                "train_seconds": elapsed + (time.time() - t0),
                "train_cpu_seconds": cpu_elapsed + (time.process_time() - c0), "device": str(dev), "threads": torch.get_num_threads(),
                "precision": precision, "batch": cfg.batch, "steps": cfg.steps,
                "torch": torch.__version__, "machine": platform.processor() or platform.machine()}

    def validate() -> tuple[float, float]:
        if not val_views:
            return float("nan"), float("nan")
        net.eval()
        ef, eb = [], []
        for v in val_views:
            f, b = run_network(net, v["input"][None])
            m = v["mask"][0] > 0
            ef.append(angular_error_deg(f[0], v["target_front"].transpose(1, 2, 0), m))
            eb.append(angular_error_deg(b[0], v["target_back"].transpose(1, 2, 0), m))
        net.train()
        return float(np.mean(ef)), float(np.mean(eb))

    t0, c0 = time.time(), time.process_time()
    t_start = step
    net.train()
    acc: dict[str, list[float]] = {}
    stop = cfg.steps if until is None else min(until, cfg.steps)
    fetch = None
    if cfg.workers > 0:
        fetch = _Prefetcher(train_people, cfg.size, augment, cfg.batch, cfg.seed,
                            cfg.workers, cfg.prefetch)

    def autocast():
        return torch.autocast(dev.type, dtype=amp_dtype, enabled=amp_dtype is not None)

    def backward_step(loss_, optimiser, sc) -> None:
        optimiser.zero_grad(set_to_none=True)
        if sc is None:
            loss_.backward()
            optimiser.step()
        else:
            sc.scale(loss_).backward()
            sc.step(optimiser)
            sc.update()

    try:
        while step < stop:
            for g in opt.param_groups:
                g["lr"] = _lr_at(cfg, step)
            b = fetch.get(step) if fetch is not None else ds.batch(step, cfg.batch, cfg.seed)
            tb = {k: torch.from_numpy(v).to(dev) for k, v in b.items() if k != "image"}
            tb["input"] = tb["input"].contiguous(memory_format=torch.channels_last)
            with autocast():
                o = net(tb["input"])
            o = {k: v.float() for k, v in o.items()}      # the losses in fp32 whatever the autocast
            loss, parts = generator_loss(o, tb, weights, vgg)
            if disc is not None:
                m = tb["mask"]
                fake = torch.cat([tb["input"], o["front"] * m, o["back"] * m], 1)
                real = torch.cat([tb["input"], tb["target_front"], tb["target_back"]], 1)
                with autocast():
                    pf, pr = disc(fake), disc(real)
                pf = [[t.float() for t in d] for d in pf]
                pr = [[t.float() for t in d] for d in pr]
                l_adv, l_fm = lsgan_loss(pf, True), feature_matching(pf, pr)
                loss = loss + weights.adversarial * l_adv + weights.feature_matching * l_fm
                parts.update(l_adv=float(l_adv.detach()), l_fm=float(l_fm.detach()))
            backward_step(loss, opt, scaler)
            if disc is not None:
                for g in opt_d.param_groups:
                    g["lr"] = _lr_at(cfg, step)
                with autocast():
                    df, dr = disc(fake.detach()), disc(real)
                l_d = 0.5 * (lsgan_loss([[t.float() for t in d] for d in df], False)
                             + lsgan_loss([[t.float() for t in d] for d in dr], True))
                backward_step(l_d, opt_d, scaler_d)
                parts["l_disc"] = float(l_d.detach())
            step += 1
            parts["loss"] = float(loss.detach())
            for k, v in parts.items():
                acc.setdefault(k, []).append(v)
            row: dict[str, Any] | None = None
            if step % cfg.log_every == 0 or step == cfg.steps:
                row = {"step": step, "seconds": round(elapsed + time.time() - t0, 2)}
                row.update({k: f"{np.mean(v):.6g}" for k, v in acc.items()})
                acc = {}
                if not quiet:
                    _progress(step, cfg.steps, t0, t_start, f"loss {row['loss']}")
            if step % cfg.grid_every == 0 or step == cfg.steps:
                with torch.no_grad():
                    gf = o["front"].permute(0, 2, 3, 1).detach().cpu().numpy()
                    gb = o["back"].permute(0, 2, 3, 1).detach().cpu().numpy()
                write_png(out / "grids" / f"step_{step:06d}.png", grid_image(b, gf, gb))
                if val_views:
                    vb = {k: np.stack([v[k] for v in val_views[:4]]) for k in ("input", "mask", "target_front",
                                                                              "target_back", "image")}
                    vf, vbk = run_network(net, vb["input"])
                    write_png(out / "grids" / f"val_{step:06d}.png", grid_image(vb, vf, vbk))
            if step % cfg.ckpt_every == 0 or step == stop:
                ef, eb = validate()
                row = row or {"step": step, "seconds": round(elapsed + time.time() - t0, 2)}
                row.update(val_front_deg=f"{ef:.4f}", val_back_deg=f"{eb:.4f}")
                save_checkpoint(ck_path, net, step=step, optimizer=opt, disc=disc, disc_optimizer=opt_d,
                                meta={**meta(), "val_front_deg": ef, "val_back_deg": eb})
                say(f"step {step}: held-out angular error front {ef:.2f} deg, back {eb:.2f} deg; saved {ck_path}")
            if row is not None:
                with open(log_path, "a", newline="") as f:
                    csv.DictWriter(f, LOG_FIELDS).writerow(row)
    finally:
        if fetch is not None:
            fetch.close()
    return ck_path


# --------------------------------------------------------------------------- generate
def generate(count: int, out: str | Path, seed: int = 1000, quiet: bool = False, variety: bool = True) -> list[Path]:
    """Write ``count`` synthetic-style people (``<name>.ply`` + ``<name>_body.ply``) into ``out``.

    Uses ``data.synthetic.generate`` (the anny body model: ~55 s to build once). People already
    in ``out`` are kept (the command can be rerun to add more, or to resume). Seeds start at
    ``seed``, far from the bundled people's, so generated people never coincide with the
    bundled test people. ``variety`` draws :func:`data.synthetic.generate.training_spec` (more
    poses, shorts, random colours, patterns and skin tones); without it the bundled people's
    :func:`random_spec`. A seed whose garments fail to form a closed solid is skipped and
    listed in ``out/failed.json``.
    """
    from data.synthetic import generate as gen
    from pipeline.io import write_json, write_ply

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = None
    paths, failed = [], {}
    fail_p = out / "failed.json"
    if fail_p.is_file():
        failed = json.loads(fail_p.read_text())
    for k in range(count):
        s = seed + k
        name = f"gen_{s:05d}"
        scan_p, body_p = out / f"{name}.ply", out / f"{name}_body.ply"
        if scan_p.is_file() and body_p.is_file():
            paths.append(scan_p)
            continue
        if str(s) in failed:
            continue
        model = model or gen.build_model()
        t = time.time()
        spec = gen.training_spec(s) if variety else None
        try:
            (V, F), (Vb, Fb), desc = gen.generate_person(model, s, spec)
            if not desc["clothed"]["watertight"] or desc["clothed"]["components"] != 1:
                raise ValueError(f"not one closed solid: {desc['clothed']}")
        except Exception as e:  # noqa: BLE001 - a failed random person is skipped, not fatal
            failed[str(s)] = f"{type(e).__name__}: {e}"
            write_json(fail_p, failed)
            if not quiet:
                print(f"[{k + 1}/{count}] {name}: skipped ({failed[str(s)][:120]})", flush=True)
            continue
        colors = desc.pop("colors", None)
        write_ply(body_p, Vb, Fb)   # body first: a scan without its body is not a person yet
        write_ply(scan_p, V, F, colors=None if colors is None else np.asarray(colors, np.uint8))
        write_json(out / f"{name}.json", {"seed": s, "description": desc})
        paths.append(scan_p)
        if not quiet:
            print(f"[{k + 1}/{count}] {name}: {len(V)} vertices, {desc['spec']['pose']}, "
                  f"{'+'.join(g['kind'] for g in desc['spec']['garments'])}, {time.time() - t:.1f} s", flush=True)
    return paths


# --------------------------------------------------------------------------- evaluate
def evaluate(checkpoint: str, data: str, size: int = 0, yaws: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0),
             people: list | None = None, include_trained: bool = False) -> list[dict[str, Any]]:
    """Mean angular error (degrees, inside the scan's mask) on held-out people, with baselines.

    Methods: ``network`` (through :func:`predict_normals`), ``body prior`` (the body's normal
    renders; pixels of the scan's mask the body does not cover get the view-facing normal
    (0, 0, +-1)), ``oracle`` (the ground truth itself: 0 by construction), and ``oracle @ S/2``
    (the ground truth rendered at half resolution and upsampled: the error of resolution alone).
    People listed in the checkpoint's ``train_people`` are left out unless ``include_trained``.
    """
    from pipeline.errors import InputError

    from .checkpoint import load_checkpoint
    from .dataset import NormalDataset, people_from_spec, render_sample, view_camera
    from .infer import _resize_normals, predict_normals
    from .losses import angular_error_deg

    ck = load_checkpoint(checkpoint)
    size = size or int(ck.meta.get("size", 128))
    if people is None:
        people = people_from_spec(data)
        if not include_trained:   # never score people the checkpoint was trained on
            trained = set(ck.meta.get("train_people", []))
            people = [p for p in people if p.name not in trained]
            if not people:
                raise InputError(data, "every person of this dataset was used to train the checkpoint "
                                       f"{checkpoint}; give held-out people (or --include-trained)")
    ds = NormalDataset(people, size)
    recs = {m: {"front": [], "back": [], "seconds": 0.0} for m in ("network", "body prior", "oracle", "oracle @ S/2")}
    for v in ds.fixed_views(yaws):
        m = v["mask"][0] > 0
        gf, gb = v["target_front"].transpose(1, 2, 0), v["target_back"].transpose(1, 2, 0)
        bf, bb = v["input"][3:6].transpose(1, 2, 0), v["input"][6:9].transpose(1, 2, 0)
        t = time.perf_counter()
        pf, pb = predict_normals(v["image"], m, np.ascontiguousarray(bf), np.ascontiguousarray(bb), checkpoint)
        recs["network"]["seconds"] += time.perf_counter() - t
        fill = lambda n, s: np.where((np.abs(n).sum(-1) > 0)[..., None], n, np.array([0, 0, s], np.float32))  # noqa
        pair = ds.pair(int(v["person"]))
        low = render_sample(pair, view_camera(pair, size // 2, float(v["yaw"])))
        lf = fill(_resize_normals(low["target_front"].transpose(1, 2, 0), size), 1.0)
        lb = fill(_resize_normals(low["target_back"].transpose(1, 2, 0), size), -1.0)
        for name, (f, b) in {"network": (pf, pb), "body prior": (fill(bf, 1.0), fill(bb, -1.0)),
                             "oracle": (gf, gb), "oracle @ S/2": (lf, lb)}.items():
            recs[name]["front"].append(angular_error_deg(f, gf, m))
            recs[name]["back"].append(angular_error_deg(b, gb, m))
    n_views = len(recs["network"]["front"])
    return [{"case": f"{data}: {len(people)} people x {len(yaws)} views @ {size}^2", "method": k,
             "front_deg": float(np.mean(r["front"])), "back_deg": float(np.mean(r["back"])),
             "front_median_deg": float(np.median(r["front"])), "back_median_deg": float(np.median(r["back"])),
             "seconds": r["seconds"] / max(n_views, 1)} for k, r in recs.items()]


def collect_fits(data: str, out: str, cache: str = "cache", jobs: int = 2) -> tuple[int, int]:
    """Fitted bodies for training: the pipeline's ``prepare`` and ``body`` stages on the scans of
    ``data`` (a ``<name>.ply`` + ``<name>_body.ply`` folder) *without* their bodies, so the body
    stage detects the person in prepare's render and fits the body model, as it does for a
    photo; each fit is copied to ``out/<name>_body.ply`` (in the scan's frame, like the true
    body). Resumes: the runner's cache keeps the fits done, and people already in ``out`` are
    skipped. Returns (people fitted now, people without a fit: the body stage failed on them).
    """
    import subprocess

    from .dataset import people_in_folder

    dst = Path(out)
    scans = dst / ".scans"              # the scans alone: a meshes: folder without _body files
    scans.mkdir(parents=True, exist_ok=True)
    todo = [p for p in people_in_folder(data) if not (dst / f"{p.name}_body.ply").is_file()]
    if not todo:
        return 0, 0
    for p in todo:
        link = scans / f"{p.name}.ply"
        if not link.exists():
            os.symlink(Path(p.scan).resolve(), link)
    spec = f"meshes:{scans}"
    subprocess.run([sys.executable, "-m", "pipeline", "run", spec, "--until", "body", "-j", str(jobs),
                    "--cache", cache], check=False)
    made = copy_fits(current_fits(spec, cache), {p.name for p in todo}, dst)
    return made, len(todo) - made


def current_fits(spec: str, cache: str) -> dict[str, Path]:
    """sample -> the ``body.ply`` the runner's plan holds for it now (the body stage's artifact at
    the current code and params; stale fits of earlier params in the same cache are not taken).

    Asks ``python -m pipeline manifest`` in a subprocess: importing the runner here would make
    it part of the normals stage's code (every file of the stage's package and what it imports
    defines the stage's cache key).
    """
    import json
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="fits-") as tmp:
        out = Path(tmp) / "body.json"
        subprocess.run([sys.executable, "-m", "pipeline", "manifest", spec, "body", str(out), "--cache", cache],
                       check=True, capture_output=True)
        manifest = json.loads(out.read_text())
    return {name: Path(m["path"]) / "body.ply" for name, m in manifest.items()
            if m.get("built") and (Path(m["path"]) / "body.ply").is_file()}


def copy_fits(fits: dict[str, Path], names: set[str], dst: Path) -> int:
    """Copy ``fits[name]`` of each name in ``names`` to ``dst/<name>_body.ply`` (written, then
    renamed: never a half-written fit); returns how many."""
    import shutil

    made = 0
    for name in sorted(names & set(fits)):
        part = dst / f".{name}_body.ply.part"
        shutil.copyfile(fits[name], part)
        os.replace(part, dst / f"{name}_body.ply")
        made += 1
    return made


def export(checkpoint: str, out: str, half: bool = True) -> Path:
    """Copy a checkpoint without optimiser, discriminator and RNG state (the shippable weights),
    float16 by default (``half``: the shipped file stays under 20 MB)."""
    from .checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(checkpoint)
    net = ck.build("cpu")
    return save_checkpoint(out, net, step=ck.step, meta={**ck.meta, "weights_dtype": "float16" if half else "float32"},
                           with_rng=False, half=half)


# --------------------------------------------------------------------------- CLI
def _train_parser(p: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    for f in TrainConfig.__dataclass_fields__.values():
        flag = "--" + f.name.replace("_", "-")
        default = getattr(d, f.name)
        if isinstance(default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default)
        elif isinstance(default, tuple):
            p.add_argument(flag, type=lambda s: tuple(float(x) for x in s.split(",")), default=default,
                           help="comma-separated")
        else:
            p.add_argument(flag, type=type(default), default=default)
    p.add_argument("--resume", action="store_true", help="continue OUT/last.pt (same step, optimiser, RNG)")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in SUBCOMMANDS + ("-h", "--help"):
        argv = ["train"] + argv
    ap = argparse.ArgumentParser(prog="python -m stages.normals.train", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    _train_parser(sub.add_parser("train", help="train (or --resume) a normal network"))
    g = sub.add_parser("generate", help="write more synthetic-style people (anny) for training")
    g.add_argument("--count", type=int, required=True)
    g.add_argument("--out", default="cache/train_people")
    g.add_argument("--seed", type=int, default=1000)
    g.add_argument("--variety", action=argparse.BooleanOptionalAction, default=True,
                   help="training_spec (more poses, shorts, colours, patterns); --no-variety: random_spec")
    f = sub.add_parser("fits", help="bodies fitted to renders of the training scans (--fitted of train)")
    f.add_argument("--data", required=True, help="folder of <name>.ply + <name>_body.ply")
    f.add_argument("--out", required=True, help="where <name>_body.ply fits go")
    f.add_argument("--cache", default="cache", help="the pipeline cache the fits run in")
    f.add_argument("-j", "--jobs", type=int, default=2)
    e = sub.add_parser("evaluate", help="angular error on held-out people vs body prior and oracle")
    e.add_argument("--checkpoint", default="", help="'' = the shipped checkpoint")
    e.add_argument("--data", default="synthetic")
    e.add_argument("--size", type=int, default=0, help="0 = the checkpoint's training size")
    e.add_argument("--yaws", type=lambda s: tuple(float(x) for x in s.split(",")), default=(0.0, 90.0, 180.0, 270.0))
    e.add_argument("--threads", type=int, default=0)
    e.add_argument("--include-trained", action="store_true", help="also score people the checkpoint trained on")
    e.add_argument("--json", default="", help="also write bench/results/<JSON>.json")
    x = sub.add_parser("export", help="strip optimiser state from a checkpoint")
    x.add_argument("--checkpoint", required=True)
    x.add_argument("--out", required=True)
    x.add_argument("--half", action=argparse.BooleanOptionalAction, default=True, help="float16 weights")
    a = ap.parse_args(argv)
    if a.cmd == "train":
        kw = {k: v for k, v in vars(a).items() if k in TrainConfig.__dataclass_fields__}
        train(TrainConfig(**kw), resume=a.resume)
    elif a.cmd == "generate":
        generate(a.count, a.out, a.seed, variety=a.variety)
    elif a.cmd == "fits":
        made, failed = collect_fits(a.data, a.out, a.cache, a.jobs)
        print(f"{made} fitted bodies written to {a.out}; {failed} people without a fit (see the body stage's logs)")
    elif a.cmd == "evaluate":
        import torch

        from bench.common import print_table, write_results
        from .infer import default_checkpoint

        if a.threads:
            torch.set_num_threads(a.threads)
        ck = a.checkpoint or str(default_checkpoint())
        recs = evaluate(ck, a.data, a.size, a.yaws, include_trained=a.include_trained)
        print_table(recs, ("case", "method", "front_deg", "back_deg", "front_median_deg", "back_median_deg",
                           "seconds"), title=f"mean angular error inside the mask, checkpoint {ck}")
        if a.json:
            write_results(a.json, recs, {"checkpoint": ck, "data": a.data})
    else:
        print(export(a.checkpoint, a.out, half=a.half))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())
