"""One validated configuration: ``params.yaml``, a typed and frozen section per stage.

::

    depth:            # section = stage name
      k: 2.0          # field of the stage's frozen params dataclass
      solver: amg

Unknown sections and unknown keys are errors, values are checked against the field types, and
``--set depth.k=3`` overrides (the value is parsed as YAML) are applied on top. A params file
that is named must exist (no path = all defaults). A params dataclass may check its values in
``__post_init__``; a ValueError, TypeError or ConfigError raised there becomes a ConfigError
naming the file (and the ``--set`` overrides) and the stage section, before any task runs.
"""
from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import yaml

from .errors import ConfigError
from .stage import Stage


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp`` (int, float, str, bool, tuple, Literal,
    Optional) and return it in canonical form; raise ConfigError otherwise."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: expected one of {list(args)}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: got {value!r}")
    if origin in (tuple, list, Sequence) or tp in (tuple, list):
        if isinstance(value, str):      # "ours" or "ours,linear" (handy with --set)
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if args and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if args:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(args, value)))
        return tuple(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):      # YAML 1.1 reads "1e-5" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported parameter type {tp!r}")


def make_params(stage: Stage, section: Mapping[str, Any] | None, source: str = "params.yaml",
                overridden: Sequence[str] = ()) -> Any:
    """Build the frozen params object of ``stage`` from its config section.

    ``overridden`` names the keys that came from ``--set`` (the messages say so). Raises
    ConfigError for an unknown key, a wrong type, or a value the dataclass's ``__post_init__``
    refuses (ValueError, TypeError or ConfigError), naming ``source`` and the section.
    """
    section = dict(section or {})
    hints = typing.get_type_hints(stage.params)
    fields = {f.name: f for f in dataclasses.fields(stage.params)}
    unknown = sorted(set(section) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(stage.name + '.' + u for u in unknown)}; "
                          f"{stage.name} has {', '.join(sorted(fields)) or 'no parameters'}")
    kwargs = {k: _coerce(v, hints[k], f"--set {stage.name}.{k}" if k in overridden else f"{source}: {stage.name}.{k}")
              for k, v in section.items()}
    try:
        return stage.params(**kwargs)
    except (TypeError, ValueError, ConfigError) as exc:
        label = source + (f" with --set {', '.join(stage.name + '.' + k for k in overridden)}" if overridden else "")
        raise ConfigError(f"{label}: {stage.name}: {exc}") from None


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"normals.resolution=256"`` -> ("normals", "resolution", 256)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"--set expects STAGE.KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    section, name = key.split(".", 1)
    try:
        value = yaml.safe_load(raw) if raw != "" else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text!r}: value is not valid YAML ({exc})") from None
    return section.strip(), name.strip(), value


def _read_params_file(path: Path) -> dict[str, Any]:
    """The mapping in a params YAML file; ConfigError naming the file otherwise."""
    if not path.exists():
        raise ConfigError(f"{path}: params file not found (--params must name an existing YAML file)")
    if not path.is_file():
        raise ConfigError(f"{path}: expected a params YAML file, got a folder")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the params file ({exc})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of stage sections, got {type(raw).__name__}")
    return raw


def load_config(stages: Mapping[str, Stage], path: str | Path | None = None,
                overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Read the params file ``path`` (None = all defaults; a path that does not exist is an
    error), apply ``--set`` overrides, validate every section.

    Returns
    -------
    dict stage name -> frozen params object, for every registered stage.
    """
    raw: dict[str, Any] = _read_params_file(Path(path)) if path is not None else {}
    src = str(path) if path is not None else "<defaults>"
    unknown = sorted(set(raw) - set(stages))
    if unknown:
        raise ConfigError(f"{src}: unknown section(s) {unknown}; stages are {list(stages)}")
    for n, sec in raw.items():
        if sec is not None and not isinstance(sec, dict):
            raise ConfigError(f"{src}: section {n!r} must be a mapping of keys, got {sec!r}")
    overridden: dict[str, list[str]] = {}
    for ov in overrides:
        section, name, value = parse_override(ov)
        if section not in stages:
            raise ConfigError(f"--set {ov}: unknown stage {section!r}; stages are {list(stages)}")
        if raw.get(section) is None:
            raw[section] = {}
        raw[section][name] = value
        if name not in overridden.setdefault(section, []):
            overridden[section].append(name)
    return {n: make_params(s, raw.get(n), src, overridden.get(n, ())) for n, s in stages.items()}


def params_dict(params: Any) -> dict[str, Any]:
    """Params object -> plain JSON-able dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(params)))


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def write_defaults(stages: Mapping[str, Stage]) -> str:
    """The text of a ``params.yaml`` holding every stage's defaults (documentation aid)."""
    out = {n: params_dict(s.params()) for n, s in stages.items()}
    head = ("# One section per stage; every key is a field of that stage's params dataclass (see its\n"
            "# docstring). Unknown keys are errors. Override on the command line with --set STAGE.KEY=VALUE.\n"
            "# Generated with the defaults by `python -m pipeline params > params.yaml`.\n")
    return head + yaml.safe_dump(out, sort_keys=False)
