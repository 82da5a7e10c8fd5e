"""Deployment formats of a GraspSAM: ONNX graphs of the image encoder and the prompt + grasp decoder.

::

    from graspsam.export import export_onnx, OnnxGraspModel
    export_onnx(load_model("graspsam_default"), "export/graspsam_default")   # encoder.onnx, decoder.onnx
    predictor = GraspPredictor(OnnxGraspModel("export/graspsam_default"))     # onnxruntime, same API

``load_model`` (and so ``GraspPredictor.from_pretrained``, ``graspsam predict --model``, ``graspsam
eval --model``) opens an export folder directly. Needs the ``export`` extra (onnx, onnxruntime,
onnxscript); see ``docs/inference.md``.
"""

from graspsam.export.onnx import (
    MANIFEST_NAME,
    ExportError,
    OnnxGraspModel,
    export_onnx,
    is_onnx_export,
)

__all__ = ["MANIFEST_NAME", "ExportError", "OnnxGraspModel", "export_onnx", "is_onnx_export"]
