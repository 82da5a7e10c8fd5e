"""From a dataset sample to model tensors: crop, resize to the model input S, targets, prompt.

Everything moves together: the image (bilinear), mask (nearest), depth (nearest, so NaN never
leaks into valid pixels) and grasps (scaled with the same factors, so rectangles stay on the
pixels they were drawn on). Two resize modes match the two backbone families:

* ``'stretch'`` — to S x S independently in x and y (EfficientSAM, and GraspSAM's data pipeline);
* ``'longest'`` — longest side to S, zero-padded bottom/right (MobileSAM / SAM's ResizeLongestSide).

Coordinates scale as ``x_input = x * sx`` (SAM's convention for points and boxes). Targets are
drawn at S/4 (the model's output resolution) by :func:`graspsam.structures.grasp_maps.draw_grasp_maps`
with ``width_scale`` (default S/2, i.e. 512 at 1024, as stored with the model config).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from graspsam.data.prompts import PromptSampler
from graspsam.structures.dihedral import DIHEDRAL
from graspsam.structures.grasp_maps import draw_grasp_maps
from graspsam.structures.grasps import Grasps

# SAM's ImageNet statistics on the 0-255 scale; EfficientSAM's (0-1 scale) are the same numbers.
PIXEL_MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
PIXEL_STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)


@dataclass
class Geometry:
    """How original pixels map to model-input pixels: ``x_in = (x - crop_x0) * sx``."""

    original_size: tuple[int, int]  # (H, W) before cropping
    crop: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive) in original pixels
    scale: tuple[float, float]  # sx, sy
    input_size: int
    valid_size: tuple[int, int]  # (H, W) of the resized content inside the S x S input

    def grasps_to_original(self, grasps: Grasps) -> Grasps:
        sx, sy = self.scale
        return grasps.scaled(1 / sx, 1 / sy).translated(self.crop[0], self.crop[1])

def center_crop_box(height: int, width: int, size: int | None = None) -> tuple[int, int, int, int]:
    """The centred square (side ``size``, default the short side) as x0, y0, x1, y1."""
    side = min(height, width) if size is None else int(size)
    if side <= 0 or side > min(height, width):
        raise ValueError(f"crop size {side} does not fit a {width}x{height} image")
    x0, y0 = (width - side) // 2, (height - side) // 2
    return x0, y0, x0 + side, y0 + side


def crop_sample(sample: dict[str, Any], box: tuple[int, int, int, int]) -> dict[str, Any]:
    """Crop image/mask/depth to ``box`` (x0, y0, x1, y1); grasps whose centre leaves it are dropped
    (and counted in ``meta['cropped_out']``)."""
    x0, y0, x1, y1 = (int(v) for v in box)
    h, w = sample["image"].shape[:2]
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise ValueError(f"crop box {box} is not inside the {w}x{h} image")
    out = dict(sample)
    out["image"] = sample["image"][y0:y1, x0:x1]
    out["mask"] = sample["mask"][y0:y1, x0:x1]
    if sample.get("depth") is not None:
        out["depth"] = sample["depth"][y0:y1, x0:x1]
    g = sample["grasps"].translated(-x0, -y0)
    keep = (g.center[:, 0] >= 0) & (g.center[:, 0] <= x1 - x0 - 1) & (g.center[:, 1] >= 0)
    keep &= g.center[:, 1] <= y1 - y0 - 1
    out["grasps"] = g[np.flatnonzero(keep)]
    meta = dict(sample.get("meta", {}))
    meta["cropped_out"] = meta.get("cropped_out", 0) + int((~keep).sum())
    out["meta"] = meta
    return out


def object_crop_box(
    mask: np.ndarray, scale: float, min_side: int = 64, include: np.ndarray | None = None
) -> tuple[int, int, int, int]:
    """The square that zooms in on one object: x0, y0, x1, y1 (exclusive), inside the image.

    Centred on the bounding box of ``mask`` (and of the ``include`` points, (N, 2) xy, e.g. the prompt,
    which must stay inside), side ``scale`` times the box's longer side, at least ``min_side`` and
    at most the image's shorter side; shifted, never shrunk, to fit the image. The predictor's object
    zoom crops around its first-pass mask with it.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {mask.shape}")
    if not scale > 0 or min_side < 1:
        raise ValueError(f"zoom scale must be > 0 and min_side >= 1, got {scale}, {min_side}")
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ValueError("cannot zoom on an empty mask")
    lo = np.array([xs.min(), ys.min()], np.float64)
    hi = np.array([xs.max(), ys.max()], np.float64) + 1
    if include is not None and len(include):
        pts = np.asarray(include, np.float64).reshape(-1, 2)
        lo, hi = np.minimum(lo, np.floor(pts.min(0))), np.maximum(hi, np.floor(pts.max(0)) + 1)
    h, w = mask.shape
    side = int(min(max(round(scale * float((hi - lo).max())), min_side, int((hi - lo).max())), min(h, w)))
    c = (lo + hi) / 2
    x0 = int(np.clip(round(c[0] - side / 2), 0, w - side))
    y0 = int(np.clip(round(c[1] - side / 2), 0, h - side))
    return x0, y0, x0 + side, y0 + side


def _resize_image(image: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    from PIL import Image

    h, w = size
    if image.shape[:2] == (h, w):
        return image
    resample = Image.NEAREST if nearest else Image.BILINEAR
    return np.asarray(Image.fromarray(image).resize((w, h), resample=resample))


def _resize_nearest(arr: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize by index (works for bool and NaN-holding float maps)."""
    h, w = arr.shape[:2]
    if (h, w) == size:
        return arr
    rows = np.minimum(((np.arange(size[0]) + 0.5) * h / size[0]).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(size[1]) + 0.5) * w / size[1]).astype(np.int64), w - 1)
    return arr[rows[:, None], cols[None, :]]


def resize_sample(
    sample: dict[str, Any], size: int, mode: str = "stretch", crop: tuple[int, int, int, int] | None = None
) -> tuple[dict[str, Any], Geometry]:
    """Crop (optional) then resize a sample to the ``size`` x ``size`` model input."""
    if mode not in ("stretch", "longest"):
        raise ValueError(f"resize mode must be 'stretch' or 'longest', got {mode!r}")
    h0, w0 = sample["image"].shape[:2]
    box = crop if crop is not None else (0, 0, w0, h0)
    s = crop_sample(sample, box) if crop is not None else dict(sample)
    h, w = s["image"].shape[:2]
    if mode == "stretch":
        nh, nw = size, size
    else:
        scale = size / max(h, w)
        nh, nw = max(1, int(h * scale + 0.5)), max(1, int(w * scale + 0.5))
    sx, sy = nw / w, nh / h
    image = _resize_image(s["image"], (nh, nw), nearest=False)
    mask = _resize_nearest(s["mask"], (nh, nw))
    depth = None if s.get("depth") is None else _resize_nearest(s["depth"], (nh, nw))
    if (nh, nw) != (size, size):  # zero-pad bottom/right
        pad_img = np.zeros((size, size, 3), np.uint8)
        pad_img[:nh, :nw] = image
        pad_mask = np.zeros((size, size), bool)
        pad_mask[:nh, :nw] = mask
        image, mask = pad_img, pad_mask
        if depth is not None:
            pad_d = np.full((size, size), np.nan, np.float32)
            pad_d[:nh, :nw] = depth
            depth = pad_d
    out = dict(s)
    out.update(image=image, mask=mask, depth=depth, grasps=s["grasps"].scaled(sx, sy))
    return out, Geometry((h0, w0), tuple(int(v) for v in box), (sx, sy), size, (nh, nw))


def dihedral_sample(sample: dict[str, Any], d: int) -> dict[str, Any]:
    """The sample under symmetry ``d`` in ``[0, 8)``: ``d % 4`` quarter turns counter-clockwise
    (``np.rot90``), then a left-right mirror when ``d >= 4``. Image, mask, depth and grasps move
    together; a grasp's angle turns with the image (the maps' cos 2θ / sin 2θ follow from it)."""
    if not 0 <= int(d) < DIHEDRAL:
        raise ValueError(f"dihedral index must be in [0, {DIHEDRAL}), got {d}")
    k, mirror = int(d) % 4, int(d) >= 4
    out = dict(sample)
    h, w = np.asarray(sample["image"]).shape[:2]
    for key in ("image", "mask", "depth"):
        arr = sample.get(key)
        if arr is None:
            continue
        arr = np.rot90(np.asarray(arr), k, axes=(0, 1))
        if mirror:
            arr = arr[:, ::-1]
        out[key] = np.ascontiguousarray(arr)
    grasps = sample["grasps"].rotated90(k, (h, w))
    if mirror:
        grasps = grasps.flipped_lr(w if k % 2 == 0 else h)
    out["grasps"] = grasps
    return out


def normalize_image(image: np.ndarray) -> torch.Tensor:
    """HWC uint8 RGB -> (3, H, W) float32 with SAM's mean/std."""
    x = (image.astype(np.float32) - PIXEL_MEAN) / PIXEL_STD
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


def normalize_depth(depth: np.ndarray) -> torch.Tensor:
    """(H, W) metres -> (1, H, W): minus the mean of valid pixels, clipped to [-1, 1], invalid = 0
    (the GG-CNN lineage's depth normalisation)."""
    valid = np.isfinite(depth)
    d = np.zeros(depth.shape, np.float32)
    if valid.any():
        d[valid] = np.clip(depth[valid] - depth[valid].mean(), -1.0, 1.0)
    return torch.from_numpy(d)[None]


class GraspSampleTransform:
    """Sample dict -> model tensors. Call as ``transform(sample, index)`` (the index seeds the prompt).

    Output keys: ``image`` (3, S, S) normalised; ``depth`` (1, S, S) when ``use_depth``; ``mask``
    (S, S) float {0, 1}; ``mask_lowres`` (S/4, S/4); ``quality``, ``angle_cos``, ``angle_sin``,
    ``width`` (S/4, S/4); ``point_coords`` (N, 2) / ``point_labels`` (N,) and/or ``box`` (4,) in
    input pixels; plus ``grasps`` (input pixels), ``geometry``, ``key``, ``id``, ``split``, ``text``.
    """

    def __init__(
        self,
        size: int = 1024,
        *,
        mode: str = "stretch",
        stride: int = 4,
        width_scale: float | None = None,
        prompt: PromptSampler | None = None,
        use_depth: bool = False,
        crop: str | None = None,
        mask_targets: bool = False,
        map_overlap: str = "last",
    ) -> None:
        if size % stride:
            raise ValueError(f"input size {size} must be a multiple of the output stride {stride}")
        if crop not in (None, "center"):
            raise ValueError(f"crop must be None or 'center', got {crop!r}")
        self.size = size
        self.mode = mode
        self.stride = stride
        self.width_scale = float(width_scale) if width_scale is not None else size / 2
        self.prompt = prompt if prompt is not None else PromptSampler("10points", seed=0)
        self.use_depth = use_depth
        self.crop = crop
        self.mask_targets = mask_targets
        self.map_overlap = map_overlap

    def __call__(self, sample: dict[str, Any], index: int) -> dict[str, Any]:
        h, w = sample["image"].shape[:2]
        box = center_crop_box(h, w) if self.crop == "center" else None
        s, geom = resize_sample(sample, self.size, self.mode, box)
        low = self.size // self.stride
        mask_low = _resize_nearest(s["mask"], (low, low))
        maps = draw_grasp_maps(
            s["grasps"],
            (low, low),
            width_scale=self.width_scale,
            stride=self.stride,
            mask=mask_low if self.mask_targets else None,
            overlap=self.map_overlap,
        )
        out: dict[str, Any] = {"image": normalize_image(s["image"])}
        if self.use_depth:
            if s.get("depth") is None:
                raise ValueError(f"sample {sample.get('id')!r} has no depth; load the dataset with depth=...")
            out["depth"] = normalize_depth(s["depth"])
        out["mask"] = torch.from_numpy(s["mask"].astype(np.float32))
        out["mask_lowres"] = torch.from_numpy(mask_low.astype(np.float32))
        out.update(maps.as_tensors())
        prompt = self.prompt(s["mask"], index)
        if prompt.point_coords is not None:
            out["point_coords"] = torch.from_numpy(prompt.point_coords)
            out["point_labels"] = torch.from_numpy(prompt.point_labels)
        if prompt.box is not None:
            out["box"] = torch.from_numpy(prompt.box)
        out["prompt"] = prompt
        out.update(
            grasps=s["grasps"],
            geometry=geom,
            key=sample.get("key"),
            id=sample.get("id"),
            split=sample.get("split"),
            text=sample.get("text"),
        )
        return out


class TransformedDataset(Dataset):
    """``dataset[i]`` passed through ``transform(sample, i)``; use with :func:`collate_grasp_batch`."""

    def __init__(self, dataset: Any, transform: GraspSampleTransform) -> None:
        self.dataset = dataset
        self.transform = transform

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.transform(self.dataset[index], index)


def collate_grasp_batch(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors (a batch must share its prompt structure); keep the rest as lists."""
    if not items:
        raise ValueError("cannot collate an empty batch")
    keys = set(items[0])
    for it in items[1:]:
        if set(it) != keys:
            raise ValueError(
                f"samples in one batch differ in fields ({sorted(keys ^ set(it))}): "
                "use one prompt mode per batch"
            )
    out: dict[str, Any] = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        if isinstance(vals[0], torch.Tensor):
            shapes = {tuple(v.shape) for v in vals}
            if len(shapes) > 1:
                raise ValueError(f"field {k!r} has different shapes in one batch: {sorted(shapes)}")
            out[k] = torch.stack(vals)
        else:
            out[k] = vals
    return out
