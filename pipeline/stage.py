"""Stage declaration and the stage registry.

A stage is a thin I/O wrapper around pure kernels. It declares its name, the stages it reads,
a frozen dataclass of parameters (one section of ``params.yaml``), the files it writes, and a
``run(inputs, params, out_dir)`` function. The runner, never the stage, chooses every path::

    @stage(name="depth", after=("normals",), params=DepthParams,
           outputs=("depth_front.exr", "depth_back.exr", "log.json"))
    def run(inputs: Inputs, params: DepthParams, out: Path) -> None:
        normals = inputs["normals"]            # Path of the upstream artifact folder
        ...                                    # read, call kernels, write into ``out``

``out`` is a private temporary folder: the runner renames it into the cache when ``run``
returns, so a stage may write its files in any order and never leaves half an artifact.
"""
from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from .errors import ConfigError

# The order of the pipeline; a stage module missing from the tree is simply not registered.
STAGE_MODULES = (
    "stages.prepare.stage",
    "stages.body.stage",
    "stages.normals.stage",
    "stages.depth.stage",
    "stages.stitch.stage",
    "stages.interpolate.stage",
    "stages.complete.stage",
    "stages.evaluate.stage",
)


@dataclass(frozen=True)
class Sample:
    """One sample of a dataset, as an adapter describes it.

    Attributes
    ----------
    dataset : str
        The dataset spec it came from (``synthetic``, ``meshes:/path``, ...).
    name : str
        The sample id, unique within the dataset; safe as a file name.
    files : Mapping[str, str]
        Role -> absolute path of the raw files the sample is made from (``scan``, ``body``,
        ``image``, ``mask``, ``normal_front``, ...). Their content is part of the cache key of
        ``prepare``.
    extra : Mapping[str, Any]
        Adapter-specific, JSON-serialisable settings (e.g. the view angle); part of the key.
    """

    dataset: str
    name: str
    files: Mapping[str, str] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Inputs:
    """What a stage's ``run`` receives besides its params.

    ``inputs["normals"]`` is the read-only artifact folder of the upstream stage ``normals``.
    """

    sample: Sample
    dirs: Mapping[str, Path]

    def __getitem__(self, stage_name: str) -> Path:
        try:
            return self.dirs[stage_name]
        except KeyError:
            raise KeyError(f"stage input {stage_name!r} not declared; have {sorted(self.dirs)}") from None


@dataclass(frozen=True)
class Stage:
    """A declared stage. See the module docstring."""

    name: str
    after: tuple[str, ...]
    params: type
    outputs: tuple[str, ...]
    run: Callable[[Inputs, Any, Path], None]
    module: str
    package: str
    description: str = ""
    preload: Callable[[Any], tuple[str, ...]] | None = None

    def modules_to_preload(self, params: Any) -> tuple[str, ...]:
        """Heavy modules a task of this stage imports with these params (``preload``), which the
        local executor imports in its own process while other tasks run, so that the task's
        forked process finds them loaded (torch: ~1 s per task)."""
        return tuple(self.preload(params)) if self.preload is not None else ()


_REGISTRY: dict[str, Stage] = {}


def stage(*, name: str, after: tuple[str, ...] = (), params: type, outputs: tuple[str, ...],
          description: str = "", preload: Callable[[Any], tuple[str, ...]] | None = None) -> Callable:
    """Declare a stage; decorates its ``run(inputs, params, out_dir)`` function. ``preload(params)``,
    a module-level function (a stage travels by pickle to Dask workers), names modules its tasks
    import that the runner may import ahead (:meth:`Stage.modules_to_preload`)."""
    if not dataclasses.is_dataclass(params) or not params.__dataclass_params__.frozen:
        raise TypeError(f"stage {name!r}: params must be a frozen dataclass, got {params!r}")

    def register(fn: Callable) -> Callable:
        module = fn.__module__
        package = module.rsplit(".", 1)[0]
        doc = description or (fn.__doc__ or "").strip().splitlines()[0:1]
        _REGISTRY[name] = Stage(name=name, after=tuple(after), params=params, outputs=tuple(outputs),
                                run=fn, module=module, package=package,
                                description=doc if isinstance(doc, str) else "".join(doc), preload=preload)
        return fn

    return register


def load_stages(modules: tuple[str, ...] | None = None) -> dict[str, Stage]:
    """Import the stage modules (default :data:`STAGE_MODULES`, or ``$SPECTRAL_STAGES``, a
    comma-separated list) present in the tree and return their stages in pipeline order."""
    import os

    if modules is None:
        env = os.environ.get("SPECTRAL_STAGES")
        modules = tuple(m.strip() for m in env.split(",") if m.strip()) if env else STAGE_MODULES
    for mod in modules:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name is None or not mod.startswith(exc.name):
                raise
    mods = set(modules)
    chosen = [st for st in _REGISTRY.values() if st.module in mods]
    chosen.sort(key=lambda st: modules.index(st.module))
    stages = {st.name: st for st in chosen}
    for s in stages.values():
        missing = [a for a in s.after if a not in stages]
        if missing:
            raise ConfigError(f"stage {s.name!r} reads {missing}, which are not registered")
    return stages


def upstream_closure(stages: Mapping[str, Stage], name: str) -> list[str]:
    """``name`` and every stage it depends on, in pipeline order."""
    need: set[str] = set()
    todo = [name]
    while todo:
        n = todo.pop()
        if n not in need:
            need.add(n)
            todo.extend(stages[n].after)
    return [n for n in stages if n in need]
