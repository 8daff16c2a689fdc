"""``python -m pipeline ...``: see :mod:`pipeline.cli`.

Before numpy is imported, BLAS/OpenMP threads are limited to cores // jobs (``-j``), so
parallel tasks do not oversubscribe the machine (an explicit OMP_NUM_THREADS wins).
"""
import os
import sys


def _threads_per_task(argv: list[str]) -> int:
    jobs = 1
    for i, a in enumerate(argv):
        if a in ("-j", "--jobs") and i + 1 < len(argv) and argv[i + 1].isdigit():
            jobs = int(argv[i + 1])
        elif a.startswith("-j") and a[2:].isdigit():
            jobs = int(a[2:])
        elif a.startswith("--jobs=") and a[7:].isdigit():
            jobs = int(a[7:])
    return max(1, (os.cpu_count() or 1) // max(1, jobs))


_n = str(_threads_per_task(sys.argv[1:]))
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, _n)

from .cli import main  # noqa: E402

sys.exit(main())
