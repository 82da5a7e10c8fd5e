"""Writing reports: every command that reports takes ``--json OUT`` the same way ('-' = stdout)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays, paths and dataclass-like objects into plain JSON types."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "to_dict"):
        return to_jsonable(obj.to_dict())
    return obj


def write_json(obj: Any, out: str | Path | None) -> None:
    """Write ``obj`` as indented JSON to ``out``; ``'-'`` means standard output, ``None`` does nothing."""
    if out is None:
        return
    text = json.dumps(to_jsonable(obj), indent=2, allow_nan=False)
    if str(out) == "-":
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
        return
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write then rename so a crash never leaves a half-written report behind.
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text + "\n")
    tmp.replace(path)
