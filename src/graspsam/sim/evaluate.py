"""``sim eval``: the paper's robot protocol (§ "Prompt-driven grasping in the real-world") in Bullet.

The paper placed 6 of 20 household objects in clutter, prompted GraspSAM with 10 random GUI clicks on
the target, executed the top grasp with a Robotiq 2F-140 and counted a failure when the wrong object
was picked or the target was not lifted 20 cm; 5 attempts per object, 100 scenarios. Here:

* the 20-object set is drawn with the seed: 10 Base and 5 New ``random_urdfs`` plus 5 everyday models
  (New categories), so the report splits Base vs New;
* scenario ``i`` targets object ``set[i % 20]`` (so ``--scenes 100`` gives 5 attempts per object) among
  5 others drawn from the rest, dropped in a 16 cm square;
* the prompt is made from the target's true mask: ``10points`` (10 random clicks, the paper's),
  ``1point``, ``box`` (the mask's bounding box) or ``text`` (the object's phrase);
* the detector's top grasp is executed with the simulated gripper (lift 0.2 m, hold 1 s); success
  means the target, and only the target, rose and is held.

Detectors that need the ground truth (the oracle) get the target's mask and its trial-verified grasps
(:func:`graspsam.sim.annotate.annotate_object`); others get only the image, depth and prompt. Every
random draw is seeded from ``[seed, i]``, so a report is reproducible.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from graspsam.inference.detector import GroundTruth
from graspsam.sim.annotate import AnnotationConfig, annotate_object
from graspsam.sim.objects import ObjectSpec, everyday_objects, random_urdf_objects
from graspsam.sim.scenes import Scene, SceneConfig, build_scene
from graspsam.sim.world import World
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt, clicks_of, prompt_kind

if TYPE_CHECKING:
    from graspsam.sim.gripper import WorldGrasp

PROMPTS = ("10points", "1point", "box", "text")


@dataclass
class SimEvalConfig:
    scenes: int = 100
    seed: int = 0
    prompt: str = "10points"
    objects_per_scene: int = 6
    base_objects: int = 10
    new_objects: int = 5
    everyday: int = 5
    image_size: int = 512
    gt_candidates: int = 24  # oracle ground truth: candidates tried on the target ...
    gt_positives: int = 1  # ... stopping after this many successes (the oracle executes one)
    # Metres added to every detector's predicted opening before the gripper executes it: a robot's
    # pre-grasp clearance (0: the opening as predicted). The gripper still clips at its maximum.
    opening_margin: float = 0.0

    def __post_init__(self) -> None:
        self.prompt = prompt_kind(self.prompt)
        if self.prompt not in PROMPTS:
            raise ValueError(f"prompt must be one of {PROMPTS}, got {self.prompt!r}")
        if self.scenes < 1:
            raise ValueError(f"scenes must be >= 1, got {self.scenes}")
        if not 0.0 <= self.opening_margin <= 0.14:
            raise ValueError(f"opening_margin must be in [0, 0.14] m, got {self.opening_margin}")
        if self.set_size < self.objects_per_scene or self.objects_per_scene < 1:
            raise ValueError(f"need 1 <= objects_per_scene ({self.objects_per_scene}) <= object set size "
                             f"({self.set_size})")

    @property
    def set_size(self) -> int:
        return self.base_objects + self.new_objects + self.everyday


def object_set_for_eval(config: SimEvalConfig) -> list[ObjectSpec]:
    """The seeded evaluation set (default 20 objects: 10 Base, 5 New random_urdfs, 5 everyday).

    A drawn object that falls through the table when dropped on it alone (a few random_urdfs are too
    small for the table's collision, e.g. ru168) could never be a target: it is replaced by the first
    object of a seeded order of the rest of its pool that does not. The other draws are unchanged, so
    a set without such an object is the one every earlier version drew.
    """
    rng = np.random.default_rng([config.seed, 11])
    out: list[ObjectSpec] = []
    pools = ((random_urdf_objects("base"), config.base_objects),
             (random_urdf_objects("new"), config.new_objects), (everyday_objects(), config.everyday))
    for p, (pool, k) in enumerate(pools):
        if k > len(pool):
            raise ValueError(f"asked for {k} objects from a pool of {len(pool)}")
        picked = [int(i) for i in sorted(rng.choice(len(pool), size=k, replace=False))]
        if any(falls_through_table(pool[i]) for i in picked):
            spares = (int(i) for i in np.random.default_rng([config.seed, 13, p]).permutation(len(pool))
                      if int(i) not in picked)
            picked = sorted(i if not falls_through_table(pool[i])
                            else next(j for j in spares if not falls_through_table(pool[j])) for i in picked)
        out += [pool[i] for i in picked]
    return out


_FALLS_THROUGH: dict[tuple[str, str, float], bool] = {}


def falls_through_table(spec: ObjectSpec) -> bool:
    """Whether ``spec``, dropped alone from 5 cm onto the table, ends up below it (cached per object)."""
    key = (spec.name, str(spec.path), float(spec.scale))
    if key not in _FALLS_THROUGH:

        with World() as world:
            body = world.add_object(spec, np.array([0.0, 0.0, 0.05]), np.array([0.0, 0.0, 0.0, 1.0]))
            world.settle()
            # An object that fell through keeps falling while the world settles, and in a long fall
            # Bullet's pose can end as NaN: anything not at rest on the table counts.
            _FALLS_THROUGH[key] = not bool(world.pose(body)[0][2] >= -0.01)
    return _FALLS_THROUGH[key]


def prompt_clicks(kind: str) -> int:
    """Clicks of a mask prompt kind (``"10points"`` -> 10, ``"box"`` -> 0); ``text`` and ``mixed``
    are not made from a mask here."""
    kind = prompt_kind(kind)
    if kind in ("text", "mixed"):
        raise ValueError(f"a {kind!r} prompt is not made from a mask; use 1point, 3points, 5points, "
                         "10points or box")
    return clicks_of(kind)


def mask_prompt(mask: np.ndarray, kind: str, rng: np.random.Generator) -> Prompt:
    """The prompt sim eval makes from an object's mask: N positive clicks on it (pixel centres, drawn
    from ``rng``) or its box (``x1``, ``y1`` exclusive); ``kind`` as :func:`prompt_clicks` reads it."""
    n = prompt_clicks(kind)
    ys, xs = np.nonzero(mask)
    if not len(xs):
        raise ValueError("cannot prompt an object whose mask is empty")
    if n == 0:
        return Prompt(box=np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float32))
    pick = rng.choice(len(xs), size=n, replace=len(xs) < n)
    pts = np.stack([xs[pick], ys[pick]], 1) + 0.5
    return Prompt(point_coords=pts, point_labels=np.ones(n, dtype=np.int64))


def make_prompt(scene: Scene, index: int, kind: str, rng: np.random.Generator) -> Prompt:
    if kind == "text":
        return Prompt(text=scene.objects[index].text)
    return mask_prompt(scene.mask(index), kind, rng)


def _needs_ground_truth(detector: Any) -> bool:
    return getattr(detector, "name", "") == "oracle" or bool(getattr(detector, "uses_ground_truth", False))


def sim_eval(
    detector: Any,
    config: SimEvalConfig,
    pictures: str | Path | None = None,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run the protocol with ``detector`` (a :class:`graspsam.inference.detector.GraspDetector`)."""
    from graspsam.sim.gripper import Gripper, world_grasp_from_pixels

    objects = object_set_for_eval(config)
    needs_gt = _needs_ground_truth(detector)
    attempts: list[dict[str, Any]] = []
    t_detect = t_sim = 0.0
    if pictures is not None:
        Path(pictures).mkdir(parents=True, exist_ok=True)
    with World() as world:
        for i in range(config.scenes):
            t0 = time.perf_counter()
            sc = build_scenario(world, config, objects, i)
            scene, target, target_spec, prompt = sc.scene, sc.target, sc.target_spec, sc.prompt
            gripper = Gripper(world)
            gt = None
            if needs_gt:
                ann = annotate_object(scene, target, gripper, np.random.default_rng([config.seed, i, 1]),
                                      AnnotationConfig(candidates_per_object=config.gt_candidates,
                                                       stop_after_positives=config.gt_positives))
                gt = [GroundTruth(mask=scene.mask(target), grasps=ann.positives)]
            t_sim += time.perf_counter() - t0
            t0 = time.perf_counter()
            pred = detector.predict(scene.rgb, [prompt], depth=scene.depth,
                                    intrinsics=scene.camera.intrinsics, ground_truth=gt, top_k=1)[0]
            t_detect += time.perf_counter() - t0
            t0 = time.perf_counter()
            record: dict[str, Any] = {"scene": i, "target": target_spec.name, "split": target_spec.split,
                                      "text": scene.objects[target].text,
                                      "objects": [o.name for o in scene.objects], "prompt": prompt.to_dict()}
            grasp = pred.grasps[:1] if len(pred.grasps) else Grasps.empty()
            if not len(grasp):
                record.update(success=False, reason="no_grasp", grasp=None)
            else:
                try:
                    wg = world_grasp_from_pixels(grasp, scene.depth, scene.camera, scene.heightmap)[0]
                    if config.opening_margin:
                        wg = replace(wg, opening=wg.opening + config.opening_margin)
                    wg = on_pose_grid(wg)
                except ValueError as exc:  # grasp centre outside the image / no depth there
                    record.update(success=False, reason="invalid_grasp", grasp=grasp.to_dict()["grasps"][0],
                                  error=str(exc))
                else:
                    world.restore_settled()
                    body = scene.objects[target].body
                    outcome = gripper.execute(wg, target=body)
                    record.update(success=outcome.success, reason=outcome.reason,
                                  grasp=grasp.to_dict()["grasps"][0], world_grasp=wg.to_dict(),
                                  trial={"contact_stop": outcome.contact_stop,
                                         "gripped_target": body in outcome.gripped,
                                         "target_rise": round(outcome.rise.get(body, 0.0), 4),
                                         "commanded_opening": round(outcome.commanded_opening, 6)})
            record["failure"] = failure_mode(record)
            t_sim += time.perf_counter() - t0
            if pictures is not None:
                name = f"{i:04d}_{target_spec.name}_{'ok' if record['success'] else 'fail'}.png"
                _save_picture(Path(pictures) / name, scene, target, prompt, grasp, record)
                record["picture"] = name
            attempts.append(record)
            if progress is not None:
                progress(i + 1, config.scenes, record)
    report = summarize(attempts)
    report.update(predictor=getattr(detector, "name", type(detector).__name__), config=asdict(config),
                  object_set=[{"name": o.name, "split": o.split, "source": o.source} for o in objects],
                  attempt_log=attempts,
                  timing={"detector_seconds": round(t_detect, 3), "simulation_seconds": round(t_sim, 3)})
    return report


# A simulated trial is chaotic near the edge of success: the same weights run with one thread and with
# two predicted yaws 1e-7 rad apart, and 3 of 100 attempts flipped (measured, docs/sim.md). So
# that float noise in a prediction cannot change a sim eval figure, the executed pose is snapped to a
# grid far finer than any robot's repeatability; two poses then differ only when the prediction does.
POSE_GRID_M = 1e-4  # 0.1 mm, for x, y, surface height and opening
POSE_GRID_RAD = 1e-4  # 0.006 deg, for the yaw


def on_pose_grid(grasp: WorldGrasp) -> WorldGrasp:
    """``grasp`` with every field on the pose grid."""
    def snap(v: float, step: float) -> float:
        return round(round(v / step) * step, 10)

    return replace(grasp, x=snap(grasp.x, POSE_GRID_M), y=snap(grasp.y, POSE_GRID_M),
                   surface_z=snap(grasp.surface_z, POSE_GRID_M), yaw=snap(grasp.yaw, POSE_GRID_RAD),
                   opening=snap(grasp.opening, POSE_GRID_M))


@dataclass
class Scenario:
    """One sim eval attempt before the detector sees it: the settled scene, its target and prompt."""

    index: int
    scene: Scene
    target: int  # index into scene.objects
    target_spec: ObjectSpec
    prompt: Prompt


def build_scenario(world: Any, config: SimEvalConfig, objects: list[ObjectSpec], index: int) -> Scenario:
    """Scenario ``index`` of the protocol on ``objects`` (:func:`object_set_for_eval`): the target is
    ``objects[order[index % n]]`` for a seeded order, among ``objects_per_scene - 1`` others drawn
    with ``rng([seed, index])``, which then draws the prompt. Leaves the world settled in the scene."""
    order = np.random.default_rng([config.seed, 12]).permutation(len(objects))
    target_spec = objects[int(order[index % len(objects)])]
    rng = np.random.default_rng([config.seed, index])
    others = [o for o in objects if o.name != target_spec.name]
    picked = [others[j] for j in rng.choice(len(others), size=config.objects_per_scene - 1, replace=False)]
    scene_cfg = SceneConfig(kind="clutter", image_size=config.image_size)
    scene, target = _scene_with_target(world, [target_spec, *picked], target_spec, scene_cfg, config.seed,
                                       index)
    return Scenario(index, scene, target, target_spec, make_prompt(scene, target, config.prompt, rng))


def _scene_with_target(world: Any, objects: list[ObjectSpec], target: ObjectSpec, cfg: SceneConfig,
                       seed: int, index: int) -> tuple[Scene, int]:
    """A clutter scene where the target ended up visible (re-dropped with a new sub-seed if not; after
    8 such drops it is dropped last, onto the pile, so that a small object is not always buried)."""
    on_top = [o for o in objects if o.name != target.name] + [target]
    for retry in range(16):
        order = objects if retry < 8 else on_top
        scene = build_scene(world, order, cfg, np.random.SeedSequence([seed, index, 100 + retry]))
        for k, o in enumerate(scene.objects):
            if o.name == target.name:
                return scene, k
    raise RuntimeError(f"scene {index}: target {target.name!r} never came to rest in view")


FAILURE_MODES = (
    "slipped", "approach_blocked", "missed", "wrong_object", "dropped", "no_grasp", "invalid_grasp",
)


def failure_mode(record: dict[str, Any]) -> str | None:
    """What went wrong in an executed attempt (``None`` on success), from the trial's contacts.

    ``slipped``: the target was between both fingers once they closed but did not rise with them;
    ``approach_blocked``: a finger came down on something before reaching the grasp depth (an
    opening too narrow for the object, or a neighbour in the way) and the target was not gripped;
    ``missed``: the fingers closed without the target between them; ``wrong_object`` / ``dropped``
    as the trial's reason. Attempts that were never executed (``no_grasp``, ``invalid_grasp``) have
    their reason as the mode.
    """
    if record["success"]:
        return None
    trial = record.get("trial")
    if trial is None or record["reason"] != "not_lifted":
        return str(record["reason"])
    if trial["gripped_target"]:
        return "slipped"
    return "approach_blocked" if trial["contact_stop"] else "missed"


def wilson_interval(successes: int, attempts: int, z: float = 1.96) -> tuple[float, float] | None:
    """Wilson score interval of a success rate (95 % for the default ``z``); ``None`` for no attempts.

    100 attempts leave a rate near 60 % uncertain by about +-10 points: differences of a few points
    between two detectors on one set of scenarios are noise.
    """
    if attempts <= 0:
        return None
    if not 0 <= successes <= attempts:
        raise ValueError(f"successes must be within 0..{attempts}, got {successes}")
    p = successes / attempts
    denom = 1 + z * z / attempts
    centre = (p + z * z / (2 * attempts)) / denom
    half = z * np.sqrt(p * (1 - p) / attempts + z * z / (4 * attempts * attempts)) / denom
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def pool_reports(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """One summary over the attempts of several reports (e.g. the scenario sets of several seeds),
    with each report's own count under ``per_seed`` (keyed by its seed, as text for JSON)."""
    if not reports:
        raise ValueError("pool_reports needs at least one report")
    pooled = summarize([a for r in reports for a in r["attempt_log"]])
    keep = ("successes", "attempts", "success_rate")
    pooled["per_seed"] = {str(r["config"]["seed"]): {k: r[k] for k in keep} for r in reports}
    return pooled


def summarize(attempts: list[dict[str, Any]]) -> dict[str, Any]:
    def rate(rows: list[dict[str, Any]]) -> dict[str, Any]:
        n = len(rows)
        s = sum(1 for r in rows if r["success"])
        return {"attempts": n, "successes": s, "success_rate": s / n if n else None,
                "interval_95": wilson_interval(s, n)}

    per_object = {}
    for name in sorted({a["target"] for a in attempts}):
        rows = [a for a in attempts if a["target"] == name]
        per_object[name] = {"split": rows[0]["split"], **rate(rows)}
    overall = rate(attempts)
    return {
        "success_rate": overall["success_rate"],
        "attempts": overall["attempts"],
        "successes": overall["successes"],
        "interval_95": overall["interval_95"],
        "base": rate([a for a in attempts if a["split"] == "base"]),
        "new": rate([a for a in attempts if a["split"] == "new"]),
        "per_object": per_object,
        "reasons": dict(sorted(Counter(a["reason"] for a in attempts).items())),
        "failure_modes": dict(sorted(Counter(failure_mode(a) for a in attempts if not a["success"]).items())),
    }


def _save_picture(path: Path, scene: Scene, target: int, prompt: Prompt, grasp: Grasps,
                  record: dict[str, Any]) -> None:
    from PIL import Image, ImageDraw

    img = scene.rgb.copy()
    edge = scene.mask(target)
    border = edge & ~(np.roll(edge, 1, 0) & np.roll(edge, -1, 0) & np.roll(edge, 1, 1) & np.roll(edge, -1, 1))
    img[border] = (255, 255, 0)
    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    if prompt.point_coords is not None:
        for x, y in prompt.point_coords:
            draw.ellipse([x - 3, y - 3, x + 3, y + 3], outline=(0, 255, 255), width=2)
    if prompt.box is not None:
        draw.rectangle(prompt.box.tolist(), outline=(0, 255, 255), width=2)
    colour = (0, 220, 0) if record["success"] else (255, 0, 0)
    if len(grasp):
        corners = grasp.corners[0]
        draw.polygon([tuple(map(float, c)) for c in corners], outline=colour, width=3)
        draw.line([tuple(map(float, corners[0])), tuple(map(float, corners[3]))], fill=(0, 0, 255), width=3)
        draw.line([tuple(map(float, corners[1])), tuple(map(float, corners[2]))], fill=(0, 0, 255), width=3)
    draw.text((4, 4), f"{record['target']} ({record['split']}): {record['reason']}", fill=colour)
    im.save(path)


def print_progress(k: int, n: int, record: dict[str, Any]) -> None:
    print(f"[{k}/{n}] {record['target']} ({record['split']}): "
          f"{'success' if record['success'] else 'failure'} ({record['reason']})", file=sys.stderr)


__all__ = [
    "PROMPTS", "Scenario", "SimEvalConfig", "build_scenario", "make_prompt", "mask_prompt",
    "object_set_for_eval", "prompt_clicks", "sim_eval", "summarize",
]
