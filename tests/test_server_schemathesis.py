"""Property-based conformance of the HTTP API to its own OpenAPI schema (schemathesis, every check on).

Schemathesis generates requests from ``/openapi.json`` (valid ones and invalid ones) and checks each
answer: no 5xx, a status the schema declares for the endpoint, a body that matches the declared
model, valid data accepted, invalid data rejected, ... The app runs in-process with stand-in models,
so the whole run takes about a minute with a fixed seed and a bounded number of examples.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("schemathesis")

import schemathesis
from hypothesis import strategies as st

from graspsam.apps.server import create_app
from graspsam.inference.language import TextDetections
from graspsam.inference.predictor import GraspPredictor
from inference_standin import StandInGraspSAM


class _Grounder:
    """A text grounder that finds the image's central box."""

    def __call__(self, image: np.ndarray, text: str) -> TextDetections:
        h, w = image.shape[:2]
        box = np.array([[w / 4, h / 4, 3 * w / 4, 3 * h / 4]], np.float32)
        return TextDetections(box, np.array([0.9], np.float32), [text], text)


def _app():
    import torch

    from graspsam.modeling.grasp_outcome import GraspOutcomeConfig, GraspOutcomeNet

    torch.manual_seed(0)
    return create_app(
        {"standin": lambda: GraspPredictor(StandInGraspSAM())},
        max_upload_bytes=1_000_000,
        text_detector=_Grounder(),
        outcome_model=GraspOutcomeNet(GraspOutcomeConfig(cells=16, width=4)),
    )


def _image_file(kind: str, height: int, width: int, seed: int) -> bytes:
    from PIL import Image

    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    buf = io.BytesIO()
    if kind == "npy_rgb":
        np.save(buf, rgb)
    elif kind == "npy_grey":
        np.save(buf, rgb[..., 0])
    elif kind == "npy_depth":
        np.save(buf, rng.integers(300, 1500, (height, width)).astype(np.uint16))
    elif kind in ("png_depth", "tiff_depth"):
        depth = Image.fromarray(rng.integers(300, 1500, (height, width)).astype(np.uint16))
        depth.save(buf, format="PNG" if kind == "png_depth" else "TIFF")
    else:
        image = Image.fromarray(rgb[..., 0] if kind.endswith("grey") else rgb)
        image.save(buf, format="JPEG" if kind.startswith("jpeg") else "PNG")
    return buf.getvalue()


# The file fields declare their media types (``encoding.contentType``); what a file of each type
# holds is beyond a JSON Schema, so the generator is given real files of each: RGB or 8-bit grey
# photographs, 16-bit depth maps, .npy arrays.
def _files(kinds: list[str]) -> st.SearchStrategy[bytes]:
    return st.builds(_image_file, st.sampled_from(kinds), st.integers(2, 48), st.integers(2, 48),
                     st.integers(0, 2**16))


schemathesis.openapi.media_type("image/png", _files(["png_rgb", "png_grey", "png_depth"]))
schemathesis.openapi.media_type("image/jpeg", _files(["jpeg_rgb", "jpeg_grey"]))
schemathesis.openapi.media_type("image/tiff", _files(["tiff_depth"]))
schemathesis.openapi.media_type("application/x-npy", _files(["npy_rgb", "npy_grey", "npy_depth"]))

# Every check on. Schema-valid requests may still be 422: the text fields hold JSON (prompts,
# intrinsics) whose content and relation to the image (a point inside it, a depth map of its size)
# no JSON Schema can state; those answers are the API's documented 422s, never 400 or 5xx.
CONFIG = schemathesis.config.SchemathesisConfig.from_str(
    """
seed = 20250101

[checks]
enabled = true
positive_data_acceptance.expected-statuses = ["2xx", "404", "422"]

[generation]
max-examples = 1500
deterministic = true
database = "none"
"""
)
schema = schemathesis.openapi.from_asgi("/openapi.json", _app(), config=CONFIG)


@schema.parametrize()
def test_api_conforms_to_its_schema(case) -> None:
    case.call_and_validate()
