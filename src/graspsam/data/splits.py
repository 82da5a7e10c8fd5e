"""The Base/New (seen/unseen) protocol, with the split lists shipped as package data.

The lists (``graspsam/data/splits/<dataset>/{seen,unseen}.txt``, one key per line) are those the
Grasp-Anything benchmark published as pickles and GraspSAM reuses, converted to text. Keys are
``<view>_<object>`` for Jacquard and ``<image-sha256>_<object-index>`` for Grasp-Anything.

How a split name maps to keys (always computed on the *whole* list, sorted, so membership never
depends on which files a user has downloaded or on file-system order):

* ``trainval`` — the first ``floor(0.9 N)`` sorted Base keys: the official training set
  (3,844 Jacquard / 13,580 Grasp-Anything keys).
* ``val`` — the last 5% (rounded, at least 1) of ``trainval``, for checkpoint selection;
  ``train`` — ``trainval`` without ``val``. The official code validates on its test split; we keep
  the test split untouched and carve validation out of the training keys instead.
* ``base`` — the remaining ``N - floor(0.9 N)`` sorted Base keys: the Base test set
  (428 Jacquard / 1,509 Grasp-Anything), where the paper's "seen" numbers are measured.
* ``new`` — every New key (374 / 8,009), sorted.
* ``all`` — every sample found on disk, no filtering (cross-dataset evaluation, Cornell, OCID).

Sorting: Jacquard keys by (object, view) — the order of GraspSAM's sorted file paths inside one
archive folder, so its 90/10 cut falls between objects as theirs does; Grasp-Anything keys by
(image, object index).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path

from graspsam.data.errors import DatasetError
from graspsam.data.io import load_plain_pickle, read_text

SPLIT_NAMES = ("train", "val", "trainval", "base", "new", "all")
TRAIN_FRACTION = 0.9
VAL_FRACTION = 0.05
PACKAGED = ("jacquard", "grasp_anything")


def jacquard_sort_key(key: str) -> tuple:
    view, _, obj = key.partition("_")
    return (obj, int(view) if view.isdigit() else view)


def index_sort_key(key: str) -> tuple:
    """``<stem>_<int>`` keys: stem first, then the integer index (so ``_10`` sorts after ``_9``)."""
    stem, _, idx = key.rpartition("_")
    return (stem, int(idx) if idx.isdigit() else idx)


def read_key_list(path: str | Path) -> list[str]:
    """A list of keys from a text file (one per line) or a Grasp-Anything ``.obj`` pickle (read safely)."""
    path = Path(path)
    if path.suffix in (".obj", ".pkl", ".pickle"):
        obj = load_plain_pickle(path)
        if not isinstance(obj, (list, tuple)) or not all(isinstance(k, str) for k in obj):
            raise DatasetError(f"{path} must hold a list of strings, found {type(obj).__name__}", path)
        return list(obj)
    return [line.strip() for line in read_text(path).splitlines() if line.strip()]


def packaged_split(dataset: str, name: str) -> list[str]:
    """The shipped ``seen`` or ``unseen`` list of ``dataset`` ('jacquard' or 'grasp_anything')."""
    if dataset not in PACKAGED or name not in ("seen", "unseen"):
        raise ValueError(f"no packaged split {dataset}/{name}; have {PACKAGED} x (seen, unseen)")
    text = resources.files("graspsam.data").joinpath("splits", dataset, f"{name}.txt").read_text()
    return [line.strip() for line in text.splitlines() if line.strip()]


def find_split_files(root: Path, split_dir: str | Path | None) -> tuple[Path, Path] | None:
    """User split lists: ``split_dir`` if given, else ``<root>/splits/{seen,unseen}.txt`` if present."""
    cand = [Path(split_dir)] if split_dir is not None else [root / "splits", root / "split"]
    for d in cand:
        for ext in (".txt", ".obj"):
            seen, unseen = d / f"seen{ext}", d / f"unseen{ext}"
            if seen.is_file() and unseen.is_file():
                return seen, unseen
        if split_dir is not None:
            raise DatasetError(f"split folder {d} must contain seen.txt and unseen.txt", d)
    return None


def partition(
    seen: Sequence[str],
    unseen: Sequence[str],
    sort_key: Callable[[str], tuple] = index_sort_key,
    train_fraction: float = TRAIN_FRACTION,
    val_fraction: float = VAL_FRACTION,
) -> dict[str, list[str]]:
    """All named key lists (see the module docstring) from the Base (seen) and New (unseen) lists."""
    overlap = set(seen) & set(unseen)
    if overlap:
        raise DatasetError(f"{len(overlap)} keys are in both seen and unseen, e.g. {sorted(overlap)[0]!r}")
    base = sorted(set(seen), key=sort_key)
    cut = math.floor(train_fraction * len(base))
    trainval = base[:cut]
    n_val = max(1, round(val_fraction * len(trainval))) if len(trainval) > 1 else 0
    return {
        "trainval": trainval,
        "train": trainval[: len(trainval) - n_val],
        "val": trainval[len(trainval) - n_val :],
        "base": base[cut:],
        "new": sorted(set(unseen), key=sort_key),
    }


class SplitIndex:
    """Key lookups for one dataset's partition: which named split a key is in, and its Base/New side."""

    def __init__(self, parts: dict[str, list[str]]) -> None:
        self.parts = parts
        self._sets = {name: set(keys) for name, keys in parts.items()}

    @classmethod
    def for_dataset(
        cls, packaged: str, root: Path, split_dir: str | Path | None, sort_key: Callable[[str], tuple]
    ) -> SplitIndex:
        files = find_split_files(root, split_dir)
        if files is None:
            seen, unseen = packaged_split(packaged, "seen"), packaged_split(packaged, "unseen")
        else:
            seen, unseen = read_key_list(files[0]), read_key_list(files[1])
        return cls(partition(seen, unseen, sort_key))

    def side(self, key: str) -> str | None:
        if key in self._sets["trainval"] or key in self._sets["base"]:
            return "base"
        if key in self._sets["new"]:
            return "new"
        return None

    def order(self, split: str) -> dict[str, int]:
        """Position of each key in the named split's sorted list."""
        return {k: i for i, k in enumerate(self.parts[split])}
