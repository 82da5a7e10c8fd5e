"""graspsam.modeling: Segment Anything backbones, weights, and (later) the GraspSAM model."""

from graspsam.modeling.backbones import (
    BACKBONES,
    BackboneSpec,
    build_sam,
    checkpoint_path,
    get_backbone,
    list_backbones,
    register_backbone,
)
from graspsam.modeling.sam import Sam, Transform
from graspsam.modeling.weights import CheckpointError, cache_dir, load_state_dict_strict, read_state_dict

__all__ = [
    "BACKBONES",
    "BackboneSpec",
    "CheckpointError",
    "Sam",
    "Transform",
    "build_sam",
    "cache_dir",
    "checkpoint_path",
    "get_backbone",
    "list_backbones",
    "load_state_dict_strict",
    "read_state_dict",
    "register_backbone",
]

# GraspSAM model (adapters, grasp decoder, registry, save/load, complexity).
from graspsam.modeling.adapters import LoRAAdapter, Rein, ReinAdapter, build_adapter
from graspsam.modeling.complexity import (
    PAPER_COMPLEXITY,
    count_flops,
    count_parameters,
    model_complexity,
)
from graspsam.modeling.graspsam import GraspOutput, GraspSAM, GraspSAMConfig, ImageFeatures
from graspsam.modeling.registry import (
    build_graspsam,
    get_graspsam_config,
    list_graspsam_models,
    register_graspsam_config,
)
from graspsam.modeling.serialization import load_graspsam, save_graspsam

__all__ += [
    "PAPER_COMPLEXITY",
    "GraspOutput",
    "GraspSAM",
    "GraspSAMConfig",
    "ImageFeatures",
    "LoRAAdapter",
    "Rein",
    "ReinAdapter",
    "build_adapter",
    "build_graspsam",
    "count_flops",
    "count_parameters",
    "get_graspsam_config",
    "list_graspsam_models",
    "load_graspsam",
    "model_complexity",
    "register_graspsam_config",
    "save_graspsam",
]
