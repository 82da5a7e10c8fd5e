"""GraspSAM as two ONNX graphs, split where the predictor splits: once per image, then per prompt.

Files of an export folder (``export_onnx``)::

    encoder.onnx        image [1, 3, S, S] float32 (``modeling.sam.preprocess_image``'s output)
                        -> embedding [1, 256, S/16, S/16], mask_features, grasp_features [1, 32, S/4, S/4]
    decoder.onnx        embedding, mask_features, grasp_features,
                        point_coords [1, P, T, 2] float32 (model-input pixels),
                        point_labels [1, P, T] int64 (-1 padding, 0 negative, 1 positive,
                                                      2 / 3 a box's top-left / bottom-right corner)
                        -> mask (logits), quality, angle_cos, angle_sin, width, each [1, P, S/4, S/4]
    graspsam_onnx.json  the manifest: model config, family and input size (the preprocessing), the
                        files' SHA-256, the opset, and the largest difference to PyTorch measured at export

Unlike segment-anything's ONNX example (prompt decoder only), the image encoder is exported too, so a
deployment needs no PyTorch model. The prompts are in the labelled-point form of
``modeling.prompt_encoder.labelled_points`` (segment-anything's ONNX convention): SAM's padding point is
part of the input, ``OnnxGraspModel.decode`` adds it as ``GraspSAM.decode`` does. P prompts of one image
go through one decoder call. The image axis is fixed at 1: the predictor encodes one image at a time.

:class:`OnnxGraspModel` runs an export folder with onnxruntime behind the interface ``GraspPredictor``
uses (``preprocess``, ``encode_image``, ``decode``), so predicting, post-processing, TTA, poses and the
eval engine are the same code for both runtimes.

The graphs are traced with the fast paths off (``modeling.fast_paths``): the plain reference code, whose
operators every ONNX runtime has. Export needs ``onnx`` and ``onnxscript`` (``torch.onnx``'s exporter),
verification and inference ``onnxruntime``: ``pip install "graspsam[export]"``.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from graspsam.modeling.fast_paths import fast_paths
from graspsam.modeling.graspsam import GraspOutput, GraspSAMConfig, ImageFeatures
from graspsam.modeling.prompt_encoder import labelled_prompts
from graspsam.modeling.sam import FAMILIES, Transform, preprocess_image
from graspsam.modeling.weights import CheckpointError, sha256sum

__all__ = ["MANIFEST_NAME", "ExportError", "OnnxGraspModel", "export_onnx", "is_onnx_export"]

MANIFEST_NAME = "graspsam_onnx.json"
FORMAT = "graspsam-onnx"
FORMAT_VERSION = 1
ENCODER_INPUTS = ("image",)
FEATURE_NAMES = ("embedding", "mask_features", "grasp_features")
PROMPT_INPUTS = ("point_coords", "point_labels")
DECODER_OUTPUTS = ("mask", "quality", "angle_cos", "angle_sin", "width")
# Largest |ONNX - PyTorch| export accepts on the check inputs (float32; measured ~1e-5 on the bundled
# model's logits, docs/inference.md).
DEFAULT_ATOL = 1e-4


class ExportError(CheckpointError):
    """An export failed, or an export folder cannot be used (missing, corrupt or another format).
    A ``CheckpointError`` (a ``ValueError``): the loaders report it as they report a bad checkpoint."""


def _require(module: str, purpose: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(
            f"{purpose} needs the '{module}' package: pip install \"graspsam[export]\" ({exc})"
        ) from exc


def is_onnx_export(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an export folder (or its manifest file)."""
    p = Path(path)
    return (p.is_dir() and (p / MANIFEST_NAME).is_file()) or (p.is_file() and p.name == MANIFEST_NAME)


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """torch.onnx logs a warning per torchvision operator it cannot register (torchvision is not a
    dependency, and GraspSAM uses none of them): hide those for the export's duration."""
    logger = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            # torch's own notes on its internals, not on the model: a pytree deprecation, and that
            # point_coords and point_labels share the axes P and T (as intended).
            warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
            warnings.filterwarnings("ignore", message=r".*The axis name: [PT] will not be used.*")
            yield
    finally:
        logger.setLevel(level)


class _EncoderGraph(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f = self.model.encode_image(image)
        return f.embedding, f.mask_features, f.grasp_features


class _DecoderGraph(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        embedding: torch.Tensor,
        mask_features: torch.Tensor,
        grasp_features: torch.Tensor,
        point_coords: torch.Tensor,
        point_labels: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        out = self.model.decode_labelled_points(
            embedding, mask_features, grasp_features, point_coords, point_labels
        )
        return tuple(getattr(out, k) for k in DECODER_OUTPUTS)


def _example_prompts(s: int, generator: torch.Generator) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Labelled-point prompts the export is traced and checked with: P and T differ from each other
    and from 1 in the traced one (a size-1 or shared example axis would be fixed in the graph)."""
    traced = (
        torch.rand(1, 3, 4, 2, generator=generator) * s,
        torch.tensor([[[1, 0, 1, -1], [1, 1, 2, 3], [0, 1, 2, 3]]]),
    )
    one = (torch.rand(1, 1, 2, 2, generator=generator) * s, torch.tensor([[[1, -1]]]))
    many = (
        torch.rand(1, 5, 7, 2, generator=generator) * s,
        torch.randint(-1, 4, (1, 5, 7), generator=generator),
    )
    return [traced, one, many]


def export_onnx(
    model: nn.Module,
    out_dir: str | os.PathLike,
    *,
    opset: int | None = None,
    verify: bool = True,
    atol: float = DEFAULT_ATOL,
    seed: int = 0,
    source: str | None = None,
) -> dict[str, Any]:
    """Write ``encoder.onnx``, ``decoder.onnx`` and the manifest of a GraspSAM to ``out_dir``.

    With ``verify`` (the default) both graphs are run in onnxruntime on seeded random inputs and
    compared with the PyTorch model; a difference above ``atol`` is an :class:`ExportError` and no
    manifest is written, so the folder cannot be loaded. Returns the manifest.
    """
    for attr in ("encode_image", "decode_labelled_points", "img_size", "config"):
        if not hasattr(model, attr):
            raise TypeError(f"export_onnx needs a GraspSAM (no {attr!r} on {type(model).__name__})")
    onnx = _require("onnx", "ONNX export")
    _require("onnxscript", "ONNX export (torch.onnx's exporter)")
    if verify:  # before the tracing, which takes a while
        _require("onnxruntime", "verifying an ONNX export")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / MANIFEST_NAME
    manifest_path.unlink(missing_ok=True)  # a failed export must not leave an old manifest in force

    was_training = model.training
    model.eval()
    s = int(model.img_size)
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(1, 3, s, s, generator=g)
    prompts = _example_prompts(s, g)
    paths = {"encoder": out / "encoder.onnx", "decoder": out / "decoder.onnx"}
    try:
        with fast_paths(False), torch.no_grad(), _quiet_exporter():
            feats = model.encode_image(image)
            feature_tensors = (feats.embedding, feats.mask_features, feats.grasp_features)
            torch.onnx.export(
                _EncoderGraph(model).eval(), (image,), str(paths["encoder"]),
                input_names=list(ENCODER_INPUTS), output_names=list(FEATURE_NAMES), opset_version=opset,
                dynamo=True, external_data=False, verbose=False,
            )
            prompt_dims = {1: torch.export.Dim("P", min=1), 2: torch.export.Dim("T", min=1)}
            torch.onnx.export(
                _DecoderGraph(model).eval(), (*feature_tensors, *prompts[0]), str(paths["decoder"]),
                input_names=[*FEATURE_NAMES, *PROMPT_INPUTS], output_names=list(DECODER_OUTPUTS),
                opset_version=opset, dynamo=True, external_data=False,
                dynamic_shapes=({}, {}, {}, prompt_dims, prompt_dims), verbose=False,
            )
            diffs = _verify(model, paths, image, feature_tensors, prompts, seed) if verify else None
    except (ExportError, ImportError):
        raise
    except Exception as exc:
        name = getattr(model.config, "name", "the model")
        raise ExportError(f"torch.onnx could not export {name}: {exc}") from exc
    finally:
        model.train(was_training)
    if diffs is not None:
        worst = max(diffs, key=diffs.get)
        if diffs[worst] > atol:
            raise ExportError(
                f"the exported graphs differ from PyTorch by {diffs[worst]:.3g} on {worst!r} "
                f"(> atol {atol:g}); no manifest written in {out}"
            )
    versions = [op.version for op in onnx.load(str(paths["decoder"]), load_external_data=False).opset_import
                if op.domain in ("", "ai.onnx")]
    family = str(model.family)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": getattr(model.config, "name", None),
        "config": model.config.to_dict(),
        "family": family,
        "img_size": s,
        "width_scale": float(model.width_scale),
        "opset": versions[0] if versions else None,
        "files": {
            key: {"path": path.name, "sha256": sha256sum(path), "bytes": path.stat().st_size}
            for key, path in paths.items()
        },
        "inputs": {"encoder": list(ENCODER_INPUTS), "decoder": [*FEATURE_NAMES, *PROMPT_INPUTS]},
        "outputs": {"encoder": list(FEATURE_NAMES), "decoder": list(DECODER_OUTPUTS)},
        "verified": None if diffs is None else {"max_abs_diff": diffs, "atol": atol, "seed": seed},
        "source": source,
        "torch": torch.__version__,
    }
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def _verify(
    model: nn.Module,
    paths: dict[str, Path],
    image: torch.Tensor,
    feature_tensors: tuple[torch.Tensor, ...],
    prompts: list[tuple[torch.Tensor, torch.Tensor]],
    seed: int,
) -> dict[str, float]:
    """Largest |ONNX - PyTorch| per output over the check inputs (the traced ones and others)."""
    ort = _require("onnxruntime", "verifying an ONNX export")
    encoder = ort.InferenceSession(str(paths["encoder"]), providers=["CPUExecutionProvider"])
    decoder = ort.InferenceSession(str(paths["decoder"]), providers=["CPUExecutionProvider"])
    diffs: dict[str, float] = {}

    def note(key: str, got: np.ndarray, want: torch.Tensor) -> None:
        diffs[key] = max(diffs.get(key, 0.0), float(np.abs(got - want.numpy()).max()))

    other = torch.randn(image.shape, generator=torch.Generator().manual_seed(seed + 1))
    for img in (image, other):
        ref = model.encode_image(img)
        got = encoder.run(list(FEATURE_NAMES), {"image": img.numpy()})
        want = (ref.embedding, ref.mask_features, ref.grasp_features)
        for name, arr, tensor in zip(FEATURE_NAMES, got, want):
            note(f"encoder.{name}", arr, tensor)
    feeds = {name: t.numpy() for name, t in zip(FEATURE_NAMES, feature_tensors)}
    for coords, labels in prompts:
        ref = model.decode_labelled_points(*feature_tensors, coords, labels)
        got = decoder.run(list(DECODER_OUTPUTS), {**feeds, "point_coords": coords.numpy(),
                                                  "point_labels": labels.numpy()})
        for name, arr in zip(DECODER_OUTPUTS, got):
            note(f"decoder.{name}", arr, getattr(ref, name))
    return diffs


class OnnxGraspModel(nn.Module):
    """An export folder run by onnxruntime, with the model interface ``GraspPredictor`` uses.

    ``OnnxGraspModel(folder, providers=["CPUExecutionProvider"], threads=None)``: ``providers`` as
    onnxruntime takes them (e.g. ``["CUDAExecutionProvider", "CPUExecutionProvider"]``), ``threads``
    its intra-op threads (None: onnxruntime's default). Tensors in and out are CPU torch tensors; the
    model has no parameters and stays on the CPU as far as PyTorch is concerned.
    """

    runtime = "onnxruntime"
    supports_autocast = False  # the graphs are float32; bfloat16 would need its own export

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        providers: list[str] | None = None,
        threads: int | None = None,
    ) -> None:
        super().__init__()
        folder = Path(path)
        if folder.is_file() and folder.name == MANIFEST_NAME:
            folder = folder.parent
        manifest_path = folder / MANIFEST_NAME
        if not manifest_path.is_file():
            raise ExportError(
                f"{folder} is not a GraspSAM ONNX export: no {MANIFEST_NAME} (graspsam export writes it)"
            )
        try:
            manifest = json.loads(manifest_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ExportError(f"{manifest_path} is not readable JSON: {exc}") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise ExportError(f"{manifest_path} is not a {FORMAT!r} manifest")
        if manifest.get("format_version") != FORMAT_VERSION:
            raise ExportError(
                f"{manifest_path} has format_version {manifest.get('format_version')!r}; this graspsam reads "
                f"{FORMAT_VERSION}: export the model again with this version"
            )
        try:
            self.config = GraspSAMConfig.from_dict(manifest["config"])
            self.family = str(manifest["family"])
            self._img_size = int(manifest["img_size"])
            self._width_scale = float(manifest["width_scale"])
            files = {key: manifest["files"][key] for key in ("encoder", "decoder")}
        except (KeyError, TypeError, ValueError) as exc:
            raise ExportError(f"{manifest_path} is incomplete or malformed: {exc}") from exc
        if self.family not in FAMILIES:
            raise ExportError(f"{manifest_path}: unknown family {self.family!r}; expected one of {FAMILIES}")
        ort = _require("onnxruntime", "running an ONNX export")
        options = ort.SessionOptions()
        if threads is not None:
            if threads < 1:
                raise ValueError(f"threads must be >= 1, got {threads}")
            options.intra_op_num_threads = int(threads)
        self.sessions = {}
        for key, entry in files.items():
            file = folder / str(entry["path"])
            if not file.is_file():
                raise ExportError(f"{manifest_path} lists {file.name}, which is missing from {folder}")
            if sha256sum(file) != entry.get("sha256"):
                raise ExportError(
                    f"{file} does not match the SHA-256 in {MANIFEST_NAME}: the file is corrupt or replaced"
                )
            self.sessions[key] = ort.InferenceSession(
                str(file), sess_options=options, providers=providers or ["CPUExecutionProvider"]
            )
        expected = {"encoder": ENCODER_INPUTS, "decoder": (*FEATURE_NAMES, *PROMPT_INPUTS)}
        for key, names in expected.items():
            got = tuple(i.name for i in self.sessions[key].get_inputs())
            if got != names:
                raise ExportError(f"{folder / files[key]['path']} takes inputs {got}, expected {names}")
        self.manifest = manifest
        self.path = folder
        self.pads_without_box = self.family == "mobile_sam"

    @property
    def img_size(self) -> int:
        return self._img_size

    @property
    def width_scale(self) -> float:
        return self._width_scale

    def to(self, *args: Any, **kwargs: Any) -> OnnxGraspModel:
        """A no-op for the CPU and float32 (what the predictor asks); any other device or dtype is an
        error, since onnxruntime's providers, not PyTorch, decide where the graphs run."""
        device, dtype = kwargs.get("device"), kwargs.get("dtype")
        for arg in args:
            if isinstance(arg, torch.dtype):
                dtype = arg
            elif isinstance(arg, torch.Tensor):
                device, dtype = arg.device, arg.dtype
            else:
                device = arg
        if device is not None and torch.device(device).type != "cpu":
            raise ValueError(
                f"an ONNX model runs where its onnxruntime providers run, not on a torch device ({device}); "
                "pass providers=[...] to OnnxGraspModel instead"
            )
        if dtype is not None and dtype != torch.float32:
            raise ValueError(f"an ONNX export is float32; it cannot be cast to {dtype}")
        return self

    def preprocess(self, image: np.ndarray) -> tuple[torch.Tensor, Transform]:
        """The PyTorch model's preprocessing (``modeling.sam.preprocess_image``)."""
        return preprocess_image(image, self.family, self._img_size)

    def encode_image(self, images: torch.Tensor) -> ImageFeatures:
        s = self._img_size
        if images.ndim != 4 or images.shape[1] != 3 or tuple(images.shape[2:]) != (s, s):
            raise ValueError(f"images must be [B, 3, {s}, {s}] (preprocessed), got {tuple(images.shape)}")
        outputs = [
            self.sessions["encoder"].run(
                list(FEATURE_NAMES), {"image": np.ascontiguousarray(img[None].detach().float().cpu().numpy())}
            )
            for img in images
        ]
        embedding, mask_features, grasp_features = (
            torch.from_numpy(np.concatenate([o[i] for o in outputs])) for i in range(3)
        )
        return ImageFeatures(embedding, [], mask_features, grasp_features)

    def decode(
        self,
        features: ImageFeatures,
        point_coords: torch.Tensor | None = None,
        point_labels: torch.Tensor | None = None,
        boxes: torch.Tensor | None = None,
    ) -> GraspOutput:
        """``GraspSAM.decode``'s contract: ``[B, P, N, 2]`` / ``[B, P, N]`` points and/or ``[B, P, 4]``
        boxes in model-input pixels, validated the same way."""
        b = features.batch_size
        coords, labels = labelled_prompts(
            b, point_coords, point_labels, boxes, pad_without_box=self.pads_without_box
        )
        per_image = []
        for i in range(b):
            feeds = {
                "embedding": features.embedding[i : i + 1].float().numpy(),
                "mask_features": features.mask_features[i : i + 1].float().numpy(),
                "grasp_features": features.grasp_features[i : i + 1].float().numpy(),
                "point_coords": np.ascontiguousarray(coords[i : i + 1].numpy(), dtype=np.float32),
                "point_labels": np.ascontiguousarray(labels[i : i + 1].numpy(), dtype=np.int64),
            }
            per_image.append(self.sessions["decoder"].run(list(DECODER_OUTPUTS), feeds))
        stacked = {k: np.concatenate([o[j] for o in per_image]) for j, k in enumerate(DECODER_OUTPUTS)}
        return GraspOutput(**{k: torch.from_numpy(v) for k, v in stacked.items()})

    def extra_repr(self) -> str:
        return f"{self.path}, family={self.family}, img_size={self._img_size}"
