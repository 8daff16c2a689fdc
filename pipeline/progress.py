"""A dependency-free progress bar over tasks (stderr; one line per event when not a terminal)."""
from __future__ import annotations

import sys
import time
from typing import Any


class Progress:
    """Counts finished tasks out of ``total`` and shows the running ones."""

    def __init__(self, total: int, stream: Any = None, width: int = 28):
        self.total = max(total, 1)
        self.stream = stream or sys.stderr
        self.width = width
        self.t0 = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, plan: Any, task: Any) -> None:
        tasks = [t for t in plan.tasks.values() if not t.fresh]
        finished = sum(t.state in ("done", "cached", "failed", "skipped") for t in tasks)
        failed = sum(t.state in ("failed", "skipped") for t in tasks)
        running = [t.id for t in tasks if t.state == "running"]
        frac = finished / self.total
        fill = int(round(frac * self.width))
        bar = "#" * fill + "-" * (self.width - fill)
        el = time.perf_counter() - self.t0
        line = f"[{bar}] {finished}/{self.total} {el:6.1f}s" + (f" {failed} failed" if failed else "")
        if self.tty:
            now = (" | " + ", ".join(running[:3])) if running else ""
            self.stream.write("\r\x1b[K" + line + now[:60])
        elif task is not None and task.state in ("done", "cached", "failed", "skipped"):
            extra = f" ({task.error})" if task.error else ""
            self.stream.write(f"{line}  {task.state} {task.id} {task.wall_s:.1f}s{extra}\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
