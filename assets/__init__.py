"""The project's data files: the MJCF city and robot, the shipped ConvAE and its card.

Resolved through `importlib.resources`, so the same call finds them in a checkout, an
editable install and an installed wheel (wheels install unzipped: these are real files).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def path(*parts: str) -> Path:
    """Filesystem path of `assets/<parts...>` (it may not exist; callers say what is missing)."""
    return Path(str(files(__name__).joinpath(*parts)))
