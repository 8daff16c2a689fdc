"""Error types shared by every stage and the runner."""
from __future__ import annotations

from pathlib import Path


class PipelineError(Exception):
    """Base class of every error the pipeline reports to the user."""


class InputError(PipelineError):
    """Bad input data: names the offending file and says what is wrong with it.

    Parameters
    ----------
    path : str or Path
        The file (or folder) that is wrong.
    what : str
        What was expected and what came, e.g. ``"normal map must be (H, W, 3), got (512, 512)"``.
    """

    def __init__(self, path: str | Path, what: str):
        self.path = str(path)
        self.what = what
        super().__init__(f"{self.path}: {what}")


class ConfigError(PipelineError):
    """An invalid configuration: unknown key, wrong type, bad value."""
