"""Grasp annotation by physical trials, the way Jacquard was made.

For every object of a scene, candidate rectangles are sampled in the image over the object's mask by
:func:`graspsam.inference.candidates.sample_grasps_on_mask` (a quarter of the centres at the mask
centroid, half the angles near its minor axis, the opening the mask's extent plus 1-3 cm).

A cheap height-map check skips candidates whose fingers would land on something (an object taller than
the fingertips inside a finger's footprint) or that would close on another object between the pads;
the rest are executed with the simulated gripper from the settled scene, one trial each. Successful
trials are the positive rectangles; failed trials the negatives (skipped candidates are neither).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from graspsam.inference.candidates import (
    CandidateConfig,
    sample_grasps_on_mask,
)
from graspsam.sim.gripper import (
    GraspOutcome,
    Gripper,
    GripperConfig,
    TrialConfig,
    WorldGrasp,
    world_grasp_from_pixels,
)
from graspsam.sim.scenes import Scene
from graspsam.sim.world import HeightMap
from graspsam.structures.grasps import Grasps


@dataclass
class AnnotationConfig:
    candidates_per_object: int = 32
    stop_after_positives: int | None = None  # stop trying an object once this many succeeded
    centroid_fraction: float = 0.25
    principal_fraction: float = 0.5  # share of angles drawn near the minor axis
    angle_noise_deg: float = 12.0
    margin: tuple[float, float] = (0.01, 0.03)  # metres added to the object's extent
    precheck: bool = True

    def __post_init__(self) -> None:
        if self.candidates_per_object < 1:
            raise ValueError(f"candidates_per_object must be >= 1, got {self.candidates_per_object}")


@dataclass
class ObjectAnnotation:
    """Annotation of one scene object: rectangles in image pixels."""

    positives: Grasps
    negatives: Grasps
    trials: int
    skipped: int
    outcomes: list[dict[str, Any]] = field(default_factory=list)
    candidates: Grasps | None = None  # every candidate, in the order of ``outcomes``

    def summary(self) -> dict[str, int]:
        return {"candidates": self.trials + self.skipped, "trials": self.trials, "skipped": self.skipped,
                "positives": len(self.positives), "negatives": len(self.negatives)}


def sample_candidates(
    scene: Scene,
    index: int,
    n: int,
    rng: np.random.Generator,
    config: AnnotationConfig | None = None,
    gripper: GripperConfig | None = None,
) -> Grasps:
    """``n`` candidate rectangles (image pixels) over scene object ``index``."""
    cfg = config or AnnotationConfig()
    g = gripper or GripperConfig()
    sampling = CandidateConfig(centroid_fraction=cfg.centroid_fraction,
                               principal_fraction=cfg.principal_fraction,
                               angle_noise_deg=cfg.angle_noise_deg, margin=tuple(cfg.margin),
                               max_opening=g.max_opening, finger_width=g.finger_width)
    return sample_grasps_on_mask(scene.mask(index), scene.depth, scene.camera.intrinsics[0, 0], n, rng,
                                 sampling)


def blocked(grasp: WorldGrasp, heightmap: HeightMap, target: int, gripper: GripperConfig,
            trial: TrialConfig, finger_tolerance: float = 0.03) -> str | None:
    """Why a grasp cannot work geometrically ('finger' or 'between'), or None if it may."""
    tip = grasp.fingertip_z(trial)
    c, s = math.cos(grasp.yaw), math.sin(grasp.yaw)
    opening = min(grasp.opening, gripper.max_opening)
    centre = np.array([grasp.x, grasp.y])
    for sign in (-1.0, 1.0):
        off = sign * (opening / 2 + gripper.finger_thickness / 2)
        pad = centre + off * np.array([c, s])
        z = heightmap.max_in_rectangle(pad, grasp.yaw, gripper.finger_thickness, gripper.finger_width)
        # Measured on 272 single-object trials: with the surface under a finger pad less than 1 cm
        # above the fingertips 95% succeed (sloped sides deflect the finger), 1-2 cm 69%, 2-3 cm 45%,
        # above 3 cm 27%. Only the unlikely ones are skipped.
        if z > tip + finger_tolerance:
            return "finger"
    z_other = heightmap.max_in_rectangle(centre, grasp.yaw, max(opening - 0.004, 0.0),
                                         gripper.finger_width, exclude=target)
    if z_other > tip + 0.01:
        return "between"
    return None


def annotate_object(
    scene: Scene,
    index: int,
    gripper: Gripper,
    rng: np.random.Generator,
    config: AnnotationConfig | None = None,
    candidates: Grasps | None = None,
) -> ObjectAnnotation:
    """Trial candidates on scene object ``index`` (sampled unless given); positives and negatives."""
    cfg = config or AnnotationConfig()
    world = gripper.world
    cands = candidates if candidates is not None else sample_candidates(
        scene, index, cfg.candidates_per_object, rng, cfg, gripper.config)
    target = scene.objects[index].body
    hm = scene.heightmap
    pos, neg = [], []
    trials = skipped = 0
    outcomes: list[dict[str, Any]] = []
    for k in range(len(cands)):
        wg = world_grasp_from_pixels(cands[k], scene.depth, scene.camera, hm)[0]
        why = blocked(wg, hm, target, gripper.config, gripper.trial) if cfg.precheck else None
        if why is not None:
            skipped += 1
            outcomes.append({"candidate": k, "skipped": why})
            continue
        world.restore_settled()
        outcome: GraspOutcome = gripper.execute(wg, target=target)
        trials += 1
        outcomes.append({"candidate": k, "success": outcome.success, "reason": outcome.reason})
        (pos if outcome.success else neg).append(k)
        if cfg.stop_after_positives is not None and len(pos) >= cfg.stop_after_positives:
            break
    world.restore_settled()
    return ObjectAnnotation(cands[pos] if pos else Grasps.empty(), cands[neg] if neg else Grasps.empty(),
                            trials, skipped, outcomes, cands)


def annotate_scene(
    scene: Scene,
    gripper: Gripper,
    rng: np.random.Generator,
    config: AnnotationConfig | None = None,
) -> list[ObjectAnnotation]:
    """Annotate every object of the scene (in scene order, so the result is seed-deterministic)."""
    return [annotate_object(scene, i, gripper, rng, config) for i in range(len(scene.objects))]
