"""Content-addressed cache keys (DESIGN §1).

key = sha256 over the canonical JSON of::

    {"stage": name, "cache_version": CACHE_VERSION,
     "code": hash of the stage package's files + the project modules they import (transitively),
     "params": the stage's params, with file-valued params keyed by the file's content,
     "inputs": {upstream stage: its key},             # or, for a root stage,
     "sample": {"name", "extra", "files": {role: sha256 of the file}}}

Staleness comes from the key only, never from "the file exists".
"""
from __future__ import annotations

import ast
import hashlib
import sys
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator, Mapping

from . import CACHE_VERSION
from .config import canonical_json, params_dict
from .stage import Sample, Stage

ROOT = Path(__file__).resolve().parent.parent
PROJECT_PACKAGES = ("pipeline", "stages", "data")
_SKIP_DIRS = {"__pycache__", "weights_tmp"}


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


@lru_cache(maxsize=None)
def _file_digest(path: str, mtime_ns: int, size: int) -> str:
    return sha256_file(path)


def file_digest(path: str | Path) -> str:
    """sha256 of a file, memoised on (path, mtime, size) within a process."""
    st = Path(path).stat()
    return _file_digest(str(Path(path).resolve()), st.st_mtime_ns, st.st_size)


def _module_file(mod: str) -> Path | None:
    """The source file of a project module name, or None when it is not the project's."""
    if mod.split(".")[0] not in PROJECT_PACKAGES:
        return None
    p = ROOT.joinpath(*mod.split("."))
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    return None


def _imports_of(path: Path, module: str) -> set[str]:
    """Absolute names of every module ``path`` imports (anywhere in the file, lazy imports too),
    memoised on (path, mtime, size) within a process: every stage's closure shares most files."""
    st = path.stat()
    return set(_parsed_imports(str(path), module, st.st_mtime_ns, st.st_size))


def _statements(nodes: list) -> Iterator[ast.stmt]:
    """Every statement of a module, nested ones included (function, class, if, try, with, for,
    while and match bodies): an import is a statement, so the expressions (most of the tree) need
    no visit."""
    stack = list(nodes)
    while stack:
        node = stack.pop()
        yield node
        for field in ("body", "orelse", "finalbody", "handlers", "cases"):
            sub = getattr(node, field, None)
            if isinstance(sub, list):
                stack.extend(sub)


@lru_cache(maxsize=None)
def _parsed_imports(file: str, module: str, mtime_ns: int, size: int) -> frozenset[str]:
    path = Path(file)
    try:
        tree = ast.parse(path.read_text(), str(path))
    except SyntaxError:
        return frozenset()
    is_pkg = path.name == "__init__.py"
    package = module if is_pkg else module.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in _statements(tree.body):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            out.add(prefix)
            out.update(f"{prefix}.{a.name}" for a in node.names)  # `from pkg import module`
    # a module's parent packages are imported too
    for name in list(out):
        parts = name.split(".")
        out.update(".".join(parts[:i]) for i in range(1, len(parts)))
    return frozenset(out)


def code_files(stage: Stage) -> list[Path]:
    """Every file whose content defines the stage: its package folder (all files, weights
    included) and, transitively, the project modules imported from it."""
    pkg_dir = Path(sys.modules[stage.module].__file__).resolve().parent
    files: set[Path] = set()
    todo: list[tuple[Path, str]] = []
    for p in sorted(pkg_dir.rglob("*")):
        if p.is_file() and not (set(p.relative_to(pkg_dir).parts) & _SKIP_DIRS) and p.suffix != ".pyc":
            files.add(p)
            if p.suffix == ".py":
                rel = p.relative_to(pkg_dir).with_suffix("")
                parts = stage.package.split(".") + list(rel.parts)
                todo.append((p, ".".join(parts[:-1] if rel.name == "__init__" else parts)))
    seen_mods: set[str] = set()
    while todo:
        path, mod = todo.pop()
        for name in _imports_of(path, mod):
            if name in seen_mods:
                continue
            seen_mods.add(name)
            f = _module_file(name)
            if f is not None and f not in files:
                files.add(f)
                rel = f.relative_to(ROOT).with_suffix("")
                todo.append((f, ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)))
    return sorted(files)


def _label(f: Path) -> str:
    try:
        return str(f.relative_to(ROOT))
    except ValueError:
        return f.name


def code_hash(stage: Stage) -> str:
    h = hashlib.sha256()
    for f in code_files(stage):
        h.update(_label(f).encode())
        h.update(b"\0")
        h.update(file_digest(f).encode())
    return h.hexdigest()


def params_for_key(params: Any) -> dict[str, Any]:
    """Params as a dict, with every string param that names an existing file replaced by
    ``{"file": value, "sha256": ...}`` so that a changed checkpoint makes the stage stale."""
    d = params_dict(params)
    for k, v in d.items():
        if isinstance(v, str) and v and Path(v).is_file():
            d[k] = {"file": v, "sha256": file_digest(v)}
    return d


def sample_part(sample: Sample) -> dict[str, Any]:
    return {"name": sample.name, "extra": dict(sample.extra),
            "files": {role: file_digest(p) if Path(p).is_file() else f"missing:{p}"
                      for role, p in sorted(sample.files.items())}}


def key_parts(stage: Stage, params: Any, input_keys: Mapping[str, str], sample: Sample,
              code: str | None = None) -> dict[str, Any]:
    parts: dict[str, Any] = {"stage": stage.name, "cache_version": CACHE_VERSION,
                             "code": code or code_hash(stage), "params": params_for_key(params),
                             "inputs": dict(sorted(input_keys.items()))}
    if not stage.after:
        parts["sample"] = sample_part(sample)
    return parts


def make_key(parts: Mapping[str, Any]) -> str:
    return hashlib.sha256(canonical_json(parts).encode()).hexdigest()[:32]
