# Simulated data of the bundled graspsam_default (Bullet), 256-px images, in two stages:
#   python scripts/default_model.py annotate   # physics: `graspsam sim annotate` into manifests/ (committed)
#   python scripts/default_model.py data       # pictures: `graspsam sim render` of every set (minutes)
# A fresh checkout needs only the second: the committed manifests hold every scene and trial.
# Training: Base objects only (random_urdfs ids of the Base pool), single-object and cluttered scenes.
# Held-out tests: other seeds; single-object Base and New objects, cluttered scenes mixing both.
image_size: 256
workers: 2
manifests: configs/default_model/manifests
# Appearance of the training renders (`graspsam sim render --appearance`): plain = the annotated look.
# A set with an `appearance:` of its own is another look of the same scenes and trials (`manifest:`):
# the `*_far` sets, randomised and seen from further away (appearance_far.yaml), so that the model
# meets objects at the scale and look of real photographs. The test sets are always rendered plain.
train_appearance: plain
train_render_seed: 0
sets:
  train_single: {out: data_sim/train_single, kind: single, split: base, scenes: 400, seed: 1000, candidates: 24}
  train_clutter: {out: data_sim/train_clutter, kind: clutter, split: base, scenes: 900, seed: 2000, candidates: 8}
  # The stage-1 SAM's cluttered scenes (pretrain.yaml): the first 450 scenes of train_clutter.
  train_clutter450: {out: data_sim/train_clutter450, manifest: train_clutter, scenes: 450}
  # The same scenes and trials rendered randomised and from further away (stage 2b and the baselines).
  train_single_far: {out: data_sim/train_single_far, manifest: train_single, appearance: configs/default_model/appearance_far.yaml}
  train_clutter_far: {out: data_sim/train_clutter_far, manifest: train_clutter, appearance: configs/default_model/appearance_far.yaml}
  test_single_base: {out: data_sim/test_single_base, kind: single, split: base, scenes: 200, seed: 3000, candidates: 24}
  test_single_new: {out: data_sim/test_single_new, kind: single, split: new, scenes: 200, seed: 3001, candidates: 24}
  test_clutter: {out: data_sim/test_clutter, kind: clutter, split: all, scenes: 200, seed: 4000, candidates: 8}
  # The same 200 cluttered scenes (same seed: the same images, objects and prompts), each object tried
  # with 24 candidates like the single-object sets instead of 8: with 8, an object ends with ~4.7
  # positives and a good grasp elsewhere on it counts as a miss.
  test_clutter_dense: {out: data_sim/test_clutter_dense, kind: clutter, split: all, scenes: 200, seed: 4000, candidates: 24}
