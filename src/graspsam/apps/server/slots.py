"""One model of the server: its predictor (built on first use), its lock and its encoded-image cache."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np


def _state_bytes(state: Any) -> int:
    """Memory an encoded image holds: its original pixels, its depth and every feature tensor (the
    features are tensors, or dataclasses / lists / dicts of them)."""
    import dataclasses

    import torch

    total = 0
    seen: set[int] = set()
    stack: list[Any] = [state.image, state.depth, state.features, state.tta_features]
    while stack:
        item = stack.pop()
        if item is None or id(item) in seen:
            continue
        seen.add(id(item))
        if isinstance(item, np.ndarray):
            total += item.nbytes
        elif isinstance(item, torch.Tensor):
            total += item.element_size() * item.nelement()
        elif isinstance(item, (list, tuple)):
            stack.extend(item)
        elif isinstance(item, dict):
            stack.extend(item.values())
        elif dataclasses.is_dataclass(item):
            stack.extend(getattr(item, f.name) for f in dataclasses.fields(item))
    return total


class ModelSlot:
    """One model's predictor, built on first use, with its lock and encoded-image cache."""

    def __init__(self, name: str, source: Any, cache_bytes: int, cache_items: int | None = None) -> None:
        self.name = name
        self.source = source
        self.lock = threading.Lock()
        self.cache: OrderedDict[str, tuple[Any, int]] = OrderedDict()
        self.cache_bytes = cache_bytes
        # A bound on the number of images too: what the deprecated ``serve --cache-size N`` meant.
        self.cache_items = cache_items
        self._predictor: Any = None

    @property
    def cached_bytes(self) -> int:
        return sum(n for _, n in self.cache.values())

    def predictor(self) -> Any:
        # Called with self.lock held.
        if self._predictor is None:
            from graspsam.inference import GraspPredictor, load_model

            src = self.source
            if isinstance(src, GraspPredictor):
                self._predictor = src
            elif callable(src) and not isinstance(src, (str, Path)):
                self._predictor = src()
            else:
                self._predictor = GraspPredictor(load_model(src))
        return self._predictor

    def cached(self, key: str) -> Any:
        """The encoded image under ``key`` (marked as recently used), or None. Lock held."""
        entry = self.cache.get(key)
        if entry is None:
            return None
        self.cache.move_to_end(key)
        return entry[0]

    def encode(self, key: str, image: np.ndarray, depth: np.ndarray | None = None) -> tuple[Any, float]:
        """Set the image on the predictor (from the cache if seen). Lock held. Returns (state, ms)."""
        pred = self.predictor()
        state = self.cached(key)
        if state is not None and depth is None:
            pred.set_image_state(state)
            return state, 0.0
        t0 = time.perf_counter()
        pred.set_image(image, depth=depth)
        state = pred.image_state
        self.cache.pop(key, None)
        self.cache[key] = (state, _state_bytes(state))
        # Oldest first; the image just encoded stays even when it alone is over the budget, so that
        # its image_id can be used at least once.
        while len(self.cache) > 1 and (
            self.cached_bytes > self.cache_bytes
            or (self.cache_items is not None and len(self.cache) > self.cache_items)
        ):
            self.cache.popitem(last=False)
        return state, (time.perf_counter() - t0) * 1e3
