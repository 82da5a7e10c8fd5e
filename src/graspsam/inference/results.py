"""What one prompt on one image gives back: mask, grasp maps, ranked grasps, timings.

Shaped like Ultralytics' ``Results``: the data in original image pixels, plus ``.plot()``,
``.save()``, ``.to_dict()`` / ``.to_json()`` / ``from_dict``, ``.to_supervision()`` and ``.to_poses()``
for a robot.

Maps are kept at the model's output resolution (1/4 of the model input), cropped to the part that
covers the image; ``maps_scale`` = original pixels per map pixel in (x, y). ``quality`` is in [0, 1],
``angle`` in radians (package convention, measured in the model-input frame, which differs from the
image's only when the model stretched a non-square image), ``width`` is the opening in original pixels
along x. :meth:`GraspResult.map_at_image_size` resizes one to the image. With object zoom
(``GraspPredictor(zoom=k)``) the answer comes from a crop (``zoom_box``, original pixels): its maps
cover that crop, starting at ``maps_origin``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from graspsam.inference.poses import grasps_to_poses
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt

MAP_NAMES = ("quality", "angle", "width")

# Tableau-like colours, so several objects on one image stay distinguishable.
PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


def mask_to_rle(mask: np.ndarray) -> dict[str, Any]:
    """(H, W) bool -> uncompressed run lengths over the row-major pixels, starting with a 0-run."""
    flat = np.asarray(mask, dtype=bool).reshape(-1)
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0, *counts]
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "order": "row-major", "counts": counts}


def rle_to_mask(rle: dict[str, Any]) -> np.ndarray:
    h, w = (int(v) for v in rle["size"])
    counts = np.asarray(rle["counts"], dtype=np.int64)
    if counts.sum() != h * w:
        raise ValueError(f"mask RLE counts sum to {counts.sum()}, expected {h}x{w}={h * w}")
    values = np.arange(len(counts)) % 2 == 1
    return np.repeat(values, counts).reshape(h, w)


def draw_grasps(
    image: np.ndarray,
    grasps: Grasps,
    mask: np.ndarray | None = None,
    *,
    color: tuple[int, int, int] = PALETTE[0],
    mask_alpha: float = 0.45,
    line_width: int | None = None,
    max_grasps: int | None = None,
    prompt: Prompt | None = None,
) -> np.ndarray:
    """Draw a mask and grasp rectangles onto a copy of ``image`` (HWC uint8 RGB).

    Jaws (the rectangle sides across the closing axis) are drawn thick in red, the opening sides in the
    object colour, the best grasp's centre as a dot; prompts as green (fg) / red (bg) dots and a box.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be HWC uint8 RGB, got shape {img.shape} dtype {img.dtype}")
    out = img.astype(np.float32)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        out[m] = out[m] * (1 - mask_alpha) + np.asarray(color, np.float32) * mask_alpha
    canvas = Image.fromarray(out.round().clip(0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(canvas)
    lw = line_width or max(1, round(max(img.shape[:2]) / 320))
    n = len(grasps) if max_grasps is None else min(len(grasps), max_grasps)
    for i in reversed(range(n)):  # best last, so it is drawn on top
        c = [tuple(p) for p in grasps.corners[i].tolist()]
        side = color if i else (255, 255, 0)
        draw.line([c[0], c[1]], fill=side, width=lw)
        draw.line([c[2], c[3]], fill=side, width=lw)
        draw.line([c[1], c[2]], fill=(220, 20, 20), width=2 * lw)
        draw.line([c[3], c[0]], fill=(220, 20, 20), width=2 * lw)
    if n:
        x, y = grasps.center[0]
        r = 2 * lw
        draw.ellipse([x - r, y - r, x + r, y + r], fill=(255, 255, 0))
    if prompt is not None:
        if prompt.box is not None:
            draw.rectangle(prompt.box.tolist(), outline=(0, 255, 0), width=lw)
        if prompt.point_coords is not None:
            for (x, y), lab in zip(prompt.point_coords.tolist(), prompt.point_labels.tolist()):
                r = 3 * lw
                fill = (0, 220, 0) if lab == 1 else (230, 0, 0)
                draw.ellipse([x - r, y - r, x + r, y + r], fill=fill, outline=(255, 255, 255))
    return np.asarray(canvas)


@dataclass
class GraspResult:
    """Grasps for one prompt on one image, everything in original image pixels.

    Attributes:
        grasps: ranked by quality, best first (centre, angle, width = opening, jaw, quality, corners).
        mask: (H, W) bool, the segmented (refined) object mask.
        mask_score: mean mask probability inside the mask (0 when the mask is empty).
        maps: ``quality`` / ``angle`` / ``width`` float32 maps at the model's output resolution.
        maps_scale: original pixels per map pixel, (sx, sy).
        maps_origin: original pixel (x, y) where the maps start: (0, 0), or the zoom crop's corner.
        zoom_box: with object zoom, the crop (x0, y0, x1, y1) the grasps and mask were predicted on.
        prompt: the prompt that produced this (for text prompts: the grounded box, text in ``meta``).
        timings: milliseconds: ``preprocess``, ``encode`` (shared by all prompts on the image),
            ``decode`` and ``postprocess`` (per prompt: a batched call's time divided by its size).
        image: the RGB image, kept by reference for :meth:`plot` (not serialised).
    """

    grasps: Grasps
    mask: np.ndarray
    image_size: tuple[int, int]
    mask_score: float = 0.0
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    maps_scale: tuple[float, float] = (1.0, 1.0)
    maps_origin: tuple[int, int] = (0, 0)
    zoom_box: tuple[int, int, int, int] | None = None
    prompt: Prompt | None = None
    timings: dict[str, float] = field(default_factory=dict)
    detection: dict[str, Any] | None = None  # text prompts: grounded box, score, phrase
    image: np.ndarray | None = field(default=None, repr=False, compare=False)
    depth: np.ndarray | None = field(default=None, repr=False, compare=False)  # from set_image(depth=)

    def __len__(self) -> int:
        return len(self.grasps)

    @property
    def best(self) -> Grasps:
        return self.grasps[:1]

    @property
    def speed(self) -> dict[str, float]:
        """Ultralytics' name for :attr:`timings`."""
        return self.timings

    def map_at_image_size(self, name: str) -> np.ndarray:
        """One of :data:`MAP_NAMES` resized (nearest) to the (H, W) image (0 outside a zoom crop)."""
        if name not in self.maps:
            raise KeyError(f"no map {name!r}; available: {sorted(self.maps)}")
        m = self.maps[name]
        h, w = self.image_size
        x0, y0 = self.maps_origin
        x1, y1 = self.zoom_box[2:] if self.zoom_box is not None else (w, h)
        out = np.zeros((h, w), m.dtype)
        rows = np.minimum((np.arange(y1 - y0) + 0.5) / self.maps_scale[1], m.shape[0] - 1).astype(np.int64)
        cols = np.minimum((np.arange(x1 - x0) + 0.5) / self.maps_scale[0], m.shape[1] - 1).astype(np.int64)
        out[y0:y1, x0:x1] = m[rows[:, None], cols[None, :]]
        return out

    # --- drawing ------------------------------------------------------------------------------
    def plot(
        self,
        image: np.ndarray | None = None,
        *,
        max_grasps: int | None = None,
        color: tuple[int, int, int] = PALETTE[0],
        show_prompt: bool = True,
    ) -> np.ndarray:
        """The image with the mask and grasp rectangles drawn on it (HWC uint8 RGB)."""
        img = self.image if image is None else image
        if img is None:
            raise ValueError("plot needs the image: this result has none attached, pass image=")
        if tuple(np.asarray(img).shape[:2]) != tuple(self.image_size):
            raise ValueError(f"image shape {np.asarray(img).shape[:2]} does not match {self.image_size}")
        return draw_grasps(
            img,
            self.grasps,
            self.mask,
            color=color,
            max_grasps=max_grasps,
            prompt=self.prompt if show_prompt else None,
        )

    def save(self, path: str | Path, image: np.ndarray | None = None) -> Path:
        """Write the overlay (``.png``, ``.jpg``...) or the JSON (``.json``); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix.lower() == ".json":
            path.write_text(self.to_json(indent=2) + "\n")
        else:
            Image.fromarray(self.plot(image)).save(path)
        return path

    # --- interop ------------------------------------------------------------------------------
    def to_supervision(self, include_mask: bool = True) -> Any:
        """The grasps as a ``supervision.Detections``, one detection per grasp, best first.

        ``xyxy`` is each rectangle's axis-aligned bound (not clipped to the image), ``confidence`` its
        quality, ``class_id`` 0 (``data["class_name"]`` ``"grasp"``), ``data["xyxyxyxy"]`` its corners
        (supervision's oriented-box key, which ``sv.OrientedBoxAnnotator`` draws), ``data["angle"]``
        (radians, this package's convention), ``data["width"]`` (opening) and ``data["jaw"]`` in pixels;
        ``mask`` repeats the object's mask for each grasp (``include_mask=False`` leaves it out).
        Needs ``pip install supervision``.
        """
        try:
            import supervision as sv
            from supervision.config import ORIENTED_BOX_COORDINATES
        except ImportError as exc:
            raise ImportError(
                f"to_supervision needs the supervision package (pip install supervision): {exc}"
            ) from None
        g = self.grasps
        corners = g.corners.astype(np.float32)
        xyxy = np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=1).reshape(-1, 4)
        mask = np.repeat(np.asarray(self.mask, bool)[None], len(g), axis=0) if include_mask else None
        return sv.Detections(
            xyxy=xyxy,
            mask=mask,
            confidence=g.quality.astype(np.float32),
            class_id=np.zeros(len(g), int),  # one class, so annotators colour by class out of the box
            data={ORIENTED_BOX_COORDINATES: corners, "angle": g.angle.copy(), "width": g.width.copy(),
                  "jaw": g.jaw.copy(), "class_name": np.array(["grasp"] * len(g))},
        )

    # --- serialisation ------------------------------------------------------------------------
    def to_dict(self, include_maps: bool = False, include_mask: bool = True) -> dict[str, Any]:
        """JSON-ready dict. The mask is run-length encoded; maps only on request (they are large)."""
        out: dict[str, Any] = {
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "prompt": None if self.prompt is None else self.prompt.to_dict(),
            "grasps": Grasps.to_dict(self.grasps)["grasps"],
            "mask_score": float(self.mask_score),
            "mask_area": int(np.count_nonzero(self.mask)),
            "timings_ms": {k: float(v) for k, v in self.timings.items()},
            "detection": self.detection,
        }
        if self.zoom_box is not None:
            out["zoom_box"] = [int(v) for v in self.zoom_box]
        if include_mask:
            out["mask"] = mask_to_rle(self.mask)
        if include_maps and self.maps:
            out["maps_scale"] = [float(s) for s in self.maps_scale]
            out["maps_origin"] = [int(v) for v in self.maps_origin]
            out["maps"] = {
                k: {"shape": list(v.shape), "data": np.asarray(v, np.float32).reshape(-1).tolist()}
                for k, v in self.maps.items()
            }
        return out

    def to_json(self, indent: int | None = None, **kwargs: Any) -> str:
        return json.dumps(self.to_dict(**kwargs), indent=indent, allow_nan=False)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GraspResult:
        h, w = (int(v) for v in data["image_size"])
        mask = rle_to_mask(data["mask"]) if "mask" in data else np.zeros((h, w), dtype=bool)
        prompt = None
        if data.get("prompt"):
            p = data["prompt"]
            geometric = p.get("box") is not None or p.get("point_coords") is not None
            prompt = Prompt(
                point_coords=p.get("point_coords"),
                point_labels=p.get("point_labels"),
                box=p.get("box"),
                text=None if geometric else p.get("text"),
            )
        maps = {
            k: np.asarray(v["data"], dtype=np.float32).reshape(v["shape"])
            for k, v in data.get("maps", {}).items()
        }
        return cls(
            grasps=Grasps.from_dict({"grasps": data["grasps"]}),
            mask=mask,
            image_size=(h, w),
            mask_score=float(data.get("mask_score", 0.0)),
            maps=maps,
            maps_scale=tuple(data.get("maps_scale", (1.0, 1.0))),
            maps_origin=tuple(int(v) for v in data.get("maps_origin", (0, 0))),
            zoom_box=tuple(int(v) for v in data["zoom_box"]) if data.get("zoom_box") else None,
            prompt=prompt,
            timings=dict(data.get("timings_ms", {})),
            detection=data.get("detection"),
        )

    @classmethod
    def from_json(cls, text: str) -> GraspResult:
        return cls.from_dict(json.loads(text))

    # --- robot --------------------------------------------------------------------------------
    def to_poses(
        self,
        depth: np.ndarray | None,
        intrinsics: Any,
        *,
        depth_scale: float = 1.0,
        use_mask: bool = True,
        **kwargs: Any,
    ) -> list:
        """Each grasp as a 6-DoF :class:`~graspsam.inference.poses.GraspPose` (camera optical frame).

        ``depth`` is (H, W) like the image (``None``: the one given to ``set_image``),
        ``depth * depth_scale`` = metres. Depth is read inside the mask (``use_mask``). Other keywords
        go to :func:`~graspsam.inference.poses.grasps_to_poses` (``window``, ``approach``,
        ``gripper_rotation``, ``T_base_cam``, ``depth_offset_m``).
        """

        if depth is None:
            if self.depth is None:
                raise ValueError("no depth: pass depth= here or to set_image(image, depth=...)")
            depth = self.depth
        depth = np.asarray(depth)
        if depth.shape[:2] != tuple(self.image_size):
            raise ValueError(f"depth shape {depth.shape[:2]} does not match the image {self.image_size}")
        mask = self.mask if use_mask and self.mask.any() else None
        return grasps_to_poses(self.grasps, depth, intrinsics, mask=mask, depth_scale=depth_scale, **kwargs)
