"""``GraspPredictor``: segment-anything's predictor, for grasps.

::

    predictor = GraspPredictor(build_graspsam("graspsam_mobile_sam_rein"))   # or from_pretrained(path)
    predictor.set_image(rgb)                          # HWC uint8; encodes once
    res = predictor.predict(point_coords=[[412, 230]], point_labels=[1], top_k=5)
    res.grasps, res.mask, res.plot(), res.to_json(), res.to_poses(depth, K, depth_scale=0.001)
    many = predictor.predict_batch([{"box": [...]}, {"point_coords": [[x, y]]}])  # one decoder call

Everything the user passes and gets back is in original image pixels; resizing, padding and the
coordinate mapping stay inside. The image embedding and the prompt-independent half of the decoder
(``ImageFeatures``) are computed once in :meth:`GraspPredictor.set_image`; each prompt then costs only
the prompt encoder, the two-way transformer and the heads, and several prompts share one batched call.

Post-processing (maps -> ranked grasps, :mod:`graspsam.inference.postprocess`) follows the official
recipe; ``postprocess="paper"`` decodes exactly as the official eval.py does. ``mask_gate=True`` keeps
only grasps inside the predicted mask (the official code ignores the mask).

Not thread-safe: one predictor holds one image; the server serialises calls with a lock.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from graspsam.inference.language import CATEGORY_AGNOSTIC_PROMPT, GroundingDINO, NoObjectDetected
from graspsam.inference.loading import load_model
from graspsam.inference.postprocess import PostprocessConfig, maps_to_results
from graspsam.inference.results import GraspResult
from graspsam.modeling.sam import Transform
from graspsam.structures.dihedral import DIHEDRAL, apply_dihedral
from graspsam.structures.prompts import Prompt, PromptError, as_prompt
from graspsam.utils.images import as_rgb_uint8

PRECISIONS = ("float32", "bfloat16", "int8")
# Prompts per decoder call on a CPU under decoder_batch_size="auto" (measured, docs/inference.md).
CPU_DECODER_BATCH_SIZE = 1


class NoImageError(RuntimeError):
    """``predict`` was called before ``set_image``."""


@dataclass
class ImageState:
    """Everything ``set_image`` computed; swap images without re-encoding via ``set_image_state``."""

    features: Any
    image: np.ndarray
    depth: np.ndarray | None
    original_size: tuple[int, int]
    transform: Transform  # original <-> model-input pixels (the model's preprocessing)
    timings: dict[str, float] = field(default_factory=dict)
    # With test-time augmentation: the features of the model input under symmetries 1..7
    # (graspsam.structures.grasp_maps.dihedral_points); ``features`` is symmetry 0.
    tta_features: list[Any] | None = None

    @property
    def scale(self) -> tuple[float, float]:
        """Model-input pixels per original pixel, (sx, sy)."""
        sx, sy = self.transform.scale_xy
        return float(sx), float(sy)


class GraspPredictor:
    """Encode an image once, then ask for grasps with points, boxes or text.

    Args:
        model: a ``GraspSAM`` (``preprocess``, ``encode_image``, ``decode``, ``width_scale``).
        device: where to run; default: the model's device.
        text_detector: a text -> boxes grounder (e.g. :class:`graspsam.inference.language.GroundingDINO`)
            for ``text=`` prompts; built lazily with default weights on the first text prompt if None.
        postprocess: :class:`PostprocessConfig`, a mapping of its fields (for configs and the CLI's
            ``--model-arg 'postprocess={"threshold": 0.1}'``), or a preset name:
            ``"default"`` or ``"paper"`` (the official eval.py decoding, :data:`POSTPROCESS_PRESETS`).
        mask_threshold: mask logit threshold (SAM: 0.0).
        mask_gate: keep only grasp peaks inside the predicted mask.
        precision: ``"float32"``, ``"bfloat16"`` (autocast; CPUs with AVX512-BF16/AMX, GPUs; without
            them the predictor warns and runs float32) or ``"int8"`` (CPU: the encoder's linears int8,
            in place, not float32-exact; :mod:`graspsam.modeling.quantization`).
        channels_last: store the model's conv weights and the input NHWC. Same numbers (within a
            few ulps), faster oneDNN convolutions on CPU (measured here: encoder 1.2x in float32,
            2x under bfloat16 autocast). Converts the given model in place.
        decoder_batch_size: at most this many prompts per decoder call (None: all prompts of one
            shape in one call; ``"auto"``, the default: ``CPU_DECODER_BATCH_SIZE`` on a CPU, all on
            other devices). The decoder's per-prompt work does not shrink with batching; on a CPU
            the 64 x 256 x 256 activations of a batch of 10 prompts overflow the caches, so small
            chunks are faster (docs/inference.md has the measurements); on a GPU batching wins.
        zoom: object zoom, ``k >= 1`` (0 or None: off). Each prompt is first answered on the whole
            image; the image is then cropped to a square ``zoom`` times the longer side of that mask's
            box (containing the prompt, at least ``zoom_min_side`` pixels), and the crop, which the
            model resizes to its input size, gives the returned grasps and mask. It costs one more
            encode per prompt; the first-pass answer is kept when its mask is empty.
        zoom_min_side: the smallest side of a zoom crop, in original pixels. A crop smaller than the
            model's input is enlarged past the image's own resolution (docs/inference.md measures 64,
            192 and 256 px on real photographs).
        zoom_max_side: zoom only objects that are small in the image: where the first answer's
            mask box's longer side is at most this fraction of the image's longer side (None: every
            object). A photograph of objects far from the camera gains from the zoom; in a close-up
            clutter of touching objects its crop costs grasps (docs/inference.md).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        *,
        device: str | torch.device | None = None,
        text_detector: Any | None = None,
        postprocess: PostprocessConfig | Mapping[str, Any] | str | None = None,
        mask_threshold: float = 0.0,
        mask_gate: bool = False,
        precision: str = "float32",
        channels_last: bool = True,
        decoder_batch_size: int | str | None = "auto",
        zoom: float | None = None,
        zoom_min_side: int = 64,
        zoom_max_side: float | None = None,
        tta: bool = False,
    ) -> None:
        for attr in ("preprocess", "encode_image", "decode"):
            if not callable(getattr(model, attr, None)):
                raise TypeError(
                    f"GraspPredictor needs a GraspSAM-like model with {attr}(), got {type(model).__name__}"
                )
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if precision != "float32" and not getattr(model, "supports_autocast", True):
            raise ValueError(f"{type(model).__name__} runs in float32 only; got precision={precision!r}")
        self.model = model.eval()
        if device is not None:
            self.model.to(device)
        if precision == "int8":
            from graspsam.modeling.quantization import quantize_encoder_linears
            quantize_encoder_linears(self.model)
        self.text_detector = text_detector
        if isinstance(postprocess, str):
            postprocess = PostprocessConfig.preset(postprocess)
        elif isinstance(postprocess, Mapping):
            postprocess = PostprocessConfig.from_mapping(postprocess)
        self.postprocess_config = postprocess or PostprocessConfig()
        self.mask_threshold = float(mask_threshold)
        self.mask_gate = mask_gate
        if precision == "bfloat16":
            from graspsam.modeling import fused_ops

            reason = fused_ops.bf16_emulated_reason(self.device)
            if reason:
                warnings.warn(f"precision 'bfloat16' ignored: {reason}; running in float32",
                              RuntimeWarning, stacklevel=2)
                precision = "float32"
        self.precision = precision
        self.channels_last = channels_last
        if decoder_batch_size == "auto":
            decoder_batch_size = CPU_DECODER_BATCH_SIZE if self.device.type == "cpu" else None
        elif decoder_batch_size is not None and (
            isinstance(decoder_batch_size, (str, bool)) or decoder_batch_size < 1
        ):
            raise ValueError(f"decoder_batch_size must be >= 1, None or 'auto', got {decoder_batch_size!r}")
        self.decoder_batch_size = decoder_batch_size
        self.zoom = 0.0 if zoom is None else float(zoom)
        if self.zoom < 0 or (self.zoom and self.zoom < 1):
            raise ValueError(f"zoom must be 0 (off) or >= 1, got {self.zoom}")
        if isinstance(zoom_min_side, bool) or not isinstance(zoom_min_side, int) or zoom_min_side < 1:
            raise ValueError(f"zoom_min_side must be an integer >= 1, got {zoom_min_side!r}")
        self.zoom_min_side = zoom_min_side
        if zoom_max_side is not None and (isinstance(zoom_max_side, bool) or not 0 < zoom_max_side <= 1):
            raise ValueError(f"zoom_max_side must be a fraction in (0, 1] or None, got {zoom_max_side!r}")
        self.zoom_max_side = None if zoom_max_side is None else float(zoom_max_side)
        if self.zoom_max_side is not None and not self.zoom:
            raise ValueError("zoom_max_side applies to the object zoom: give zoom=k (k >= 1) with it")
        self.tta = bool(tta)
        if channels_last:
            self.model.to(memory_format=torch.channels_last)
        self._state: ImageState | None = None

    # --- construction ---------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, spec: str | Path, **kwargs: Any) -> GraspPredictor:
        """From a checkpoint path (``save_graspsam`` output) or a registered model name."""
        device = kwargs.pop("device", None)
        return cls(load_model(spec, device=device), device=device, **kwargs)

    @property
    def device(self) -> torch.device:
        try:
            return next(self.model.parameters()).device
        except StopIteration:  # pragma: no cover - a model without parameters
            return torch.device("cpu")

    @property
    def img_size(self) -> int:
        return int(self.model.img_size)

    @property
    def is_image_set(self) -> bool:
        return self._state is not None

    @property
    def image_state(self) -> ImageState | None:
        return self._state

    def set_image_state(self, state: ImageState) -> None:
        """Restore a state from :attr:`image_state` (e.g. a cache of encoded images)."""
        if not isinstance(state, ImageState):
            raise TypeError(f"expected an ImageState, got {type(state).__name__}")
        self._state = state

    def reset_image(self) -> None:
        self._state = None

    @contextlib.contextmanager
    def _autocast(self) -> Iterator[None]:
        if self.precision == "bfloat16":
            with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16):
                yield
        else:
            yield

    # --- image ----------------------------------------------------------------------------------
    def set_image(self, image: Any, image_format: str = "RGB", depth: np.ndarray | None = None) -> None:
        """Validate, preprocess and encode ``image``; the embedding is kept for ``predict``.

        ``image``: an HWC uint8 array (RGB, or BGR with ``image_format="BGR"``; an (H, W) uint8 grey
        array has its channel replicated), a PIL image or an image file's path
        (``graspsam.utils.images``: palette expanded, grey replicated, opaque alpha dropped).

        ``depth`` (optional, (H, W) like the image) is kept for :meth:`GraspResult.to_poses`.
        """
        t0 = time.perf_counter()
        rgb = as_rgb_uint8(image, image_format)
        h, w = rgb.shape[:2]
        if depth is not None:
            depth = np.asarray(depth)
            if (
                depth.shape[:2] != (h, w)
                or depth.ndim not in (2, 3)
                or (depth.ndim == 3 and depth.shape[2] != 1)
            ):
                raise ValueError(f"depth shape {depth.shape} does not match the image ({h}, {w})")
            if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
                raise ValueError(f"depth must be numeric, got dtype {depth.dtype}")
        self._state = None  # a failed encode must not leave the previous image looking current
        self._state = self._encode(rgb, depth, t0)

    def _encode(self, rgb: np.ndarray, depth: np.ndarray | None, t0: float) -> ImageState:
        h, w = rgb.shape[:2]
        tensor, transform = self.model.preprocess(rgb)
        tensor = tensor.to(self.device)
        if self.channels_last:
            tensor = tensor.contiguous(memory_format=torch.channels_last)
        t1 = time.perf_counter()
        with torch.inference_mode(), self._autocast():
            features = self.model.encode_image(tensor)
            tta_features = None
            if self.tta:
                # The symmetries of the square model input (padding included), as in training's
                # data.augment=dihedral; _run_group maps each prediction back and averages them.
                tta_features = []
                for d in range(1, DIHEDRAL):
                    t = apply_dihedral(tensor, d)
                    if self.channels_last:
                        t = t.contiguous(memory_format=torch.channels_last)
                    tta_features.append(self.model.encode_image(t))
        _sync(self.device)
        t2 = time.perf_counter()
        return ImageState(
            features=features,
            image=rgb,
            depth=depth,
            original_size=(h, w),
            transform=transform,
            timings={"preprocess": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3},
            tta_features=tta_features,
        )

    # --- prompts --------------------------------------------------------------------------------
    def predict(
        self,
        point_coords: Any = None,
        point_labels: Any = None,
        box: Any = None,
        text: str | None = None,
        *,
        top_k: int = 1,
        prompt: Prompt | None = None,
    ) -> GraspResult:
        """Grasps for one prompt: points (Nx2 XY, labels 1 fg / 0 bg), a box (XYXY), both, or text.

        A text prompt is grounded to boxes and the best-scoring box is used (see :meth:`predict_text`
        for every box). Raises :class:`PromptError` for a bad or empty prompt, one outside the image, or
        text that grounds to nothing (:class:`~graspsam.inference.language.NoObjectDetected`).
        """
        if prompt is None:
            try:
                prompt = Prompt(point_coords=point_coords, point_labels=point_labels, box=box, text=text)
            except PromptError:
                raise
            except (TypeError, ValueError) as exc:
                raise PromptError(f"invalid prompt: {exc}") from exc
        return self.predict_batch([prompt], top_k=top_k)[0]

    def predict_text(self, text: str, *, top_k: int = 1, all_boxes: bool = True) -> list[GraspResult]:
        """Ground ``text`` to boxes and grasp each (category-agnostic mode: ``"A rigid object."``).

        Raises :class:`~graspsam.inference.language.NoObjectDetected` when no box is found: that is a
        failure, never an empty success.
        """
        state = self._require_image()
        found = self._ground(state, text)
        n = len(found) if all_boxes else 1
        prompts = [
            Prompt(
                box=found.boxes[i],
                meta={"text": found.text, "score": float(found.scores[i]), "label": found.labels[i]},
            )
            for i in range(n)
        ]
        return self.predict_batch(prompts, top_k=top_k)

    def predict_all_objects(self, *, text: str | None = None, top_k: int = 1) -> list[GraspResult]:
        """Category-agnostic grasping: every box Grounding DINO finds for ``"A rigid object."``."""

        return self.predict_text(text or CATEGORY_AGNOSTIC_PROMPT, top_k=top_k, all_boxes=True)

    def _ground(self, state: ImageState, text: str) -> Any:

        if self.text_detector is None:
            self.text_detector = GroundingDINO(device=str(self.device))
        found = self.text_detector(state.image, text)
        if len(found) == 0:
            raise NoObjectDetected(f"no object detected for the text prompt {text!r}")
        return found

    def _require_image(self) -> ImageState:
        if self._state is None:
            raise NoImageError("no image set: call set_image(image) before predict")
        return self._state

    def predict_batch(
        self, prompts: Sequence[Prompt | dict[str, Any]], *, top_k: int = 1
    ) -> list[GraspResult]:
        """Grasps for several prompts on the current image, in as few decoder calls as possible.

        One batched call per prompt *shape* (box or not, number of points): the usual case, P prompts
        of the same kind, is a single call. Prompts are never padded to a common length, because
        SAM's padding tokens take part in attention and would change the answer; so a prompt gives the
        same result alone or in a batch. Text prompts are grounded first and use their best box.
        Results keep the input order.
        """
        state = self._require_image()
        if isinstance(prompts, (Prompt, dict)):
            prompts = [prompts]
        if len(prompts) == 0:
            raise PromptError("no prompt: give at least one prompt (points, a box or text)")
        if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)) or top_k < 1:
            raise ValueError(f"top_k must be a positive integer, got {top_k!r}")
        h, w = state.original_size
        resolved: list[Prompt] = []
        detections: list[dict[str, Any] | None] = []
        for i, raw in enumerate(prompts):
            p = as_prompt(raw)
            det = None
            if p.text is not None:
                found = self._ground(state, p.text)
                det = {
                    "text": found.text,
                    "box": found.boxes[0].tolist(),
                    "score": float(found.scores[0]),
                    "label": found.labels[0],
                }
                p = Prompt(box=found.boxes[0], meta={**p.meta, "text": p.text})
            elif "text" in p.meta:
                det = {k: p.meta[k] for k in ("text", "score", "label") if k in p.meta}
                det["box"] = p.box.tolist() if p.box is not None else None
            try:
                p.check_inside(h, w)
            except PromptError as exc:
                raise PromptError(f"prompt {i}: {exc}" if len(prompts) > 1 else str(exc)) from None
            resolved.append(p)
            detections.append(det)

        results: list[GraspResult | None] = [None] * len(resolved)
        groups: dict[tuple[bool, int], list[int]] = {}
        for i, p in enumerate(resolved):
            n = 0 if p.point_coords is None else len(p.point_coords)
            groups.setdefault((p.box is not None, n), []).append(i)
        for idx in groups.values():
            step = self.decoder_batch_size or len(idx)
            chunks = [idx[k : k + step] for k in range(0, len(idx), step)]
            for i, res in zip(
                idx, [r for c in chunks for r in self._run_group(state, [resolved[i] for i in c], top_k)]
            ):
                if self.zoom:
                    res = self._zoomed(state, res, top_k)
                res.detection = detections[i]
                results[i] = res
        return results  # type: ignore[return-value]

    def _zoomed(self, state: ImageState, first: GraspResult, top_k: int) -> GraspResult:
        """The prompt answered again on a crop around the first pass's mask (see ``zoom``)."""
        from graspsam.inference.zoom import prompt_in_crop, zoom_box

        p = first.prompt
        box = zoom_box(first.mask, p, self.zoom, self.zoom_min_side, self.zoom_max_side)
        if box is None:
            return first
        (x0, y0, x1, y1), (h, w) = box, state.original_size
        t0 = time.perf_counter()
        depth = None if state.depth is None else np.ascontiguousarray(state.depth[y0:y1, x0:x1])
        crop = self._encode(np.ascontiguousarray(state.image[y0:y1, x0:x1]), depth, t0)
        res = self._run_group(crop, [prompt_in_crop(p, x0, y0)], top_k)[0]
        mask = np.zeros((h, w), bool)
        mask[y0:y1, x0:x1] = res.mask
        timings = {**first.timings, "zoom": (time.perf_counter() - t0) * 1e3}
        return replace(
            res, grasps=res.grasps.translated(x0, y0), mask=mask, image_size=(h, w), maps_origin=(x0, y0),
            zoom_box=box, prompt=p, timings=timings, image=state.image, depth=state.depth,
        )

    # --- core -----------------------------------------------------------------------------------
    def _run_group(self, state: ImageState, prompts: list[Prompt], top_k: int) -> list[GraspResult]:
        coords = labels = boxes = None
        n_max = max((len(p.point_coords) if p.point_coords is not None else 0) for p in prompts)
        if n_max:
            coords = torch.zeros(1, len(prompts), n_max, 2)
            labels = torch.full((1, len(prompts), n_max), -1, dtype=torch.long)
            for j, p in enumerate(prompts):
                if p.point_coords is not None:
                    n = len(p.point_coords)
                    xy = state.transform.apply_coords(p.point_coords, pixel_centres=True)
                    coords[0, j, :n] = torch.from_numpy(xy).float()
                    labels[0, j, :n] = torch.from_numpy(p.point_labels)
        if prompts[0].box is not None:
            to_input = state.transform.apply_boxes
            boxes = torch.stack([torch.from_numpy(to_input(p.box, pixel_centres=True)).float()
                                 for p in prompts])[None]
        t0 = time.perf_counter()
        with torch.inference_mode(), self._autocast():
            out = self.model.decode(state.features, point_coords=coords, point_labels=labels, boxes=boxes)
            if state.tta_features:
                out = self._symmetry_average(state.tta_features, out, coords, labels, boxes)
        _sync(self.device)
        t1 = time.perf_counter()
        results = maps_to_results(
            out, prompts, top_k, image=state.image, depth=state.depth, original_size=state.original_size,
            scale=state.scale, img_size=self.img_size, width_scale=float(self.model.width_scale),
            config=self.postprocess_config, mask_threshold=self.mask_threshold, mask_gate=self.mask_gate,
        )
        t2 = time.perf_counter()
        n = len(prompts)
        for r in results:
            r.timings.update(state.timings)
            r.timings["decode"] = (t1 - t0) * 1e3 / n
            r.timings["postprocess"] = (t2 - t1) * 1e3 / n
        return results

    def _symmetry_average(
        self, tta_features: list[Any], out: Any, coords: torch.Tensor | None, labels: torch.Tensor | None,
        boxes: torch.Tensor | None,
    ) -> Any:
        """The mean of the maps predicted under all 8 symmetries, each mapped back to the input frame
        (cos 2θ / sin 2θ averaged as vectors, mask logits as logits)."""
        from graspsam.modeling.graspsam import OUTPUT_FIELDS, GraspOutput
        from graspsam.structures.dihedral import dihedral_points, undo_dihedral_maps

        size = int(self.img_size)
        total = {k: getattr(out, k).float() for k in OUTPUT_FIELDS}
        for d, feats in enumerate(tta_features, start=1):
            box_points = None
            if boxes is not None:
                box_points = dihedral_points(boxes.view(*boxes.shape[:-1], 2, 2), d, size)
            o = self.model.decode(
                feats,
                point_coords=None if coords is None else dihedral_points(coords, d, size),
                point_labels=labels,
                # A box's corners move to other corners: take the new min / max.
                boxes=None if box_points is None else torch.cat(
                    [box_points.amin(-2), box_points.amax(-2)], dim=-1),
            )
            back = undo_dihedral_maps({k: getattr(o, k).float() for k in OUTPUT_FIELDS}, d)
            total = {k: total[k] + back[k] for k in OUTPUT_FIELDS}
        return GraspOutput(**{k: v / (len(tta_features) + 1) for k, v in total.items()})


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
