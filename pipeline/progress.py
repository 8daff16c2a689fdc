"""A dependency-free progress bar over tasks, with an estimate of the time left (stderr).

On a terminal one line is redrawn in place::

    [########--------------------] 9/28   61.0s ETA 2m10s | depth/p03, stitch/p02

Elsewhere (a pipe, a log file) one line is written per finished task, and while tasks run a
status line every ``status_every`` seconds, so a long task is never silent::

    [########--------------------] 9/28   61.0s ETA 2m10s  running complete/p01 45s, depth/p03 3s

The estimate (:func:`eta_seconds`) takes the mean wall time of the tasks of each stage that
finished in this run (the mean over every finished task for a stage with none yet), sums it
over the tasks still to run, less what the running ones have already spent, and divides by the
number of tasks seen running at once.
"""
from __future__ import annotations

import sys
import time
from typing import Any, Callable, Sequence

FINISHED = ("done", "cached", "failed", "skipped")
STATUS_EVERY_S = 5.0


def eta_seconds(tasks: Sequence[Any], now: float, parallel: int) -> float | None:
    """Seconds until every task of ``tasks`` has ended, or None before any task has finished.

    Parameters
    ----------
    tasks : sequence of Task
        The stale tasks of the run; each has ``stage``, ``state``, ``wall_s`` and ``started``
        (``time.perf_counter()`` when it started).
    now : float
        ``time.perf_counter()`` now.
    parallel : int
        How many tasks run at once (>= 1).

    Returns
    -------
    float or None
        0 when nothing is left to run.
    """
    walls = [(t.stage, float(t.wall_s)) for t in tasks if t.state == "done"]
    if not walls:
        return None
    overall = sum(w for _, w in walls) / len(walls)
    per_stage: dict[str, list[float]] = {}
    for stage, w in walls:
        per_stage.setdefault(stage, []).append(w)
    mean = {s: sum(w) / len(w) for s, w in per_stage.items()}
    left = 0.0
    for t in tasks:
        if t.state == "pending":
            left += mean.get(t.stage, overall)
        elif t.state == "running":
            left += max(0.0, mean.get(t.stage, overall) - (now - float(t.started)))
    return left / max(1, int(parallel))


def format_duration(seconds: float) -> str:
    """``"42s"``, ``"2m05s"``, ``"1h03m"``."""
    s = int(round(max(0.0, seconds)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class Progress:
    """Counts finished tasks out of ``total``, shows the running ones and the time left.

    Parameters
    ----------
    total : int
        Number of tasks the run will execute.
    stream : file-like or None
        Where to write (default ``sys.stderr``); a terminal gets the redrawn bar.
    width : int
        Characters of the bar.
    status_every : float
        When ``stream`` is not a terminal: seconds between status lines while tasks run
        (0 or less: none, only one line per finished task).
    clock : callable
        ``time.perf_counter`` (a test passes its own).

    Executors call :meth:`update` with the task that changed state, and with ``None`` from
    time to time while tasks run (:data:`pipeline.executor.TICK_S`).
    """

    def __init__(self, total: int, stream: Any = None, width: int = 28, status_every: float = STATUS_EVERY_S,
                 clock: Callable[[], float] = time.perf_counter):
        self.total = max(total, 1)
        self.stream = stream or sys.stderr
        self.width = width
        self.status_every = float(status_every)
        self.clock = clock
        self.t0 = clock()
        self.last_line = self.t0
        self.parallel = 1
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def line(self, plan: Any) -> tuple[str, list[Any]]:
        """(the bar with counts, elapsed time and ETA; the running tasks)."""
        tasks = [t for t in plan.tasks.values() if not t.fresh]
        now = self.clock()
        finished = sum(t.state in FINISHED for t in tasks)
        failed = sum(t.state in ("failed", "skipped") for t in tasks)
        running = [t for t in tasks if t.state == "running"]
        self.parallel = max(self.parallel, len(running))
        fill = int(round(finished / self.total * self.width))
        bar = "#" * fill + "-" * (self.width - fill)
        eta = eta_seconds(tasks, now, self.parallel) if finished < len(tasks) else None
        text = (f"[{bar}] {finished}/{self.total} {now - self.t0:6.1f}s"
                + (f" ETA {format_duration(eta)}" if eta is not None else "")
                + (f" {failed} failed" if failed else ""))
        return text, running

    def update(self, plan: Any, task: Any) -> None:
        text, running = self.line(plan)
        now = self.clock()
        if self.tty:
            names = (" | " + ", ".join(t.id for t in running[:3])) if running else ""
            self.stream.write("\r\x1b[K" + text + names[:60])
        elif task is not None and task.state in FINISHED:
            extra = f" ({task.error})" if task.error else ""
            self.stream.write(f"{text}  {task.state} {task.id} {task.wall_s:.1f}s{extra}\n")
            self.last_line = now
        elif task is None and running and self.status_every > 0 and now - self.last_line >= self.status_every:
            busy = ", ".join(f"{t.id} {format_duration(now - float(t.started))}" for t in running[:4])
            more = f" and {len(running) - 4} more" if len(running) > 4 else ""
            self.stream.write(f"{text}  running {busy}{more}\n")
            self.last_line = now
        else:
            return
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
