"""Prompt encoders: SAM/MobileSAM's (points, boxes, masks) and EfficientSAM's (points only).

Both share the random-Fourier positional encoding of SAM (a fixed Gaussian ``[2, 128]`` matrix, part
of the checkpoint). Coordinates are in model-input pixels (after the family's resize/pad, see
``sam.Transform``); both encoders shift them by +0.5 (pixel centres) and divide by the input size.

Labels (per point):

======  =====================================  =====================================
label   SAM / MobileSAM                        EfficientSAM
======  =====================================  =====================================
1       positive: PE + ``point_embeddings.1``   positive: PE + ``point_embeddings``
0       negative: PE + ``point_embeddings.0``   PE only: EfficientSAM has no negative
                                               embedding, so a 0 is a point "with no
                                               polarity" (its location still attends)
-1      padding: PE zeroed + ``not_a_point``   padding: PE + ``invalid_points`` (PE kept)
2 / 3   not accepted for points; pass boxes=   box top-left / bottom-right corner
======  =====================================  =====================================

Boxes (``[B, 4]`` XYXY) become two corner tokens in both families (SAM: ``point_embeddings.2/3``;
EfficientSAM: labels 2/3 after the points, which is how its official API takes boxes).

Both encoders compute their tokens from one *labelled-point* form, :func:`labelled_points`: the points,
SAM's padding point where there is no box, then each box as two points labelled 2 and 3. That form
(segment-anything's ONNX convention) is also the input of GraspSAM's exported decoder graph
(``graspsam.export``), so a prompt takes the same path through PyTorch and ONNX.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from graspsam.modeling.common import LayerNorm2d
from graspsam.modeling.fast_paths import fast_paths_enabled
from graspsam.structures.prompts import PromptError

__all__ = ["EfficientSamPromptEncoder", "PositionEmbeddingRandom", "SamPromptEncoder", "labelled_points"]

Points = tuple[torch.Tensor, torch.Tensor]


class PositionEmbeddingRandom(nn.Module):
    """Random Fourier features: ``[sin, cos](2π · (2p - 1) @ G)`` for p in [0, 1]²."""

    def __init__(self, num_pos_feats: int = 128, scale: float = 1.0) -> None:
        super().__init__()
        self.register_buffer("positional_encoding_gaussian_matrix", scale * torch.randn((2, num_pos_feats)))

    def _pe_encoding(self, coords: torch.Tensor) -> torch.Tensor:
        # Follow the matrix dtype so a half-precision model works (a no-op in float32).
        coords = 2 * coords.to(self.positional_encoding_gaussian_matrix.dtype) - 1
        coords = coords @ self.positional_encoding_gaussian_matrix
        coords = 2 * math.pi * coords
        return torch.cat([torch.sin(coords), torch.cos(coords)], dim=-1)

    def forward(self, size: tuple[int, int]) -> torch.Tensor:
        """Dense encoding of an ``h x w`` grid of cell centres, ``[C, h, w]``."""
        if not (fast_paths_enabled() and torch.is_inference_mode_enabled()):
            return self._dense(size)
        # The grid's encoding depends on the frozen matrix alone, yet every decoder call asked for
        # it again (~1.5 ms at 64 x 64 on CPU, per prompt on the CPU default of one prompt per call).
        # Kept for inference only (an inference tensor cannot enter autograd), and keyed on the
        # matrix's storage and version so that loading weights or moving the model refreshes it.
        g = self.positional_encoding_gaussian_matrix
        key = (tuple(size), g.device, g.dtype, g.data_ptr(), g._version)
        cached = self.__dict__.get("_dense_cache")
        if cached is None or cached[0] != key:
            cached = (key, self._dense(size))
            self.__dict__["_dense_cache"] = cached
        return cached[1]

    def _dense(self, size: tuple[int, int]) -> torch.Tensor:
        h, w = size
        device = self.positional_encoding_gaussian_matrix.device
        grid = torch.ones((h, w), device=device, dtype=torch.float32)
        y = (grid.cumsum(dim=0) - 0.5) / h
        x = (grid.cumsum(dim=1) - 0.5) / w
        return self._pe_encoding(torch.stack([x, y], dim=-1)).permute(2, 0, 1)

    def forward_with_coords(self, coords: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """Encode ``[B, N, 2]`` XY pixel coordinates of an image of ``image_size = (H, W)``."""
        coords = coords.to(torch.float32)
        coords = torch.stack([coords[..., 0] / image_size[1], coords[..., 1] / image_size[0]], dim=-1)
        return self._pe_encoding(coords)


def _check_points(points: Points, allowed: set[int]) -> tuple[torch.Tensor, torch.Tensor]:
    if not (isinstance(points, (tuple, list)) and len(points) == 2):
        raise PromptError("points must be a (coords [B, N, 2], labels [B, N]) pair")
    coords, labels = points
    if coords.ndim != 3 or coords.shape[-1] != 2:
        raise PromptError(f"point coords must be [B, N, 2], got {list(coords.shape)}")
    if labels.shape != coords.shape[:2]:
        raise PromptError(f"point labels must be [B, N] = {list(coords.shape[:2])}, got {list(labels.shape)}")
    # Meta tensors (shape-only FLOP counting) have no values to check.
    bad = set() if labels.is_meta else set(torch.unique(labels).tolist()) - allowed
    if bad:
        raise PromptError(f"point labels {sorted(bad)} not supported here; allowed: {sorted(allowed)}")
    return coords, labels


def _check_boxes(boxes: torch.Tensor) -> torch.Tensor:
    if boxes.ndim != 2 or boxes.shape[-1] != 4:
        raise PromptError(f"boxes must be [B, 4] (x0, y0, x1, y1), got {list(boxes.shape)}")
    return boxes


def labelled_points(
    coords: torch.Tensor | None,
    labels: torch.Tensor | None,
    boxes: torch.Tensor | None,
    *,
    pad_without_box: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points ``[B, N, 2]`` / ``[B, N]`` and boxes ``[B, 4]`` -> one labelled-point prompt ``(coords
    [B, T, 2] float32, labels [B, T] long)``: the points, a padding point (0, 0) labelled -1 when
    ``pad_without_box`` and there is no box (SAM's rule), then each box's corners labelled 2 and 3."""
    if coords is None and boxes is None:
        raise PromptError("a prompt needs points or a box")
    coords_list, labels_list = [], []
    if coords is not None:
        assert labels is not None
        coords_list.append(coords.to(torch.float32))
        labels_list.append(labels.to(torch.long))
        if pad_without_box and boxes is None:
            coords_list.append(coords.new_zeros((coords.shape[0], 1, 2), dtype=torch.float32))
            labels_list.append(torch.full((coords.shape[0], 1), -1, dtype=torch.long, device=coords.device))
    if boxes is not None:
        coords_list.append(boxes.to(torch.float32).reshape(-1, 2, 2))
        labels_list.append(torch.tensor([2, 3], device=boxes.device).expand(boxes.shape[0], 2))
    _batch_size(*coords_list)
    device = coords_list[0].device
    return torch.cat([c.to(device) for c in coords_list], dim=1), torch.cat(
        [lab.to(device) for lab in labels_list], dim=1
    )


def _batch_size(*tensors: torch.Tensor | None) -> int:
    sizes = {t.shape[0] for t in tensors if t is not None}
    if len(sizes) > 1:
        raise PromptError(f"points, boxes and masks disagree on the batch size: {sorted(sizes)}")
    return sizes.pop() if sizes else 1


class SamPromptEncoder(nn.Module):
    """SAM's prompt encoder (MobileSAM uses it unchanged).

    Returns ``(sparse [B, T, C], dense [B, C, h, w])``. Without a box, a padding point is appended to
    the points (SAM's rule, so 10 points give 11 tokens). Without a mask prompt, the dense output is
    ``no_mask_embed`` broadcast over the embedding grid; the mask decoder adds it to the image
    embedding.
    """

    pads_without_box = True  # labelled_points' rule for this family

    def __init__(
        self,
        embed_dim: int = 256,
        image_embedding_size: tuple[int, int] = (64, 64),
        input_image_size: tuple[int, int] = (1024, 1024),
        mask_in_chans: int = 16,
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.input_image_size = tuple(input_image_size)
        self.image_embedding_size = tuple(image_embedding_size)
        self.pe_layer = PositionEmbeddingRandom(embed_dim // 2)
        # 0 negative point, 1 positive point, 2 box top-left, 3 box bottom-right.
        self.point_embeddings = nn.ModuleList(nn.Embedding(1, embed_dim) for _ in range(4))
        self.not_a_point_embed = nn.Embedding(1, embed_dim)
        self.mask_input_size = (4 * image_embedding_size[0], 4 * image_embedding_size[1])
        self.mask_downscaling = nn.Sequential(
            nn.Conv2d(1, mask_in_chans // 4, kernel_size=2, stride=2),
            LayerNorm2d(mask_in_chans // 4),
            nn.GELU(),
            nn.Conv2d(mask_in_chans // 4, mask_in_chans, kernel_size=2, stride=2),
            LayerNorm2d(mask_in_chans),
            nn.GELU(),
            nn.Conv2d(mask_in_chans, embed_dim, kernel_size=1),
        )
        self.no_mask_embed = nn.Embedding(1, embed_dim)

    def get_dense_pe(self) -> torch.Tensor:
        """Positional encoding of the image-embedding grid, ``[1, C, h, w]``."""
        return self.pe_layer(self.image_embedding_size).unsqueeze(0)

    def embed_labelled_points(self, coords: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Tokens ``[B, T, C]`` of a :func:`labelled_points` prompt: labels -1 / 0 / 1 / 2 / 3 (padding,
        negative, positive, box top-left, box bottom-right). No validation: callers check first."""
        emb = self.pe_layer.forward_with_coords(coords.to(torch.float32) + 0.5, self.input_image_size)
        lab = labels[..., None]
        emb = torch.where(lab == -1, torch.zeros_like(emb), emb)
        emb = emb + (lab == -1) * self.not_a_point_embed.weight
        for i, embedding in enumerate(self.point_embeddings):
            emb = emb + (lab == i) * embedding.weight
        return emb

    def _embed_masks(self, masks: torch.Tensor) -> torch.Tensor:
        if masks.ndim != 4 or masks.shape[1] != 1 or tuple(masks.shape[2:]) != self.mask_input_size:
            raise PromptError(
                f"mask prompts must be [B, 1, {self.mask_input_size[0]}, "
                f"{self.mask_input_size[1]}] logits, got {list(masks.shape)}"
            )
        return self.mask_downscaling(masks)

    def forward(
        self,
        points: Points | None = None,
        boxes: torch.Tensor | None = None,
        masks: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        coords = labels = None
        if points is not None:
            coords, labels = _check_points(points, {-1, 0, 1})
        if boxes is not None:
            boxes = _check_boxes(boxes)
        bs = _batch_size(coords, boxes, masks)
        device = self.no_mask_embed.weight.device
        if coords is None and boxes is None:
            sparse = torch.empty((bs, 0, self.embed_dim), device=device)
        else:
            sparse = self.embed_labelled_points(*labelled_points(coords, labels, boxes, pad_without_box=True))
        if masks is not None:
            dense = self._embed_masks(masks)
        else:
            h, w = self.image_embedding_size
            dense = self.no_mask_embed.weight.reshape(1, -1, 1, 1).expand(bs, -1, h, w)
        return sparse, dense


class EfficientSamPromptEncoder(nn.Module):
    """EfficientSAM's prompt encoder: points (labels -1/0/1/2/3) only, no dense prompt.

    Returns ``(sparse [B, T, C], None)``; ``boxes`` are appended as two points labelled 2 and 3.
    No padding point is added here (EfficientSAM's own predictor pads to 6 points with -1, which
    ``Sam.predict_masks`` reproduces).
    """

    pads_without_box = False

    def __init__(
        self,
        embed_dim: int = 256,
        image_embedding_size: tuple[int, int] = (64, 64),
        input_image_size: tuple[int, int] = (1024, 1024),
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.input_image_size = tuple(input_image_size)
        self.image_embedding_size = tuple(image_embedding_size)
        self.pe_layer = PositionEmbeddingRandom(embed_dim // 2)
        self.invalid_points = nn.Embedding(1, embed_dim)
        self.point_embeddings = nn.Embedding(1, embed_dim)
        self.bbox_top_left_embeddings = nn.Embedding(1, embed_dim)
        self.bbox_bottom_right_embeddings = nn.Embedding(1, embed_dim)

    def get_dense_pe(self) -> torch.Tensor:
        return self.pe_layer(self.image_embedding_size).unsqueeze(0)

    def embed_labelled_points(self, coords: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Tokens ``[B, T, C]`` of a :func:`labelled_points` prompt (see the module docstring's table)."""
        emb = self.pe_layer.forward_with_coords(coords.to(torch.float32) + 0.5, self.input_image_size)
        lab = labels[..., None]
        emb = emb + (lab == -1) * self.invalid_points.weight
        emb = emb + (lab == 1) * self.point_embeddings.weight
        emb = emb + (lab == 2) * self.bbox_top_left_embeddings.weight
        emb = emb + (lab == 3) * self.bbox_bottom_right_embeddings.weight
        return emb

    def forward(
        self,
        points: Points | None = None,
        boxes: torch.Tensor | None = None,
        masks: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, None]:
        if masks is not None:
            raise PromptError("EfficientSAM takes no mask prompt")
        coords = labels = None
        if points is not None:
            coords, labels = _check_points(points, {-1, 0, 1, 2, 3})
        if boxes is not None:
            boxes = _check_boxes(boxes)
        if coords is None and boxes is None:
            raise PromptError("EfficientSAM needs at least one point or box prompt")
        prompt = labelled_points(coords, labels, boxes, pad_without_box=False)
        return self.embed_labelled_points(*prompt), None


def check_prompts(
    b: int,
    point_coords: torch.Tensor | None,
    point_labels: torch.Tensor | None,
    boxes: torch.Tensor | None,
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None, int]:
    """Validate batched prompts and flatten them to ``B * P`` rows (image-major)."""
    if point_coords is None and boxes is None:
        raise ValueError("a prompt is required: give point_coords (+ point_labels) and/or boxes")
    p = None
    coords = labels = flat_boxes = None
    if point_coords is not None:
        point_coords = torch.as_tensor(point_coords)
        if point_coords.ndim != 4 or point_coords.shape[-1] != 2 or point_coords.shape[0] != b:
            raise ValueError(f"point_coords must be [B={b}, P, N, 2], got {tuple(point_coords.shape)}")
        if not torch.isfinite(point_coords).all():
            raise ValueError("point_coords contains NaN or infinite values")
        p, n = point_coords.shape[1], point_coords.shape[2]
        if point_labels is None:
            point_labels = torch.ones(point_coords.shape[:3], dtype=torch.long)
        point_labels = torch.as_tensor(point_labels)
        if tuple(point_labels.shape) != tuple(point_coords.shape[:3]):
            raise ValueError(
                f"point_labels must be [B, P, N] = {tuple(point_coords.shape[:3])}, "
                f"got {tuple(point_labels.shape)}"
            )
        point_labels = point_labels.long()
        bad = ~torch.isin(point_labels, torch.tensor([-1, 0, 1], device=point_labels.device))
        if bad.any():
            raise ValueError(
                "point_labels must be 1 (fg), 0 (bg) or -1 (padding), "
                f"got {point_labels[bad].unique().tolist()}"
            )
        coords, labels = point_coords.reshape(b * p, n, 2), point_labels.reshape(b * p, n)
    elif point_labels is not None:
        raise ValueError("point_labels given without point_coords")
    if boxes is not None:
        boxes = torch.as_tensor(boxes)
        if boxes.ndim != 3 or boxes.shape[-1] != 4 or boxes.shape[0] != b:
            raise ValueError(f"boxes must be [B={b}, P, 4] XYXY, got {tuple(boxes.shape)}")
        if p is not None and boxes.shape[1] != p:
            raise ValueError(f"point_coords has P={p} prompts per image but boxes has {boxes.shape[1]}")
        if not torch.isfinite(boxes).all():
            raise ValueError("boxes contains NaN or infinite values (every prompt of a call needs a box)")
        if ((boxes[..., 2] < boxes[..., 0]) | (boxes[..., 3] < boxes[..., 1])).any():
            raise ValueError("boxes must be XYXY with x_max >= x_min and y_max >= y_min")
        p = boxes.shape[1]
        flat_boxes = boxes.reshape(b * p, 4)
    elif labels is not None and not (labels >= 0).any(dim=1).all():
        raise ValueError("a prompt has only padding points (label -1) and no box")
    assert p is not None
    if p < 1:
        raise ValueError("at least one prompt per image is required (P >= 1)")
    return coords, labels, flat_boxes, p


def labelled_prompts(
    b: int,
    point_coords: torch.Tensor | None,
    point_labels: torch.Tensor | None,
    boxes: torch.Tensor | None,
    *,
    pad_without_box: bool,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``decode``'s prompts, validated (:func:`check_prompts`), in the labelled-point form of
    ``prompt_encoder.labelled_points``: ``(coords [B, P, T, 2], labels [B, P, T])``, what
    ``decode_labelled_points`` and the exported decoder graph take."""
    coords, labels, flat_boxes, p = check_prompts(b, point_coords, point_labels, boxes)
    coords, labels = labelled_points(
        None if coords is None else coords.to(device),
        None if labels is None else labels.to(device),
        None if flat_boxes is None else flat_boxes.to(device),
        pad_without_box=pad_without_box,
    )
    return coords.view(b, p, -1, 2), labels.view(b, p, -1)
