"""How far the choice of grasp alone goes in the sim-eval scenarios (a diagnosis of the physical rate).

    python benchmarks/sim_grasp_choice.py [--model graspsam_default] [--seed 0] [--scenes 100]
                                          [--image-size 256] [--json OUT]

On each scenario of ``graspsam sim-eval`` (same seeds, scenes and 10-click prompts), the model is run
once and each strategy below picks one grasp, which is executed from the same settled scene:

* ``model``: the model's top grasp, as sim-eval executes it;
* ``mask_extent``: that grasp moved along its closing axis to the middle of the predicted mask's
  extent there, opened to that extent plus 2 cm;
* ``mask_extent_finger_check``: of the model's top 10 grasps, refined the same way, the first whose
  finger pads pass the annotator's height-map test (no pad lands > 3 cm above the fingertips' goal);
* ``planner_predicted_mask``: 32 candidates of the annotator's sampler (:mod:`graspsam.sim.annotate`)
  on the predicted mask, the finger test, ranked by the model's maps (quality x max(cos 2 dtheta, 0)
  at the candidate's centre); ``planner_predicted_mask_unranked``: the first that passes;
* ``planner_true_mask_ranked``: the same on the target's true mask, ranked by the model's maps;
* ``planner_true_mask``: the annotator's candidates on the true mask with its full pre-check (finger
  and between-the-pads tests), the first that passes: no model at all, and what an annotator's
  candidate is worth before its trial (sim-eval's oracle executes one that succeeded in a trial).

The height-map tests use the simulator's rendered depth and camera, what a robot's RGB-D camera gives.
Prints each strategy's successes, and against ``model`` the attempts it turned into successes and
into failures; then the predicted mask's IoU with the true one (mean, and the attempts at >= 0.8 with
what three of the strategies lifted there). ``model`` runs first in each freshly built scene, so its
count is sim-eval's; the others follow in the same world, and Bullet keeps contact and solver state
from one trial to the next (``docs/sim.md``), so a borderline attempt of theirs can depend on the
trials before it.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

import numpy as np

STRATEGIES = (
    "model", "mask_extent", "mask_extent_finger_check", "planner_predicted_mask",
    "planner_predicted_mask_unranked", "planner_true_mask_ranked", "planner_true_mask",
)
CLEARANCE_M = 0.02
CANDIDATES = 32
TOP_K = 10


class _MaskView:
    """The parts of a scene that ``sample_candidates`` reads, with another mask for the target."""

    def __init__(self, scene: Any, mask: np.ndarray) -> None:
        self._mask, self.depth, self.camera = mask, scene.depth, scene.camera

    def mask(self, index: int) -> np.ndarray:
        return self._mask


def _map_value(result: Any, key: str, xy: np.ndarray) -> float:
    m = result.maps[key]
    sx, sy = result.maps_scale
    ox, oy = result.maps_origin
    col = int(np.clip((xy[0] - ox) / sx, 0, m.shape[1] - 1))
    row = int(np.clip((xy[1] - oy) / sy, 0, m.shape[0] - 1))
    return float(m[row, col])


def _on_mask_extent(grasp: Any, mask: np.ndarray, scene: Any, max_opening: float) -> Any:
    from graspsam.inference.candidates import extent_along, pixels_per_metre
    from graspsam.structures.grasps import Grasps

    c, a = grasp.center[0].copy(), float(grasp.angle[0])
    px_per_m = pixels_per_metre(scene.depth, scene.camera.intrinsics[0, 0], c)
    extent, mid = extent_along(mask, c, a, max_opening * px_per_m)
    if extent <= 0:  # the axis misses the mask: keep the grasp as predicted
        return grasp
    c = c + mid * np.array([math.cos(a), -math.sin(a)])
    width = min(extent + CLEARANCE_M * px_per_m, max_opening * px_per_m)
    return Grasps(c[None], np.array([a]), np.array([width]), grasp.jaw[:1], grasp.quality[:1])


def _ranked(cands: Any, result: Any, keep: Any) -> Any:
    best, best_score = None, -math.inf
    for k in range(len(cands)):
        g = cands[k:k + 1]
        if not keep(g):
            continue
        q = _map_value(result, "quality", g.center[0])
        a = _map_value(result, "angle", g.center[0])
        score = q * max(math.cos(2 * (float(g.angle[0]) - a)), 0.0)
        if score > best_score:
            best, best_score = g, score
    return best


def _attempt(world: Any, sc: Any, predictor: Any, seed: int) -> dict[str, Any]:
    """Each strategy's grasp on scenario ``sc``, executed from its settled scene (success or not), and
    the IoU of the predicted mask with the true one."""
    from graspsam.sim.annotate import AnnotationConfig, blocked, sample_candidates
    from graspsam.sim.evaluate import on_pose_grid
    from graspsam.sim.gripper import Gripper, world_grasp_from_pixels

    scene, gripper, hm = sc.scene, Gripper(world), sc.scene.heightmap
    body = scene.objects[sc.target].body
    predictor.set_image(scene.rgb, depth=scene.depth)
    result = predictor.predict_batch([sc.prompt], top_k=TOP_K)[0]
    mask, top = result.mask.astype(bool), result.grasps
    annotation = AnnotationConfig()

    def world_grasp(g: Any) -> Any:
        return world_grasp_from_pixels(g[:1], scene.depth, scene.camera, hm)[0]

    def fingers_clear(g: Any) -> bool:
        # An id no object has: the between-the-pads test would see the target itself.
        return blocked(world_grasp(g), hm, -1, gripper.config, gripper.trial) != "finger"

    def fully_clear(g: Any) -> bool:
        return blocked(world_grasp(g), hm, body, gripper.config, gripper.trial) is None

    def first(cands: Any, keep: Any) -> Any:
        return next((cands[k:k + 1] for k in range(len(cands)) if keep(cands[k:k + 1])), None)

    refined = [_on_mask_extent(top[k:k + 1], mask, scene, gripper.config.max_opening) if mask.any()
               else top[k:k + 1] for k in range(len(top))]
    on_true = sample_candidates(scene, sc.target, CANDIDATES, np.random.default_rng([seed, sc.index, 5]),
                                annotation, gripper.config)
    choice = {
        "model": top[:1],
        "mask_extent": refined[0] if refined else None,
        "mask_extent_finger_check": next((g for g in refined if fingers_clear(g)),
                                         refined[0] if refined else None),
        "planner_predicted_mask": None,
        "planner_predicted_mask_unranked": None,
        "planner_true_mask_ranked": _ranked(on_true, result, fingers_clear),
        "planner_true_mask": first(on_true, fully_clear),
    }
    if mask.any():
        on_pred = sample_candidates(_MaskView(scene, mask), 0, CANDIDATES,
                                    np.random.default_rng([seed, sc.index, 5]), annotation, gripper.config)
        choice["planner_predicted_mask"] = _ranked(on_pred, result, fingers_clear)
        choice["planner_predicted_mask_unranked"] = first(on_pred, fingers_clear)
    truth = scene.mask(sc.target).astype(bool)
    out: dict[str, Any] = {"mask_iou": float((mask & truth).sum() / max((mask | truth).sum(), 1))}
    for name in STRATEGIES:
        g = choice[name]
        if g is None or not len(g):  # nothing to execute: a failed attempt, as in sim-eval
            out[name] = False
            continue
        world.restore_settled()
        out[name] = bool(gripper.execute(on_pose_grid(world_grasp(g)), target=body).success)
    return out


def run(model: str, seed: int, scenes: int, image_size: int) -> dict[str, Any]:
    from graspsam.inference.predictor import GraspPredictor
    from graspsam.sim.evaluate import SimEvalConfig, build_scenario, object_set_for_eval
    from graspsam.sim.world import World

    predictor = GraspPredictor.from_pretrained(model)
    config = SimEvalConfig(scenes=scenes, seed=seed, image_size=image_size)
    objects = object_set_for_eval(config)
    records = []
    t0 = time.perf_counter()
    with World() as world:
        for i in range(scenes):
            sc = build_scenario(world, config, objects, i)
            rec = {"scene": i, "target": sc.target_spec.name, "split": sc.target_spec.split,
                   **_attempt(world, sc, predictor, seed)}
            records.append(rec)
            print(f"[{i + 1}/{scenes}] {sc.target_spec.name}: "
                  + " ".join(f"{n}={int(rec[n])}" for n in STRATEGIES), file=sys.stderr, flush=True)
    rows = {name: {"successes": sum(r[name] for r in records),
                   "gained": sum(r[name] and not r["model"] for r in records),
                   "lost": sum(r["model"] and not r[name] for r in records)} for name in STRATEGIES}
    ious = np.array([r["mask_iou"] for r in records])
    good = ious >= 0.8
    masks = {"mean_iou": float(ious.mean()), "iou_at_least_0.8": int(good.sum()),
             **{f"{name}_lifted_iou_at_least_0.8": int(sum(r[name] for r, g in zip(records, good) if g))
                for name in ("model", "planner_predicted_mask", "planner_true_mask")}}
    return {"model": model, "seed": seed, "scenes": scenes, "image_size": image_size, "strategies": rows,
            "masks": masks, "records": records, "seconds": round(time.perf_counter() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="graspsam_default", help="bundled name or checkpoint path")
    parser.add_argument("--seed", type=int, default=0, help="sim-eval seed (set of scenarios)")
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--image-size", type=int, default=256)
    parser.add_argument("--json", metavar="OUT", default=None, help="write the report as JSON ('-' = stdout)")
    args = parser.parse_args(argv)
    from graspsam.utils.io import write_json

    report = run(args.model, args.seed, args.scenes, args.image_size)
    print(f"{args.model}, sim-eval seed {args.seed}, {args.scenes} scenarios ({report['seconds']} s)")
    print(f"{'strategy':34s} {'lifted':>7s} {'gained':>7s} {'lost':>5s}")
    for name, row in report["strategies"].items():
        print(f"{name:34s} {row['successes']:7d} {row['gained']:7d} {row['lost']:5d}")
    m = report["masks"]
    lifted = " / ".join(str(m[f"{n}_lifted_iou_at_least_0.8"])
                        for n in ("model", "planner_predicted_mask", "planner_true_mask"))
    print(f"predicted mask: mean IoU {m['mean_iou']:.3f}; IoU >= 0.8 on {m['iou_at_least_0.8']} attempts, "
          f"where model / planner_predicted_mask / planner_true_mask lifted {lifted}")
    if args.json:
        write_json(report, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
