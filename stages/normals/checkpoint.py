"""Checkpoints of the normal network: one ``.pt`` file, loaded with ``torch.load(weights_only=True)``.

Layout (only tensors, dicts, lists, str, int, float, bool, None, so the safe unpickler reads it)::

    {"format": "spectral-human/normals", "version": 1,
     "config": {ngf, n_down, n_blocks, prior_skip, max_channels,      # NetConfig (local_*: the
                local_ngf, local_blocks},                               #  local enhancer; may be absent)
     "model": generator state dict,
     "step": int,                                                      # optimiser steps done
     "optimizer": state dict | None, "disc": state dict | None, "disc_optimizer": ... | None,
     "torch_rng": ByteTensor | None,
     "meta": {...}}    # JSON-like: training size, data, seed, whether VGG was used, losses, time

Writes are atomic (temporary file + rename). Every failure to read -- missing file, not a torch
file, truncated, wrong format, tensors that do not fit the declared network -- raises
:class:`~pipeline.errors.InputError` naming the file.
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pipeline.errors import InputError

from .network import NetConfig, build_generator

FORMAT = "spectral-human/normals"
VERSION = 1


@dataclass(frozen=True)
class Checkpoint:
    """What :func:`load_checkpoint` read (state dicts on the CPU)."""

    path: str
    config: NetConfig
    model: dict[str, torch.Tensor]
    step: int = 0
    optimizer: dict[str, Any] | None = None
    disc: dict[str, torch.Tensor] | None = None
    disc_optimizer: dict[str, Any] | None = None
    torch_rng: torch.Tensor | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def build(self, device: str | torch.device = "cpu") -> nn.Module:
        """A generator of the stored shape (:func:`~stages.normals.network.build_generator`) with
        the stored weights, in eval mode.

        Raises
        ------
        InputError
            When the weights do not fit the declared network (a mismatched checkpoint).
        """
        net = build_generator(self.config)
        try:
            net.load_state_dict(self.model, strict=True)
        except RuntimeError as exc:
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            raise InputError(self.path, f"weights do not match the network it declares ({self.config}): "
                                        + " ".join(lines[:3])[:600]) from None
        return net.to(device).eval()


def save_checkpoint(path: str | Path, model: nn.Module, *, step: int = 0,
                    optimizer: torch.optim.Optimizer | None = None, disc: torch.nn.Module | None = None,
                    disc_optimizer: torch.optim.Optimizer | None = None, meta: dict[str, Any] | None = None,
                    with_rng: bool = True, half: bool = False) -> Path:
    """Write a checkpoint atomically. Tensors are moved to the CPU. Returns the path.

    ``half`` stores the generator's floating-point weights as float16 (half the file; they load
    back into the float32 network, within float16's 3 significant digits).
    """
    path = Path(path)
    cpu = lambda sd: _to_cpu(sd) if sd is not None else None  # noqa: E731
    weights = cpu(model.state_dict())
    if half:
        weights = {k: (v.half() if v.is_floating_point() else v) for k, v in weights.items()}
    obj = {
        "format": FORMAT, "version": VERSION,
        "config": model.config.to_dict(),
        "model": weights,
        "step": int(step),
        "optimizer": cpu(optimizer.state_dict()) if optimizer is not None else None,
        "disc": cpu(disc.state_dict()) if disc is not None else None,
        "disc_optimizer": cpu(disc_optimizer.state_dict()) if disc_optimizer is not None else None,
        "torch_rng": torch.get_rng_state() if with_rng else None,
        "meta": _plain(meta or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.chmod(tmp, 0o644)      # mkstemp makes 0600; a checkpoint is meant to be shared
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint` (safe unpickler, CPU tensors).

    Raises
    ------
    InputError
        Missing, unreadable, corrupt, or not a normals checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "normals checkpoint not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - every unpickling failure means a bad file
        raise InputError(path, f"not a readable normals checkpoint (corrupt or not a torch file: "
                               f"{type(exc).__name__}: {str(exc)[:200]})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise InputError(path, f"not a normals checkpoint: expected format {FORMAT!r}, got {got!r}")
    if obj.get("version") != VERSION:
        raise InputError(path, f"normals checkpoint version {obj.get('version')!r}; this code reads version {VERSION}")
    for key in ("config", "model"):
        if not isinstance(obj.get(key), dict):
            raise InputError(path, f"normals checkpoint lacks its {key!r} dict")
    try:
        config = NetConfig.from_dict(obj["config"])
    except (TypeError, ValueError) as exc:
        raise InputError(path, f"invalid network config in checkpoint: {exc}") from None
    return Checkpoint(path=str(path), config=config, model=obj["model"], step=int(obj.get("step", 0)),
                      optimizer=obj.get("optimizer"), disc=obj.get("disc"), disc_optimizer=obj.get("disc_optimizer"),
                      torch_rng=obj.get("torch_rng"), meta=dict(obj.get("meta") or {}))


def _plain(meta: dict[str, Any]) -> dict[str, Any]:
    """Metadata as plain JSON types (str / int / float / bool / None / list / dict), which the
    safe unpickler accepts; other objects (paths, versions, numpy scalars) become strings / numbers."""
    def conv(o: Any) -> Any:
        if isinstance(o, dict):
            return {str(k): conv(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [conv(v) for v in o]
        if isinstance(o, bool) or o is None:
            return o
        if isinstance(o, int) and type(o) is int:
            return o
        if isinstance(o, float) and type(o) is float:
            return o
        if hasattr(o, "item") and callable(o.item) and getattr(o, "ndim", 1) == 0:
            return conv(o.item())
        return str(o)
    return conv(meta)


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj
