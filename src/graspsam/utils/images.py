"""What the predictor, the command line and the server take as a colour image file."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from PIL import Image


def image_file_to_rgb(im: Image.Image, name: str) -> np.ndarray:
    """A decoded image file as HWC uint8 RGB, or a ``ValueError`` that names what is wrong with it.

    Palette images are expanded. An alpha channel is dropped only when every pixel is opaque (PNG
    screenshots and exports usually carry one): then it holds nothing, whereas the colour under a
    transparent pixel is whatever the writer left there, so such an image is refused rather than
    guessed at. Greyscale and 16-bit files are refused too: the models take colour, and a
    single-channel file given as the image is most often a depth or mask file given in its place.
    """
    if im.mode == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
    if im.mode == "RGBA":
        alpha = np.asarray(im.getchannel("A"))
        transparent = int((alpha < 255).sum())
        if transparent:
            raise ValueError(
                f"{name} has transparency ({transparent} of {alpha.size} pixels have alpha < 255); "
                "flatten it onto a background and save it as RGB"
            )
        im = im.convert("RGB")
    if im.mode != "RGB":
        bands = len(im.getbands())
        raise ValueError(f"{name} has mode {im.mode!r} ({bands} channel{'s' if bands > 1 else ''}); "
                         "an RGB image is expected")
    return np.asarray(im, dtype=np.uint8).copy()


def read_rgb_file(path: str | os.PathLike) -> np.ndarray:
    """An image file (PNG, JPEG, ...) as HWC uint8 RGB by :func:`image_file_to_rgb`'s rules; a missing
    file is a ``FileNotFoundError``, an unreadable or unsuitable one a ``ValueError``, each naming it."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    try:
        with Image.open(path) as im:
            im.load()
            return image_file_to_rgb(im, f"image {path}")
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{path} is not a readable image: {exc}") from None
