"""``python -m pipeline ...``: see :mod:`pipeline.cli`.

Before numpy is imported, BLAS/OpenMP threads are limited to cores // jobs (``-j``), so
parallel tasks do not oversubscribe the machine (an explicit OMP_NUM_THREADS wins), and OpenMP's
waiting threads sleep instead of spinning (``OMP_WAIT_POLICY=PASSIVE`` unless set): with another
process on the second core, the normal network's two-thread forward took 1.86 s spinning against
0.51 s passive (0.54 s on one thread; 2-core machine, load 2).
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


def thread_defaults(argv: list[str]) -> dict[str, str]:
    """The environment defaults of a run with these arguments (set only where not given)."""
    n = str(_threads_per_task(argv))
    return {"OMP_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OMP_WAIT_POLICY": "PASSIVE"}


for _var, _value in thread_defaults(sys.argv[1:]).items():
    os.environ.setdefault(_var, _value)

if __name__ == "__main__":
    from .cli import main

    sys.exit(main())
