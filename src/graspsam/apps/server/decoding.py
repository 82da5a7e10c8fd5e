"""Upload bytes and form fields -> arrays and JSON, every size bounded before it is allocated.

Each refusal is an ApiError carrying the HTTP status the server answers with.
"""

from __future__ import annotations

import io
import json
import re
import warnings
from typing import Any

import numpy as np

from graspsam.utils.images import MAX_PIXELS

# JSON form fields (prompts, intrinsics) are small: bounding their length, nesting and the digits of
# an integer keeps the parser and numpy from recursing or overflowing on a hostile value.
MAX_JSON_CHARS = 64 * 1024
MAX_JSON_DEPTH = 8
MAX_INT_DIGITS = 12
MAX_PROMPTS = 64


class ApiError(Exception):
    """A request the server refuses: ``status`` is the HTTP status, ``message`` the detail."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def decode_image(data: bytes, *, what: str = "image", max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Upload bytes -> array, the declared size checked before decoding. ``.npy`` arrays are returned
    as they are (8-bit grey replicated into RGB for the image); the rest is checked by the caller."""
    from graspsam.utils.images import check_declared_pixels, grey_to_rgb, image_file_to_rgb, load_npy_bytes

    if not data:
        raise ApiError(400, f"{what} upload is empty")
    if data[:6] == b"\x93NUMPY":
        try:
            array = load_npy_bytes(data, what, max_elements=3 * max_pixels)
        except ValueError as exc:
            raise ApiError(413 if "the limit is" in str(exc) else 400, str(exc)) from None
        return grey_to_rgb(array) if what == "image" else array
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():  # PIL's warning level is below our own limit, checked next
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data))
        with im:
            try:
                check_declared_pixels(im.width, im.height, what, max_pixels)
            except ValueError as exc:
                raise ApiError(413, str(exc)) from None
            im.load()
            if what == "image":
                try:
                    return image_file_to_rgb(im, "image")
                except ValueError as exc:
                    raise ApiError(422, str(exc)) from None
            return np.asarray(im).copy()
    except ApiError:
        raise
    except Image.DecompressionBombError as exc:
        raise ApiError(413, f"{what} declares too many pixels: {exc}") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise ApiError(400, f"{what} is not a readable image file: {exc}") from None


def explain_image(array: np.ndarray) -> np.ndarray:
    """Name the problem with an uploaded image in HTTP terms before the predictor sees it."""
    if array.ndim == 3 and array.shape[2] == 4:
        raise ApiError(422, "image has 4 channels (RGBA); send an RGB image without alpha")
    if array.ndim != 3 or array.shape[2] != 3:
        raise ApiError(422, f"image must be H x W x 3 RGB (or H x W grey), got shape {list(array.shape)}")
    if array.dtype != np.uint8:
        raise ApiError(422, f"image dtype is {array.dtype}; expected uint8 (8 bits per channel)")
    if array.shape[0] < 2 or array.shape[1] < 2:
        raise ApiError(422, f"image is too small: {array.shape[1]}x{array.shape[0]} pixels")
    return array


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def parse_json_field(text: str, what: str) -> Any:
    """A JSON form field, bounded before and while parsing: its length, its nesting depth and the
    digits of its integers (pixels and focal lengths need few), so that no value can make the parser
    recurse or numpy overflow. NaN and Infinity, which are not JSON, are refused."""
    if len(text) > MAX_JSON_CHARS:
        raise ApiError(422, f"{what} is {len(text)} characters long; the limit is {MAX_JSON_CHARS}")
    depth = deepest = 0
    for ch in _JSON_STRING.sub('""', text):
        if ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_JSON_DEPTH:
                    raise ApiError(422, f"{what} is nested more than {MAX_JSON_DEPTH} levels deep")
        elif ch in "]}":
            depth -= 1

    def bounded_int(digits: str) -> int:
        if len(digits.lstrip("-")) > MAX_INT_DIGITS:
            raise ApiError(422, f"{what} has an integer of {len(digits.lstrip('-'))} digits; numbers "
                                f"here have at most {MAX_INT_DIGITS}")
        return int(digits)

    def not_json(name: str) -> Any:
        raise ApiError(422, f"{what} is not valid JSON: {name} is not a JSON number")

    try:
        return json.loads(text, parse_int=bounded_int, parse_constant=not_json)
    except json.JSONDecodeError as exc:
        raise ApiError(422, f"{what} is not valid JSON: {exc}") from None


def parse_prompts(text: str | None) -> list[dict[str, Any]]:
    if text is None or not text.strip():
        raise ApiError(422, "no prompt: send 'prompts' as JSON, e.g. [{\"point_coords\": [[x, y]]}]")
    data = parse_json_field(text, "prompts")
    if isinstance(data, dict):
        data = [data]
    if not isinstance(data, list) or not all(isinstance(p, dict) for p in data):
        raise ApiError(422, "prompts must be a JSON object or a list of objects")
    if not data:
        raise ApiError(422, "no prompt: the prompts list is empty")
    if len(data) > MAX_PROMPTS:
        raise ApiError(422, f"too many prompts ({len(data)}); at most {MAX_PROMPTS} per request")
    return data
