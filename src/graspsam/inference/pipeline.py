"""Prompts on an encoded image -> grasps -> (reranked) -> robot poses -> JSON-ready dicts.

The one path from a predictor whose image is set to the answer the command line (``graspsam
predict``, ``graspsam demo``) and the HTTP server give: the same prompts on the same image give the
same dicts through each of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from graspsam.inference.poses import depth_to_metres


@dataclass
class Prediction:
    """The grasp results of one call, and each as the JSON-ready dict the answer carries."""

    results: list[Any] = field(default_factory=list)
    items: list[dict[str, Any]] = field(default_factory=list)


def default_depth_scale(depth: np.ndarray, depth_scale: float | None = None) -> float:
    """Metres per depth unit: ``depth_scale`` when given, else 0.001 for integer images
    (millimetres, as 16-bit PNGs hold them) and 1 for float images (metres)."""
    if depth_scale is not None:
        return float(depth_scale)
    return 0.001 if np.issubdtype(np.asarray(depth).dtype, np.integer) else 1.0


def _check_depth_shape(depth: np.ndarray, result: Any) -> None:
    if np.asarray(depth).shape[:2] != tuple(result.image_size):
        raise ValueError(f"depth shape {list(np.asarray(depth).shape)} does not match the image "
                         f"{list(result.image_size)}")


def predict_grasps(
    predictor: Any,
    prompts: Sequence[Any],
    *,
    top_k: int = 1,
    all_objects: bool = False,
    reranker: Any = None,
    depth: np.ndarray | None = None,
    intrinsics: Any = None,
    depth_scale: float | None = None,
    T_base_cam: np.ndarray | None = None,
    include_mask: bool = True,
) -> Prediction:
    """Grasps for ``prompts`` on the image ``predictor`` holds (``set_image`` or ``set_image_state``
    done by the caller), best ``top_k`` per prompt.

    Args:
        predictor: a ``GraspPredictor`` with its image set.
        prompts: ``Prompt`` objects or their dicts, decoded in one batched call.
        all_objects: also grasp every object the predictor's text model finds for the
            category-agnostic phrase (``GraspPredictor.predict_all_objects``), after ``prompts``.
        reranker: a ``GraspReranker``; the predictor is then asked for ``detector_top_k(top_k)``
            grasps and the reranker keeps ``top_k`` (needs ``depth`` and ``intrinsics``).
        depth / intrinsics / depth_scale: with depth and intrinsics each dict gets ``poses`` (6-DoF,
            camera frame, or base frame with ``T_base_cam``); ``depth_scale`` as
            :func:`default_depth_scale` reads it.
        include_mask: put the run-length-encoded mask in each dict.

    Raises:
        ValueError: depth without intrinsics (or the reverse), a reranker without both, a depth image
            whose size is not the image's, or what the predictor refuses (bad prompt, no image).
    """
    from graspsam.inference.reranker import detector_top_k

    if (depth is None) != (intrinsics is None):
        raise ValueError("depth and intrinsics go together: poses need both")
    if reranker is not None and depth is None:
        raise ValueError("reranking needs depth and intrinsics (the outcome model reads metric depth)")
    asked = detector_top_k(top_k) if reranker is not None else top_k
    results = list(predictor.predict_batch(list(prompts), top_k=asked)) if len(prompts) else []
    if all_objects:
        results += predictor.predict_all_objects(top_k=asked)
    scale = None if depth is None else default_depth_scale(depth, depth_scale)
    if depth is not None:
        for r in results:
            _check_depth_shape(depth, r)
    if reranker is not None:

        metres = depth_to_metres(depth, scale)
        results = [reranker.rerank_result(r, metres, intrinsics, top_k=top_k) for r in results]
    items = []
    for r in results:
        item = r.to_dict(include_mask=include_mask)
        if depth is not None:
            poses = r.to_poses(depth, intrinsics, depth_scale=scale, T_base_cam=T_base_cam)
            item["poses"] = [p.to_dict() for p in poses]
        items.append(item)
    return Prediction(results=results, items=items)
