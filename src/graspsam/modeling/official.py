"""Checkpoints saved by the official GraspSAM training code -> a GraspSAM model folder.

The official ``train.py`` saves ``{"epoch", "model": model.state_dict(), "optimizer", "scheduler"}``.
Its model registers every module twice (``image_encoder`` and ``encoder.image_encoder``, the SAM
decoder's parts under ``decoder.mask_decoder`` and again directly under ``decoder``), and for the
Rein variants the encoder keeps only Rein's tensors in its state dict, so the frozen backbone is not
in the file: it comes from the official MobileSAM / EfficientSAM checkpoint, as in the official code.

Key mapping (official -> ours):

=====================================================  =============================================
``image_encoder.reins.<i>.*`` (MobileSAM, per stage)     ``adapter.reins.<i>.*``
``image_encoder.reins.*`` (EfficientSAM, one module)     ``adapter.reins.0.*``
``image_encoder.<other>`` (variants without adapter)     ``sam.image_encoder.<other>``
``encoder.prompt_encoder.*``                             ``sam.prompt_encoder.*``
``decoder.mask_decoder.*``                               ``sam.mask_decoder.*``
``decoder.grasp_header.{point,width,cos,sin}_predictor``  ``decoder.grasp_header.{quality,width,angle_cos,
                                                         angle_sin}``
``decoder.{hf_token, hf_mlp, grasp_token, grasp_mlp,``   the same names under ``decoder.``
``compress_vit_feat[_g], embedding_*}.*``
=====================================================  =============================================

Dropped, and reported: the aliases (``encoder.image_encoder.*``; ``decoder.{transformer, iou_token,
mask_tokens, iou_prediction_head, output_upscaling, output_hypernetworks_mlps}.*``), each checked equal
to the tensor it aliases; Rein's ``transform`` / ``merge`` layers and the header's ``fusion`` conv,
which the official forward never uses. Any other key, or a key of the model that the file lacks, is an
error that names them. The frozen SAM parts the file holds (prompt encoder, SAM decoder, and the
encoder for variants without adapter) must equal those of the SAM checkpoint given, which is what the
converted model is rebuilt from. Files are read with ``torch.load(weights_only=True)`` only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from .weights import CheckpointError, read_state_dict

__all__ = ["convert_official_checkpoint", "map_official_state_dict", "official_config_name"]

_ALIASES = ("decoder.transformer.", "decoder.iou_token.", "decoder.mask_tokens.",
            "decoder.iou_prediction_head.", "decoder.output_upscaling.", "decoder.output_hypernetworks_mlps.")
_HEADER = {"point_predictor": "quality", "width_predictor": "width", "cos_predictor": "angle_cos",
           "sin_predictor": "angle_sin"}
_NEW_DECODER_PARTS = ("hf_token", "hf_mlp", "grasp_token", "grasp_mlp", "compress_vit_feat",
                      "compress_vit_feat_g", "embedding_encoder_mask", "embedding_maskfeature",
                      "embedding_encoder_grasp", "embedding_graspfeature")
_UNUSED = (".transform.", ".merge.")  # Rein's query-linking layers: never called by the official forward
# The official code's backbone type by the channels of the feature its decoder fuses (interm[0]).
_BACKBONE_BY_VIT_DIM = {160: "mobile_sam", 192: "efficient_sam_vitt", 384: "efficient_sam_vits"}


def _strip_module_prefix(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    if state and all(k.startswith("module.") for k in state):  # saved from DataParallel / DDP
        return {k.removeprefix("module."): v for k, v in state.items()}
    return state


def official_config_name(state: dict[str, torch.Tensor]) -> tuple[str, dict[str, Any]]:
    """Our registered model name and config overrides for an official state dict."""
    key = "decoder.compress_vit_feat.0.weight"
    if key not in state:
        raise CheckpointError(f"not an official GraspSAM checkpoint: no '{key}' (the decoder's ViT-feature "
                              "fusion); its keys start " + ", ".join(sorted(state)[:5]))
    vit_dim, mid = (int(s) for s in state[key].shape[:2])
    if vit_dim not in _BACKBONE_BY_VIT_DIM:
        known = ", ".join(f"{d}: {b}" for d, b in _BACKBONE_BY_VIT_DIM.items())
        raise CheckpointError(f"official checkpoint with a {vit_dim}-channel ViT feature: not a backbone "
                              f"this converter knows ({known})")
    backbone = _BACKBONE_BY_VIT_DIM[vit_dim]
    adapter = "rein" if any(k.startswith("image_encoder.reins.") for k in state) else "none"
    return f"graspsam_{backbone}_{adapter}", {"fusion_dim": mid}


def map_official_state_dict(
    state: dict[str, torch.Tensor], family: str
) -> tuple[dict[str, torch.Tensor], list[str], list[str]]:
    """Rename an official state dict to ours. Returns (mapped, dropped keys, unknown keys)."""
    mapped: dict[str, torch.Tensor] = {}
    dropped: list[str] = []
    unknown: list[str] = []
    for key, value in state.items():
        if key.startswith("encoder.image_encoder.") or key.startswith(_ALIASES):
            twin = ("image_encoder." + key.removeprefix("encoder.image_encoder.")
                    if key.startswith("encoder.") else "decoder.mask_decoder." + key.removeprefix("decoder."))
            if twin in state and not torch.equal(state[twin], value):
                raise CheckpointError(f"'{key}' should alias '{twin}' but holds other values")
            dropped.append(key)
        elif key.startswith("image_encoder.reins."):
            rest = key.removeprefix("image_encoder.reins.")
            if any(u in f".{rest}" for u in _UNUSED):
                dropped.append(key)
            else:
                mapped["adapter.reins." + (rest if family == "mobile_sam" else f"0.{rest}")] = value
        elif key.startswith("image_encoder."):
            mapped["sam." + key] = value
        elif key.startswith("encoder.prompt_encoder."):
            mapped["sam." + key.removeprefix("encoder.")] = value
        elif key.startswith("decoder.mask_decoder."):
            mapped["sam." + key.removeprefix("decoder.")] = value
        elif key.startswith("decoder.grasp_header."):
            part, _, rest = key.removeprefix("decoder.grasp_header.").partition(".")
            if part == "fusion":
                dropped.append(key)
            elif part in _HEADER:
                mapped[f"decoder.grasp_header.{_HEADER[part]}.{rest}"] = value
            else:
                unknown.append(key)
        elif key.startswith("decoder.") and key.split(".")[1] in _NEW_DECODER_PARTS:
            mapped[key] = value
        else:
            unknown.append(key)
    return mapped, dropped, unknown


def convert_official_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    *,
    sam_checkpoint: str | Path = "pretrained",
    self_contained: bool = False,
) -> dict[str, Any]:
    """Write the official training checkpoint ``checkpoint`` as a GraspSAM model folder ``out``.

    ``sam_checkpoint``: the official MobileSAM / EfficientSAM file the model was trained from (a path,
    or ``"pretrained"`` for the one in the weights cache). Returns a report: model name, counts of
    mapped and dropped keys, the dropped keys, the output folder.
    """
    from graspsam.modeling.registry import build_graspsam

    from .serialization import save_graspsam

    state = _strip_module_prefix(read_state_dict(checkpoint))
    name, overrides = official_config_name(state)
    family = "mobile_sam" if "mobile_sam" in name else "efficient_sam"
    mapped, dropped, unknown = map_official_state_dict(state, family)
    model = build_graspsam(name, sam_checkpoint=sam_checkpoint, **overrides)
    expected = model.state_dict()
    if "rein" not in name:  # without an adapter the file holds the whole encoder
        required = set(expected)
    else:
        required = {k for k in expected if not k.startswith("sam.image_encoder.")}
    unknown += sorted(k for k in mapped if k not in expected)
    missing = sorted(required - set(mapped))
    if unknown or missing:
        raise CheckpointError(
            f"{checkpoint} does not fit {name}: {len(unknown)} unknown key(s) {sorted(unknown)[:8]}, "
            f"{len(missing)} missing key(s) {missing[:8]}"
        )
    wrong = [f"{k} {tuple(v.shape)} (model {tuple(expected[k].shape)})" for k, v in mapped.items()
             if tuple(v.shape) != tuple(expected[k].shape)]
    if wrong:
        raise CheckpointError(f"{checkpoint}: shapes differ from {name}: {wrong[:8]}")
    # The frozen SAM tensors in the file must be the SAM the model is rebuilt from.
    frozen = sorted(k for k in mapped if k.startswith("sam.") and not torch.equal(
        mapped[k].to(expected[k].dtype), expected[k]))
    if frozen:
        raise CheckpointError(
            f"{checkpoint} was trained with another SAM than {sam_checkpoint}: {len(frozen)} frozen "
            f"tensor(s) differ, e.g. {frozen[:5]}; pass the MobileSAM / EfficientSAM file used for training"
        )
    model.load_state_dict({k: v for k, v in mapped.items()}, strict=False)
    folder = save_graspsam(model, out, self_contained=self_contained,
                           extra={"converted_from": str(checkpoint), "official_dropped_keys": len(dropped)})
    return {"model": name, "mapped": len(mapped), "dropped": sorted(dropped), "out": str(folder)}
