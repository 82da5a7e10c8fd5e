"""The folder for files the package derives and keeps between runs (simulator textures and objects)."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """``$GRASPSAM_CACHE``, else ``$XDG_CACHE_HOME/graspsam``, else ``~/.cache/graspsam``."""
    root = os.environ.get("GRASPSAM_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "graspsam")
    return Path(root)
