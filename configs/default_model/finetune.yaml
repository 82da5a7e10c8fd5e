# Stage 2b of the bundled graspsam_default: stage 2's GraspSAM (graspsam.yaml, plain renders) continued
# on the plain renders and the far, randomised renders of the same training scenes together (data.yaml's
# `*_far` sets, appearance_far.yaml), so that it meets objects at the scale and look of real photographs
# while keeping the simulated test sets' scale. The SAM stays frozen. 2 epochs over the four sets (1374
# steps), a fresh cosine from lr 2e-4. Each batch draws its prompt kind from a box, ten clicks or one
# click: stage 2 trains on boxes and ten clicks only, and one click is what a user gives most.
# Chosen against stage 2 on both looks from the start (as many steps, 4122; it lost 5.7 points of
# clutter H and 21 of 200 simulated lifts), against stage 2 on the far renders alone, against this
# stage without one-click batches and against the bundle continued one epoch with them, on the real
# validation scenes and the simulated test sets (docs/default_model_experiments.md, 2026-12-24).
# Run: python scripts/default_model.py finetune   (= graspsam train graspsam.yaml + these overrides)
config: graspsam.yaml
overrides:
  model.init_weights: runs/default_model/graspsam/export
  data.datasets: [jacquard:data_sim/train_single, grasp-anything:data_sim/train_clutter,
                  jacquard:data_sim/train_single_far, grasp-anything:data_sim/train_clutter_far]
  prompt.train: [box, 10points, 1point]
  trainer.epochs: 2
  optim.lr: 2.0e-4
  trainer.output_dir: runs/default_model/graspsam_far
