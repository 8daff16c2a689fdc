"""Compiled kernels of the project: a C file built on first use, cached, loaded by ctypes.

A kernel's C source ships with its package. On first use it is compiled with the system C
compiler (``$CC``, else ``cc``) into ``$SPECTRAL_HUMAN_NATIVE_DIR`` (default
``$XDG_CACHE_HOME/spectral-human/native``, i.e. ``~/.cache/...``), under a name that hashes the
source, the flags and the compiler's version, so an edit or another compiler builds anew. The
library is written to a temporary file and renamed into place, so parallel processes never load
a half-written one. Without a working compiler :func:`load_library` returns None and says why
once (``warnings``); the caller then uses its Python version of the kernel.

Used by :mod:`stages.depth.native` (Jacobi-PCG), :mod:`stages.evaluate.distance`
(point-to-triangle distances), the Embree cast of :mod:`stages.common.render`, and through
:func:`bind` (the library's functions with their signatures, once per process) by
:mod:`stages.common.intersect`, :mod:`stages.complete.laplacian`, :mod:`stages.complete.factor`
and :mod:`stages.depth.system` (the IRLS assembly).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
import warnings
from pathlib import Path

FLAGS = ("-O3", "-ffp-contract=off", "-fPIC", "-shared", "-pthread")


def cache_dir() -> Path:
    """Where built libraries go: ``$SPECTRAL_HUMAN_NATIVE_DIR`` or ``$XDG_CACHE_HOME/spectral-human/native``."""
    env = os.environ.get("SPECTRAL_HUMAN_NATIVE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "spectral-human" / "native"


def _compiler_version(cc: str) -> str:
    out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30, check=True)
    return out.stdout.splitlines()[0] if out.stdout else ""


def build_library(source: Path, flags: tuple[str, ...] = FLAGS, directory: Path | None = None,
                  libs: tuple[str, ...] = ()) -> Path:
    """Compile ``source`` into a shared library (if not cached) and return its path; raises RuntimeError.

    ``libs``: linker arguments placed after the source (``-L...``, ``-l:...``, ``-Wl,-rpath,...``).
    """
    source = Path(source)
    cc = os.environ.get("CC", "cc")
    try:
        version = _compiler_version(cc)
    except (OSError, subprocess.SubprocessError) as e:
        raise RuntimeError(f"no C compiler {cc!r} ({e})") from e
    src = source.read_bytes()
    directory = Path(directory) if directory is not None else cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha256(src + repr((tuple(flags), tuple(libs), version)).encode()).hexdigest()[:16]
    lib = directory / f"{source.stem}-{key}.so"
    if lib.is_file():
        return lib
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".build-", suffix=".so")
    os.close(fd)
    try:
        res = subprocess.run([cc, *flags, "-o", tmp, str(source), *libs, "-lm"], capture_output=True, text=True,
                             timeout=120)
        if res.returncode != 0:
            raise RuntimeError(f"compiling {source} with {cc} {' '.join(flags)} failed: {res.stderr.strip()[-600:]}")
        os.replace(tmp, lib)
        return lib
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_library(source: Path, what: str, flags: tuple[str, ...] = FLAGS, libs: tuple[str, ...] = (),
                 stacklevel: int = 3):
    """The ctypes library built from ``source``, or None with one ``RuntimeWarning`` naming ``what``."""
    try:
        return ctypes.CDLL(str(build_library(source, flags, libs=libs)))
    except (RuntimeError, OSError) as e:
        warnings.warn(f"compiled {what} unavailable, using the Python loop: {e}", RuntimeWarning, stacklevel=stacklevel)
        return None


_BOUND: dict = {}


def bind(source: Path, what: str, signatures: dict) -> tuple | None:
    """The functions ``signatures`` names (name -> (argtypes, restype)) of the library built from
    ``source``, in that order, with their ctypes signatures set; None (one warning, from
    :func:`load_library`) where it cannot be built. Loaded once per process and source."""
    key = str(source)
    if key not in _BOUND:
        lib = load_library(source, what, stacklevel=4)   # the warning names the kernel's caller
        fns = None
        if lib is not None:
            fns = []
            for name, (argtypes, restype) in signatures.items():
                fn = getattr(lib, name)
                fn.argtypes, fn.restype = list(argtypes), restype
                fns.append(fn)
            fns = tuple(fns)
        _BOUND[key] = fns
    return _BOUND[key]


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:                      # not on Linux
        return os.cpu_count() or 1


def task_threads(unset: int | None = None) -> int:
    """Threads for a compiled kernel: ``OMP_NUM_THREADS`` when it is a positive integer (the
    runner sets it per parallel task: cores // jobs), else ``unset`` (None: every usable core);
    never more than the usable cores."""
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    t = int(env) if env.isdigit() and int(env) > 0 else (usable_cores() if unset is None else int(unset))
    return max(1, min(t, usable_cores()))
