"""The ground-truth oracle: it returns a true grasp of the prompted object, so it bounds any model."""

from __future__ import annotations

import numpy as np

from graspsam.inference.detector import GraspPrediction, GroundTruth, check_shared_options
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt


class OracleDetector:
    """Returns the ground-truth grasps of the prompted object, best quality first.

    With ``seed`` set, ties in quality are broken by a seeded shuffle rather than file order, so the
    oracle does not favour whichever grasp an annotator wrote first.
    """

    name = "oracle"

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def predict(
        self,
        image: np.ndarray,
        prompts: list[Prompt],
        *,
        depth: np.ndarray | None = None,
        intrinsics: np.ndarray | None = None,
        ground_truth: list[GroundTruth] | None = None,
        top_k: int = 1,
    ) -> list[GraspPrediction]:
        if ground_truth is None or len(ground_truth) != len(prompts):
            raise ValueError("the oracle needs one GroundTruth per prompt")
        rng = np.random.default_rng(self.seed)
        out = []
        for gt in ground_truth:
            grasps = gt.grasps
            if len(grasps):
                grasps = grasps[rng.permutation(len(grasps))].sorted()[:top_k]
            else:
                grasps = Grasps.empty()
            out.append(GraspPrediction(grasps=grasps, mask=gt.mask.astype(bool)))
        return out


def build_oracle(seed: int = 0, **shared: object) -> OracleDetector:
    check_shared_options("oracle", shared)
    return OracleDetector(seed=seed)
