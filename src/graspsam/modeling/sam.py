"""The ``Sam`` wrapper: image encoder + prompt encoder + mask decoder, with each family's own
preprocessing and a plain SAM mask-prediction path.

Preprocessing (binding, see ``docs/backbones.md``):

* ``mobile_sam`` (SAM's ``ResizeLongestSide`` + ``Sam.preprocess``): resize so the longest side is
  S (new side = ``int(old * S / max(H, W) + 0.5)``) with **PIL bilinear** on the uint8 image (SAM
  does this through torchvision's PIL path, so PIL's antialiasing on downscale applies), normalise on
  the 0-255 scale with mean (123.675, 116.28, 103.53) / std (58.395, 57.12, 57.375), then zero-pad
  bottom/right to S x S (after normalising, so the pad is 0 in normalised units).
* ``efficient_sam`` (``EfficientSam.preprocess``): scale to 0-1, ``F.interpolate`` bilinear
  (align_corners=False, no antialias) to S x S, aspect ratio **not** kept, no padding, normalise
  with ImageNet mean (0.485, 0.456, 0.406) / std (0.229, 0.224, 0.225).

Prompt coordinates follow the same map: ``Transform.apply_coords`` multiplies x by (new_w / W) and y
by (new_h / H) (for MobileSAM new_w/new_h are the rounded resized sides, as in SAM).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import nn

from graspsam.structures.prompts import PromptError

__all__ = ["FAMILIES", "Sam", "Transform", "make_transform", "preprocess_image"]

FAMILIES = ("mobile_sam", "efficient_sam")

# SAM's constants (0-255 scale). EfficientSAM's 0-1 ImageNet constants are the same numbers / 255.
SAM_PIXEL_MEAN = (123.675, 116.28, 103.53)
SAM_PIXEL_STD = (58.395, 57.12, 57.375)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# EfficientSAM's predictor always feeds the decoder this many points, padding with label -1
# (``decoder_max_num_input_points`` in the official builder).
EFFICIENT_SAM_NUM_POINTS = 6


def resized_longest_side(height: int, width: int, target: int) -> tuple[int, int]:
    """SAM's ``ResizeLongestSide.get_preprocess_shape``: ``(new_h, new_w)``, rounded half up."""
    scale = target * 1.0 / max(height, width)
    return int(height * scale + 0.5), int(width * scale + 0.5)


@dataclass(frozen=True)
class Transform:
    """Maps coordinates between an original image and the S x S model input, both ways.

    Attributes:
        original_size: ``(H, W)`` of the image given to ``Sam.preprocess``.
        img_size: S, the side of the square model input.
        mode: ``"resize_longest"`` (MobileSAM: resize + zero pad) or ``"stretch"`` (EfficientSAM).
    """

    original_size: tuple[int, int]
    img_size: int
    mode: str

    def __post_init__(self) -> None:
        if self.mode not in ("resize_longest", "stretch"):
            raise ValueError(f"unknown transform mode {self.mode!r}")
        h, w = self.original_size
        if h <= 0 or w <= 0:
            raise ValueError(f"original_size must be positive, got {self.original_size}")

    @property
    def input_size(self) -> tuple[int, int]:
        """``(h, w)`` of the image content inside the model input (the rest is padding)."""
        if self.mode == "stretch":
            return self.img_size, self.img_size
        return resized_longest_side(*self.original_size, self.img_size)

    @property
    def scale_xy(self) -> tuple[float, float]:
        h, w = self.original_size
        ih, iw = self.input_size
        return iw / w, ih / h

    def apply_coords(self, coords: np.ndarray, pixel_centres: bool = False) -> np.ndarray:
        """Original-pixel XY ``[..., 2]`` -> model-input pixels (float64).

        ``pixel_centres=False``: SAM's map, ``x * sx`` (what the official predictors do).
        ``pixel_centres=True``: integer coordinates are pixel centres, ``(x + 0.5) * sx - 0.5``, so a
        click stays on the same image content at any scale (:class:`GraspPredictor`, whose grasp maps
        and camera intrinsics use the same convention)."""
        coords = np.array(coords, dtype=np.float64)
        if coords.shape[-1:] != (2,):
            raise PromptError(f"coordinates must have a last axis of 2 (x, y), got shape {coords.shape}")
        scale = np.array(self.scale_xy, dtype=np.float64)
        return (coords + 0.5) * scale - 0.5 if pixel_centres else coords * scale

    def apply_boxes(self, boxes: np.ndarray, pixel_centres: bool = False) -> np.ndarray:
        """Original-pixel XYXY ``[..., 4]`` -> model-input pixels (corners as :meth:`apply_coords`)."""
        boxes = np.asarray(boxes, dtype=np.float64)
        if boxes.shape[-1:] != (4,):
            raise PromptError(f"boxes must have a last axis of 4 (x0, y0, x1, y1), got shape {boxes.shape}")
        corners = boxes.reshape(*boxes.shape[:-1], 2, 2)
        return self.apply_coords(corners, pixel_centres).reshape(boxes.shape)

    def inverse_coords(self, coords: np.ndarray) -> np.ndarray:
        """Model-input XY ``[..., 2]`` -> original pixels."""
        coords = np.array(coords, dtype=np.float64)
        sx, sy = self.scale_xy
        coords[..., 0] /= sx
        coords[..., 1] /= sy
        return coords

    def inverse_boxes(self, boxes: np.ndarray) -> np.ndarray:
        boxes = np.asarray(boxes, dtype=np.float64)
        return self.inverse_coords(boxes.reshape(*boxes.shape[:-1], 2, 2)).reshape(boxes.shape)

    def to_dict(self) -> dict:
        return {
            "original_size": list(self.original_size),
            "img_size": self.img_size,
            "mode": self.mode,
            "input_size": list(self.input_size),
        }


def _check_image(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array (H, W, 3) uint8 RGB, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 (0-255), got {image.dtype}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image is empty: shape {image.shape}")
    return image


def make_transform(family: str, img_size: int, original_size: tuple[int, int]) -> Transform:
    """The coordinate map of a ``family`` model with an S = ``img_size`` input."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    mode = "resize_longest" if family == "mobile_sam" else "stretch"
    return Transform(tuple(int(v) for v in original_size), img_size, mode)


def _normalise(x: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    return (x - x.new_tensor(mean).view(1, 3, 1, 1)) / x.new_tensor(std).view(1, 3, 1, 1)


def preprocess_image(
    image: np.ndarray, family: str, img_size: int, device: torch.device | str | None = None
) -> tuple[torch.Tensor, Transform]:
    """A family's preprocessing (the module docstring): uint8 HWC RGB -> (``[1, 3, S, S]`` float32,
    Transform). A function of the family and size alone, so an exported model (``graspsam.export``)
    is fed exactly what the PyTorch model is."""
    image = _check_image(image)
    transform = make_transform(family, img_size, image.shape[:2])
    s = img_size
    if family == "mobile_sam":
        mean, std = SAM_PIXEL_MEAN, SAM_PIXEL_STD
        h, w = transform.input_size
        if (h, w) != image.shape[:2]:
            image = np.asarray(Image.fromarray(image).resize((w, h), Image.BILINEAR))
        x = _normalise(torch.tensor(image, device=device).permute(2, 0, 1)[None].float(), mean, std)
        x = F.pad(x, (0, s - w, 0, s - h))
    else:
        mean, std = IMAGENET_MEAN, IMAGENET_STD
        x = torch.tensor(image, device=device).permute(2, 0, 1)[None].float()
        x = x / 255.0
        if x.shape[-2:] != (s, s):
            x = F.interpolate(x, (s, s), mode="bilinear", align_corners=False)
        x = _normalise(x, mean, std)
    return x, transform


class Sam(nn.Module):
    """A Segment Anything model of one family (``mobile_sam`` or ``efficient_sam``).

    ``image_encoder(x) -> (embedding [B, 256, S/16, S/16], interm)``, ``prompt_encoder(points=...,
    boxes=...) -> (sparse, dense | None)``, ``mask_decoder(...)``; see ``docs/architecture.md``.
    Build instances with :func:`graspsam.modeling.build_sam`.
    """

    mask_threshold: float = 0.0

    def __init__(
        self,
        image_encoder: nn.Module,
        prompt_encoder: nn.Module,
        mask_decoder: nn.Module,
        family: str,
        img_size: int,
    ) -> None:
        super().__init__()
        if family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
        self.image_encoder = image_encoder
        self.prompt_encoder = prompt_encoder
        self.mask_decoder = mask_decoder
        self.family = family
        self.img_size = img_size
        if family == "mobile_sam":
            mean, std = SAM_PIXEL_MEAN, SAM_PIXEL_STD
        else:
            mean, std = IMAGENET_MEAN, IMAGENET_STD
        # Not persistent: not part of the official checkpoints.
        self.register_buffer("pixel_mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    @property
    def device(self) -> torch.device:
        return self.pixel_mean.device

    @property
    def embedding_size(self) -> int:
        return self.img_size // 16

    # ------------------------------------------------------------------ preprocessing
    def make_transform(self, original_size: tuple[int, int]) -> Transform:
        return make_transform(self.family, self.img_size, original_size)

    def preprocess(self, image: np.ndarray) -> tuple[torch.Tensor, Transform]:
        """uint8 HWC RGB image -> (normalised ``[1, 3, S, S]`` float32 tensor on the model's device,
        Transform)."""
        return preprocess_image(image, self.family, self.img_size, device=self.device)

    def postprocess_masks(self, masks: torch.Tensor, transform: Transform) -> torch.Tensor:
        """Low-res mask logits ``[B, M, h, w]`` -> logits at the original image size.

        MobileSAM (SAM): bilinear to S x S, crop the padding, bilinear to (H, W).
        EfficientSAM: bicubic straight to (H, W), as its official forward does.
        """
        if self.family == "mobile_sam":
            masks = F.interpolate(masks, (self.img_size, self.img_size), mode="bilinear", align_corners=False)
            h, w = transform.input_size
            masks = masks[..., :h, :w]
            return F.interpolate(masks, transform.original_size, mode="bilinear", align_corners=False)
        return F.interpolate(masks, transform.original_size, mode="bicubic", align_corners=False)

    # ------------------------------------------------------------------ prediction
    def predict_masks(
        self,
        embedding: torch.Tensor,
        points: tuple[torch.Tensor, torch.Tensor] | None = None,
        boxes: torch.Tensor | None = None,
        multimask_output: bool = False,
        pad_points: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Plain SAM mask prediction from a computed image embedding.

        Args:
            embedding: ``[B, 256, S/16, S/16]`` (or ``[1, ...]`` shared by all prompts).
            points: ``(coords [P, N, 2], labels [P, N])`` in model-input pixels.
            boxes: ``[P, 4]`` XYXY in model-input pixels.
            multimask_output: 3 masks per prompt instead of 1.
            pad_points: EfficientSAM only: pad the points (box corners included) to 6 with label -1,
                as EfficientSAM's own ``predict_masks`` does (its outputs depend on it). Prompts with
                more than 6 points are kept whole (the official code would truncate them).

        Returns:
            ``(mask_logits [P, M, S/4, S/4], iou_scores [P, M])`` with M = 3 or 1.
        """
        if points is None and boxes is None:
            raise PromptError("predict_masks needs points, a box, or both")
        if self.family == "efficient_sam":
            coords_l, labels_l = [], []
            if points is not None:
                coords_l.append(points[0].to(self.device, torch.float32))
                labels_l.append(points[1].to(self.device, torch.long))
            if boxes is not None:
                if boxes.ndim != 2 or boxes.shape[-1] != 4:
                    raise PromptError(f"boxes must be [P, 4], got {list(boxes.shape)}")
                coords_l.append(boxes.to(self.device, torch.float32).reshape(-1, 2, 2))
                labels_l.append(torch.tensor([[2, 3]], device=self.device).expand(boxes.shape[0], 2))
            if len({c.shape[0] for c in coords_l}) > 1:
                raise PromptError("points and boxes disagree on the number of prompts")
            coords = torch.cat(coords_l, dim=1)
            labels = torch.cat(labels_l, dim=1)
            n = coords.shape[1]
            if pad_points and n < EFFICIENT_SAM_NUM_POINTS:
                coords = F.pad(coords, (0, 0, 0, EFFICIENT_SAM_NUM_POINTS - n), value=-1.0)
                labels = F.pad(labels, (0, EFFICIENT_SAM_NUM_POINTS - n), value=-1)
            sparse, dense = self.prompt_encoder(points=(coords, labels))
        else:
            if points is not None:
                points = (points[0].to(self.device, torch.float32), points[1].to(self.device))
            if boxes is not None:
                boxes = boxes.to(self.device, torch.float32)
            sparse, dense = self.prompt_encoder(points=points, boxes=boxes)
        return self.mask_decoder(
            embedding, self.prompt_encoder.get_dense_pe(), sparse, dense, multimask_output=multimask_output
        )

    @torch.no_grad()
    def predict(
        self,
        image: np.ndarray,
        point_coords: np.ndarray | None = None,
        point_labels: np.ndarray | None = None,
        box: np.ndarray | None = None,
        multimask_output: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One image, one prompt, original pixels in and out (like SAM's ``SamPredictor.predict``).

        Returns ``(masks [M, H, W] bool, iou_scores [M], low_res_logits [M, S/4, S/4])``.
        """
        x, transform = self.preprocess(image)
        embedding, _ = self.image_encoder(x)
        points = None
        if point_coords is not None:
            if point_labels is None:
                raise PromptError("point_labels are required with point_coords")
            coords = transform.apply_coords(np.asarray(point_coords).reshape(-1, 2))
            labels = np.asarray(point_labels).reshape(-1)
            if labels.shape[0] != coords.shape[0]:
                raise PromptError(f"{coords.shape[0]} points but {labels.shape[0]} labels")
            points = (
                torch.as_tensor(coords, dtype=torch.float32)[None],
                torch.as_tensor(labels, dtype=torch.long)[None],
            )
        boxes = None
        if box is not None:
            boxes = torch.as_tensor(transform.apply_boxes(np.asarray(box).reshape(4)), dtype=torch.float32)[
                None
            ]
        low_res, iou = self.predict_masks(embedding, points, boxes, multimask_output)
        masks = self.postprocess_masks(low_res, transform)[0] > self.mask_threshold
        return masks.cpu().numpy(), iou[0].cpu().numpy(), low_res[0].cpu().numpy()

    def forward(
        self,
        images: torch.Tensor,
        points: tuple[torch.Tensor, torch.Tensor] | None = None,
        boxes: torch.Tensor | None = None,
        multimask_output: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Preprocessed ``[B, 3, S, S]`` images, one prompt per image -> (mask logits, IoU)."""
        embedding, _ = self.image_encoder(images)
        return self.predict_masks(embedding, points, boxes, multimask_output)
