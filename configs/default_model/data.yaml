# Simulated data of the bundled graspsam_default (Bullet, `graspsam sim generate`), 256-px images.
# Training: Base objects only (random_urdfs ids of the Base pool), single-object and cluttered scenes.
# Held-out tests: other seeds; single-object Base and New objects, cluttered scenes mixing both.
# Run: python scripts/default_model.py data   (resumable: rerun to finish an interrupted run)
image_size: 256
workers: 2
sets:
  train_single: {out: data_sim/train_single, kind: single, split: base, scenes: 400, seed: 1000, candidates: 24}
  # The stage-1 SAM's cluttered scenes (pretrain.yaml); stage 2 and the baselines train on all 900 of
  # train_clutter, whose first 450 are these (same seed: hard links, then 450 more scenes; fourteenth session).
  train_clutter450: {out: data_sim/train_clutter450, kind: clutter, split: base, scenes: 450, seed: 2000, candidates: 8}
  train_clutter: {out: data_sim/train_clutter, kind: clutter, split: base, scenes: 900, seed: 2000, candidates: 8,
                  extends: train_clutter450}
  test_single_base: {out: data_sim/test_single_base, kind: single, split: base, scenes: 200, seed: 3000, candidates: 24}
  test_single_new: {out: data_sim/test_single_new, kind: single, split: new, scenes: 200, seed: 3001, candidates: 24}
  test_clutter: {out: data_sim/test_clutter, kind: clutter, split: all, scenes: 200, seed: 4000, candidates: 8}
  # The same 200 cluttered scenes (same seed: the same images, objects and prompts), each object tried
  # with 24 candidates like the single-object sets instead of 8: with 8, an object ends with ~4.7
  # positives and a good grasp elsewhere on it counts as a miss (tenth session).
  test_clutter_dense: {out: data_sim/test_clutter_dense, kind: clutter, split: all, scenes: 200, seed: 4000, candidates: 24}
