"""The one error type of the data package: bad or missing dataset files."""

from __future__ import annotations

from pathlib import Path


class DatasetError(ValueError):
    """A dataset folder or file that cannot be used. The message names the file (or folder) at fault.

    ``path`` is that file, so callers such as ``graspsam data check`` can report it per sample.
    """

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        if path is not None and str(path) not in message:
            message = f"{path}: {message}"
        super().__init__(message)
