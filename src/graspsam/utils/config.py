"""Config dataclasses built from mappings: one check of the keys, one message."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any


def check_keys(cls: type, data: Any, what: str) -> None:
    """Raise ``ValueError`` naming every key of ``data`` that is not a field of dataclass ``cls``."""
    if not isinstance(data, dict):
        raise ValueError(f"{what} must be a mapping, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {what} key(s) {unknown}; known: {sorted(known)}")


# What a removed option's key may still hold in a saved config: a check of the value and its wording.
RemovedKeys = Mapping[str, tuple[Callable[[Any], bool], str]]


def is_number(value: Any, *allowed: float) -> bool:
    """``value`` is a number (not a bool) equal to one of ``allowed`` (0 and 0.0 alike)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value in allowed


def drop_removed_keys(
    data: dict[str, Any], removed: RemovedKeys, what: str, prefix: str = ""
) -> dict[str, Any]:
    """``data`` without the keys of options this version no longer has.

    Saved configs (checkpoints, run folders, YAML files) still carry such keys. One is dropped when
    its value is the one that turned the option off, which is what this version always does; any
    other value is refused, since the saved model or run needs what was removed. ``prefix`` (e.g.
    ``"data."``) goes before the key in the message.
    """
    out = dict(data)
    for key, (is_off, off) in removed.items():
        if key in out:
            value = out.pop(key)
            if not is_off(value):
                raise ValueError(
                    f"{what} key {prefix + key!r} is {value!r}: that option was removed (a saved config "
                    f"may still carry it as {off}); its measured results are in "
                    "docs/default_model_experiments.md"
                )
    return out
