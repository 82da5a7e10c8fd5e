"""What the predictor, the command line and the server take as a colour image file."""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from PIL import Image

# The largest image decoded (width x height). A PNG or JPEG header can declare far more pixels than
# the file holds (a "decompression bomb": a 1 MB PNG of 30000 x 30000 pixels unpacks to 2.7 GB), so
# the declared size is checked before any pixel is decoded.
MAX_PIXELS = 50_000_000


def check_declared_pixels(width: int, height: int, name: str, max_pixels: int = MAX_PIXELS) -> None:
    """A ``ValueError`` naming ``name`` when a header declares more than ``max_pixels`` pixels."""
    if width * height > max_pixels:
        raise ValueError(f"{name} is {width}x{height} pixels; the limit is {max_pixels} pixels")


def image_file_to_rgb(im: Image.Image, name: str) -> np.ndarray:
    """A decoded image file as HWC uint8 RGB, or a ``ValueError`` that names what is wrong with it.

    Palette images are expanded and 8-bit greyscale is replicated into the three channels (a grey
    photograph is still a photograph). An alpha channel is dropped only when every pixel is opaque
    (PNG screenshots and exports usually carry one): then it holds nothing, whereas the colour under a
    transparent pixel is whatever the writer left there, so such an image is refused rather than
    guessed at. 16-bit and float files are refused: those are depth maps, not photographs.
    """
    if im.mode == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
    if im.mode in ("RGBA", "LA"):
        alpha = np.asarray(im.getchannel("A"))
        transparent = int((alpha < 255).sum())
        if transparent:
            raise ValueError(
                f"{name} has transparency ({transparent} of {alpha.size} pixels have alpha < 255); "
                "flatten it onto a background and save it as RGB"
            )
        im = im.convert("RGB" if im.mode == "RGBA" else "L")
    if im.mode in ("L", "1"):
        im = im.convert("RGB")
    if im.mode != "RGB":
        bands = len(im.getbands())
        raise ValueError(f"{name} has mode {im.mode!r} ({bands} channel{'s' if bands > 1 else ''}); "
                         "an 8-bit RGB or greyscale image is expected (16-bit and float files are depth)")
    return np.asarray(im, dtype=np.uint8).copy()


def grey_to_rgb(array: np.ndarray) -> np.ndarray:
    """An ``(H, W)`` or ``(H, W, 1)`` uint8 array as ``(H, W, 3)`` (channels replicated); others as given."""
    if array.dtype == np.uint8 and (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 1)):
        return np.repeat(array.reshape(array.shape[0], array.shape[1], 1), 3, axis=2)
    return array


def open_image(source: str | os.PathLike | bytes, name: str, max_pixels: int = MAX_PIXELS) -> Image.Image:
    """A loaded PIL image from a path or bytes, its declared size checked before decoding.

    Raises ``ValueError`` (naming ``name``) for an unreadable file or one over ``max_pixels``.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():  # PIL's warning level is below our own limit, checked next
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(source) if isinstance(source, bytes) else source)
    except Image.DecompressionBombError as exc:  # PIL's own limit, when it is below ours
        raise ValueError(f"{name} declares too many pixels: {exc}") from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ValueError(f"{name} is not a readable image: {exc}") from None
    try:
        check_declared_pixels(im.width, im.height, name, max_pixels)
        im.load()
    except ValueError:
        im.close()
        raise
    except (OSError, Image.DecompressionBombError, SyntaxError) as exc:
        im.close()
        raise ValueError(f"{name} is not a readable image: {exc}") from None
    return im


def read_rgb_file(path: str | os.PathLike, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """An image file (PNG, JPEG, ...) as HWC uint8 RGB by :func:`image_file_to_rgb`'s rules; a missing
    file is a ``FileNotFoundError``, an unreadable, oversized or unsuitable one a ``ValueError``, each
    naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    with open_image(path, f"image {path}", max_pixels) as im:
        return image_file_to_rgb(im, f"image {path}")


def load_npy_bytes(data: bytes, name: str, max_elements: int = 3 * MAX_PIXELS) -> np.ndarray:
    """A ``.npy`` file's bytes as an array, its header checked before anything is allocated.

    The header declares the shape and dtype; an array larger than ``max_elements`` or than the bytes
    that follow the header is refused (``ValueError`` naming ``name``) without being read. Object
    arrays are refused: they would need unpickling.
    """
    from numpy.lib import format as npy_format

    buf = io.BytesIO(data)
    try:
        version = npy_format.read_magic(buf)
        read_header = (npy_format.read_array_header_1_0 if version == (1, 0)
                       else npy_format.read_array_header_2_0)
        shape, _, dtype = read_header(buf)
    except (ValueError, OSError, SyntaxError, TypeError) as exc:
        raise ValueError(f"{name} is not a readable .npy array: {exc}") from None
    if dtype.hasobject:
        raise ValueError(f"{name} is an object array; only numeric .npy arrays are read")
    count = 1
    for n in shape:
        count *= int(n)
    if count > max_elements:
        raise ValueError(f"{name} declares shape {list(shape)} ({count} values); the limit is "
                         f"{max_elements} values")
    if count * dtype.itemsize > len(data) - buf.tell():
        raise ValueError(f"{name} declares shape {list(shape)} of {dtype} but holds only "
                         f"{len(data) - buf.tell()} bytes of data")
    try:
        array: Any = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise ValueError(f"{name} is not a readable .npy array: {exc}") from None
    return array


def as_rgb_uint8(image: Any, image_format: str) -> np.ndarray:
    """Validate an image into a contiguous HWC uint8 RGB array; errors name what is wrong."""
    if image_format not in ("RGB", "BGR"):
        raise ValueError(f"image_format must be 'RGB' or 'BGR', got {image_format!r}")
    from PIL import Image as PILImage

    if isinstance(image, (str, os.PathLike)):
        if image_format != "RGB":
            raise ValueError(f"image_format={image_format!r} applies to arrays; an image file is read as RGB")
        image = read_rgb_file(image)
    if isinstance(image, PILImage.Image):
        # An image file's rules: palette expanded, opaque alpha dropped, anything else refused.
        image = image_file_to_rgb(image, "PIL image")
    if type(image).__module__.startswith("torch"):  # checked by name: torch is not imported here
        raise TypeError("image must be a numpy HWC uint8 array (not a torch tensor); use tensor.numpy()")
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array (HWC uint8 RGB), a PIL image or an image file path, "
                        f"got {type(image).__name__}")
    image = grey_to_rgb(image)  # 8-bit grey (H, W) or (H, W, 1): its channels replicated
    if image.ndim == 2:
        raise ValueError(f"image has shape {image.shape} and dtype {image.dtype}: a single-channel image "
                         "that is not 8-bit grey; expected (H, W, 3) RGB")
    if image.ndim != 3:
        raise ValueError(f"image must be (H, W, 3), got shape {image.shape}")
    if image.shape[2] != 3:
        raise ValueError(f"image has {image.shape[2]} channels (shape {image.shape}); expected 3 (RGB)")
    if image.dtype != np.uint8:
        raise ValueError(f"image dtype is {image.dtype}; expected uint8 (0-255)")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(f"image is too small: {image.shape[1]}x{image.shape[0]} pixels")
    if image_format == "BGR":
        image = image[..., ::-1]
    return np.ascontiguousarray(image)
