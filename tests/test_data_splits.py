"""The packaged Base/New lists and the deterministic train/val/test carve-out."""

from __future__ import annotations

import pickle

import pytest

from graspsam.data.errors import DatasetError
from graspsam.data.splits import (
    index_sort_key,
    jacquard_sort_key,
    packaged_split,
    partition,
    read_key_list,
)


@pytest.mark.parametrize(
    "name, key, counts, sizes",
    [
        ("jacquard", jacquard_sort_key, (4272, 374), (3844, 428)),
        ("grasp_anything", index_sort_key, (15089, 8009), (13580, 1509)),
    ],
)
def test_packaged_lists_and_the_official_90_10_sizes(name, key, counts, sizes):
    seen, unseen = packaged_split(name, "seen"), packaged_split(name, "unseen")
    assert (len(seen), len(unseen)) == counts
    parts = partition(seen, unseen, key)
    assert (len(parts["trainval"]), len(parts["base"])) == sizes
    assert len(parts["new"]) == counts[1]
    assert parts["train"] + parts["val"] == parts["trainval"]
    assert 0 < len(parts["val"]) <= 0.06 * len(parts["trainval"])
    # Deterministic: the input order does not matter.
    assert partition(list(reversed(seen)), unseen, key) == parts


def test_jacquard_keys_sort_by_object_then_view():
    keys = ["1_bbb", "0_bbb", "10_aaa", "2_aaa"]
    assert sorted(keys, key=jacquard_sort_key) == ["2_aaa", "10_aaa", "0_bbb", "1_bbb"]


def test_overlapping_lists_are_rejected():
    with pytest.raises(DatasetError, match="both seen and unseen"):
        partition(["a_1", "a_2"], ["a_2"])


def test_pickled_key_lists_load_safely(tmp_path):
    (tmp_path / "seen.obj").write_bytes(pickle.dumps(["x_0", "x_1"]))
    assert read_key_list(tmp_path / "seen.obj") == ["x_0", "x_1"]
    (tmp_path / "bad.obj").write_bytes(pickle.dumps({"not": "a list"}))
    with pytest.raises(DatasetError, match="list of strings"):
        read_key_list(tmp_path / "bad.obj")
