"""Objects painted in coloured parts, one of the appearance randomisations.

Real objects are rarely one colour (a handle, a cap, a label), and a click on one part must still
select the whole object; simulated objects are one colour each. An object is split into two or
three bands across a random image direction; the first keeps the object's colour, each other band
takes a new colour (a third of them black, grey or white), shaded as the object was rendered.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass

import numpy as np


@dataclass
class ObjectParts:
    """An object painted in parts: bands across the image direction ``angle`` (radians), changing
    at the quantiles ``cuts`` of the object's pixels along it; part 0 keeps the object's colour, part
    j >= 1 takes ``colours[j - 1]`` (RGB in [0, 1]), shaded as the object was rendered."""

    angle: float
    cuts: tuple[float, ...]
    colours: tuple[tuple[float, float, float], ...]


def child_generator(rng: np.random.Generator, key: int) -> np.random.Generator:
    """A generator seeded from ``rng``'s seed and ``key``, drawing nothing from ``rng`` itself."""
    seq = rng.bit_generator.seed_seq
    return np.random.default_rng(np.random.SeedSequence(seq.entropy, spawn_key=(*seq.spawn_key, key)))


def sample_parts(probability: float, count: tuple[int, int], n: int, rng: np.random.Generator
                 ) -> list[ObjectParts | None]:
    """The parts of ``n`` objects: each painted with ``probability``, in ``count`` = (lo, hi) parts."""
    lo, hi = count
    # A fixed number of draws per object, whatever is drawn: on, count, angle, then per extra part
    # its cut and (hue, saturation, value, grey).
    draws = rng.uniform(0, 1, (n, 3 + 5 * (hi - 1)))
    parts: list[ObjectParts | None] = []
    for d in draws:
        if d[0] >= probability:
            parts.append(None)
            continue
        k = lo + min(int(d[1] * (hi - lo + 1)), hi - lo)
        extra = d[3:].reshape(hi - 1, 5)[: k - 1]
        cuts = tuple(float(c) for c in sorted(0.15 + 0.7 * extra[:, 0]))
        colours = []
        for _, h, s, v, grey in extra:
            # A third of the parts are black, grey or white (metal, rubber, plastic handles).
            sat = 0.0 if grey < 1 / 3 else 0.3 + 0.7 * s
            colours.append(tuple(float(c) for c in colorsys.hsv_to_rgb(h, sat, 0.1 + 0.85 * v)))
        parts.append(ObjectParts(float(math.pi * d[2]), cuts, tuple(colours)))  # type: ignore[arg-type]
    return parts


def paint_parts(img: np.ndarray, mask: np.ndarray, parts: ObjectParts) -> None:
    """Paint ``parts`` over the object pixels ``mask`` of the float RGB image ``img`` (in place)."""
    rows, cols = np.nonzero(mask)
    along = cols * math.cos(parts.angle) + rows * math.sin(parts.angle)
    which = np.searchsorted(np.quantile(along, parts.cuts), along)
    pixels = img[rows, cols]
    luminance = pixels @ np.array([0.299, 0.587, 0.114])
    shade = luminance / max(float(np.median(luminance)), 1e-3)  # the render's light on the object
    for j, colour in enumerate(parts.colours, start=1):
        sel = which == j
        img[rows[sel], cols[sel]] = np.clip(np.asarray(colour)[None] * shade[sel, None], 0.0, 1.0)
