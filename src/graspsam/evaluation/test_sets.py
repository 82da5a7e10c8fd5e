"""Test sets named in a YAML file, each saying which samples are Base and which New.

``graspsam eval --data FILE.yaml`` and the bundled model's recipe (``scripts/default_model.py
eval``) read the same ``test_sets`` mapping, so both score the same samples in the same order with
the same prompts::

    test_sets:
      single: {format: jacquard, base: data_sim/test_single_base, new: data_sim/test_single_new}
      clutter: {format: grasp-anything, root: data_sim/test_clutter}

A set with ``base`` and ``new`` folders uses each folder whole (objects of the training pool in one,
held-out objects in the other). A set with one ``root`` holds both kinds of object: every key of its
seen list is Base (the ``trainval`` keys, then the ``base`` keys) and every unseen key New. That
differs from ``--data FORMAT:ROOT`` on purpose: there ``base`` is the benchmark's Base *test* split,
the last 10 % of the seen keys, because the first 90 % are its training set. Relative folders are
taken from the working directory, as everywhere else on the command line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

SET_KEYS = ("format", "base", "new", "root")


def read_test_sets(path: str | Path) -> dict[str, dict[str, Any]]:
    """The ``test_sets`` mapping of a YAML file, checked; a ``ValueError`` names what is wrong."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"test-set file {path} does not exist")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"test-set file {path} is not valid YAML: {exc}") from None
    sets = doc.get("test_sets") if isinstance(doc, dict) else None
    if not isinstance(sets, dict) or not sets:
        raise ValueError(
            f"{path} has no 'test_sets' mapping (name -> {{format, base, new}} or {{format, root}})"
        )
    for name, spec in sets.items():
        if not isinstance(spec, dict) or "format" not in spec:
            raise ValueError(f"{path}: test set {name!r} must be a mapping with a 'format'")
        unknown = sorted(set(spec) - set(SET_KEYS))
        if unknown:
            raise ValueError(f"{path}: test set {name!r} has unknown keys {unknown}; allowed: {SET_KEYS}")
        folders = ("base" in spec, "new" in spec, "root" in spec)
        if folders not in ((True, True, False), (False, False, True)):
            raise ValueError(f"{path}: test set {name!r} needs either 'base' and 'new' folders or one 'root'")
    return {str(name): dict(spec) for name, spec in sets.items()}


def build_test_set(spec: dict[str, Any], depth: str | None = None) -> dict[str, Any]:
    """``{"base": dataset, "new": dataset}`` of one test set (:func:`read_test_sets`); ``depth`` goes to
    the loaders (``"perfect"`` for the simulator's rendered depth)."""
    from torch.utils.data import ConcatDataset

    from graspsam.data import build_dataset

    fmt = spec["format"]
    if "root" not in spec:
        return {"base": build_dataset(fmt, spec["base"], split="all", depth=depth),
                "new": build_dataset(fmt, spec["new"], split="all", depth=depth)}
    root = spec["root"]
    seen = ConcatDataset([build_dataset(fmt, root, split="trainval", depth=depth),
                          build_dataset(fmt, root, split="base", depth=depth)])
    return {"base": seen, "new": build_dataset(fmt, root, split="new", depth=depth)}
