# The GR-ConvNet baseline's counterpart of GraspSAM's stage 2b (finetune.yaml): its export continued on
# the same four sets for the wall-clock stage 2b takes (10:10 for 1374 steps on this 2-core CPU), so both
# detectors get a stage-2 run's wall-clock plus stage 2b's. At GR-ConvNet's 3.93 s per batch (one
# thread, beside other runs; grconvnet.yaml) that is 155 steps; a fresh cosine from lr 2e-4 (stage 2b's
# fifth of its stage-2 rate), capped at 11 min.
# Run: python scripts/default_model.py baselines   (grconvnet.yaml, then these overrides)
config: grconvnet.yaml
overrides:
  model.init_weights: runs/default_model/grconvnet/export
  trainer.epochs: 1
  trainer.max_steps: 155
  trainer.max_minutes: 11
  optim.lr: 2.0e-4
  trainer.output_dir: runs/default_model/grconvnet_far
