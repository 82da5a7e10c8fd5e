"""``build_dataset(format, root, split=...)``: the benchmark loaders by name."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from graspsam.data.base import GraspDataset

_FORMATS: dict[str, Callable[..., GraspDataset]] = {}


def register_format(name: str) -> Callable[[Callable[..., GraspDataset]], Callable[..., GraspDataset]]:
    def wrap(factory: Callable[..., GraspDataset]) -> Callable[..., GraspDataset]:
        if name in _FORMATS:
            raise ValueError(f"dataset format {name!r} is registered twice")
        _FORMATS[name] = factory
        return factory

    return wrap


def _builtin() -> None:
    if _FORMATS:
        return
    from graspsam.data.cornell import CornellDataset
    from graspsam.data.grasp_anything import GraspAnythingDataset, GraspAnythingPPDataset
    from graspsam.data.jacquard import JacquardDataset
    from graspsam.data.ocid import OCIDGraspDataset

    for cls in (
        JacquardDataset,
        GraspAnythingDataset,
        GraspAnythingPPDataset,
        CornellDataset,
        OCIDGraspDataset,
    ):
        _FORMATS[cls.format] = cls


def list_formats() -> list[str]:
    _builtin()
    return sorted(_FORMATS)


def build_dataset(format: str, root: str | Path, split: str = "all", **kwargs: Any) -> GraspDataset:
    """A dataset by format name: 'jacquard', 'grasp-anything', 'grasp-anything-pp', 'cornell', 'ocid'.

    ``split``: 'train', 'val', 'trainval', 'base' (Base test), 'new' or 'all' (see
    :mod:`graspsam.data.splits`). Other keyword arguments go to the loader (``depth=``,
    ``split_dir=``, ``image_dir=`` for Grasp-Anything++).
    """
    _builtin()
    name = format.lower().replace("_", "-")
    aliases = {
        "grasp-anything++": "grasp-anything-pp",
        "graspanything": "grasp-anything",
        "ocid-grasp": "ocid",
    }
    name = aliases.get(name, name)
    if name not in _FORMATS:
        raise ValueError(f"unknown dataset format {format!r}; choose from {', '.join(list_formats())}")
    return _FORMATS[name](root, split, **kwargs)
