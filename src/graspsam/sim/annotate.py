"""Grasp annotation by physical trials, the way Jacquard was made.

For every object of a scene, candidate rectangles are sampled in the image over the object's mask:

* centre: a random mask pixel (a quarter of them the mask centroid);
* angle: half near the mask's minor axis (the natural grasp, plus Gaussian noise), half uniform;
* the centre then moves to the middle of the mask's extent along the axis;
* opening: the mask's extent along the grasp axis through the centre plus a random margin (1-3 cm),
  capped at the gripper's maximum opening;
* jaw: the finger width in pixels.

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

    @property
    def candidates(self) -> int:
        return self.trials + self.skipped

    def summary(self) -> dict[str, int]:
        return {"candidates": self.candidates, "trials": self.trials, "skipped": self.skipped,
                "positives": len(self.positives), "negatives": len(self.negatives)}


def principal_angle(mask: np.ndarray) -> float:
    """Image angle (package convention) of the mask's minor axis: closing across the object."""
    ys, xs = np.nonzero(mask)
    pts = np.stack([xs, ys], 1).astype(np.float64)
    pts -= pts.mean(0)
    cov = pts.T @ pts / max(len(pts), 1)
    _, evecs = np.linalg.eigh(cov)
    minor = evecs[:, 0]  # eigenvalues ascending: the smallest spread
    return float(math.atan2(-minor[1], minor[0]))


def extent_along(mask: np.ndarray, center: np.ndarray, angle: float, max_len: float) -> tuple[float, float]:
    """Extent (pixels) of the mask along the axis through ``center``, within ``max_len`` either side,
    and the offset of that extent's midpoint from ``center`` along the axis."""
    h, w = mask.shape
    axis = np.array([math.cos(angle), -math.sin(angle)])
    t = np.arange(-max_len, max_len + 0.5, 0.5)
    pts = center[None] + t[:, None] * axis[None]
    cols = np.floor(pts[:, 0]).astype(int)
    rows = np.floor(pts[:, 1]).astype(int)
    ok = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    inside = np.zeros(len(t), dtype=bool)
    inside[ok] = mask[rows[ok], cols[ok]]
    if not inside.any():
        return 0.0, 0.0
    lo, hi = float(t[inside].min()), float(t[inside].max())
    return hi - lo + 1.0, (hi + lo) / 2


def pixels_per_metre(depth: np.ndarray, focal: float, pixel: np.ndarray) -> float:
    """Image pixels per metre at ``pixel`` (x, y) for a focal length in pixels, from the depth there
    (0.7 m, about the camera's distance to the table, where the depth is missing)."""
    d = float(depth[min(int(pixel[1]), depth.shape[0] - 1), min(int(pixel[0]), depth.shape[1] - 1)])
    return focal / d if np.isfinite(d) and d > 0 else focal / 0.7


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
    mask = scene.mask(index)
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return Grasps.empty()
    f = scene.camera.intrinsics[0, 0]
    centroid = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
    if not mask[int(centroid[1]), int(centroid[0])]:  # a ring or crescent: snap to the nearest pixel
        k = np.argmin((xs + 0.5 - centroid[0]) ** 2 + (ys + 0.5 - centroid[1]) ** 2)
        centroid = np.array([xs[k] + 0.5, ys[k] + 0.5])
    minor = principal_angle(mask)
    depth = scene.depth
    centers, angles, widths, jaws = [], [], [], []
    for _ in range(n):
        if rng.random() < cfg.centroid_fraction:
            c = centroid
        else:
            k = rng.integers(len(xs))
            c = np.array([xs[k], ys[k]], dtype=np.float64) + rng.uniform(0, 1, 2)
        if rng.random() < cfg.principal_fraction:
            a = minor + math.radians(rng.normal(0.0, cfg.angle_noise_deg))
        else:
            a = rng.uniform(-math.pi / 2, math.pi / 2)
        px_per_m = pixels_per_metre(depth, f, c)
        max_px = g.max_opening * px_per_m
        ext, mid = extent_along(mask, c, a, max_px)
        # Centre the fingers on the object's extent along the axis, not on the sampled pixel.
        c = c + mid * np.array([math.cos(a), -math.sin(a)])
        width = min(ext + rng.uniform(*cfg.margin) * px_per_m, max_px)
        centers.append(c)
        angles.append(a)
        widths.append(width)
        jaws.append(g.finger_width * px_per_m)
    return Grasps(np.array(centers), np.array(angles), np.array(widths), np.array(jaws), 1.0)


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
                            trials, skipped, outcomes)


def annotate_scene(
    scene: Scene,
    gripper: Gripper,
    rng: np.random.Generator,
    config: AnnotationConfig | None = None,
) -> list[ObjectAnnotation]:
    """Annotate every object of the scene (in scene order, so the result is seed-deterministic)."""
    return [annotate_object(scene, i, gripper, rng, config) for i in range(len(scene.objects))]
