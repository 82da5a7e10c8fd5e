"""One picture per scored sample of an evaluation (``graspsam eval --pictures DIR``).

What a miss looks like decides what to try next: a grasp on the wrong part, a mask of half the
object, a right place with the wrong opening. Each picture shows the image with the labelled
rectangles (thin, cyan), the prompt, the predicted mask and the top-k grasps (``draw_grasps``: the
best one yellow, jaws red), and a line saying where the first matching grasp ranks. Files are
``<split>_<index>_<hit|miss>.jpg`` (hit or miss at the headline k), so ``*_miss.jpg`` lists the
failures; the index is the sample's index in its split, as in the results' ``per_sample``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from graspsam.evaluation.metric import grasp_success
from graspsam.inference.detector import GraspPrediction
from graspsam.inference.results import draw_grasps
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt

__all__ = ["first_match_rank", "picture_name", "sample_picture", "save_sample_picture"]

LABEL_COLOUR = (0, 230, 255)


def picture_name(split: str, index: int, hit: bool) -> str:
    return f"{split}_{int(index):05d}_{'hit' if hit else 'miss'}.jpg"


def first_match_rank(grasps: Grasps, labels: Grasps, top_k: int) -> int | None:
    """The 1-based rank of the first of the top ``top_k`` grasps that matches a label (the metric's
    IoU and angle test), or None."""
    head = grasps[np.arange(min(top_k, len(grasps)))]
    ok = grasp_success(head, labels) if len(head) else np.zeros(0, bool)
    return int(np.argmax(ok)) + 1 if ok.any() else None


def sample_picture(
    image: np.ndarray,
    prompt: Prompt | None,
    prediction: GraspPrediction,
    labels: Grasps,
    *,
    top_k: int,
    title: str = "",
) -> np.ndarray:
    """The picture of one sample (HWC uint8 RGB, the image's size plus a title strip)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be HWC uint8 RGB, got shape {img.shape} dtype {img.dtype}")
    canvas = Image.fromarray(img.copy())
    draw = ImageDraw.Draw(canvas)
    for corners in labels.corners.tolist():
        draw.polygon([tuple(c) for c in corners], outline=LABEL_COLOUR)
    head = prediction.grasps[np.arange(min(top_k, len(prediction.grasps)))]
    drawn = draw_grasps(np.asarray(canvas), head, prediction.mask, prompt=prompt)
    first = first_match_rank(head, labels, top_k)
    verdict = (f"first matching grasp: rank {first} of {len(head)}" if first else
               f"no matching grasp in the top {top_k}" if len(head) else "no grasp predicted")
    text = f"{title}  {verdict}".strip()
    strip = 14 + 2 * max(0, img.shape[1] // 640)
    out = Image.new("RGB", (img.shape[1], img.shape[0] + strip), (0, 0, 0))
    out.paste(Image.fromarray(drawn), (0, strip))
    ImageDraw.Draw(out).text((3, 1), text, fill=(255, 255, 255))
    return np.asarray(out)


def save_sample_picture(folder: str | Path, split: str, index: int, hit: bool, picture: np.ndarray) -> Path:
    """Write a :func:`sample_picture` as ``folder/<split>_<index>_<hit|miss>.jpg``; returns the path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / picture_name(split, index, hit)
    Image.fromarray(picture).save(path, quality=90)
    return path
