# Two-stage grconvnet baseline for the bundled model's table: same simulated training data and batch size
# as configs/default_model/graspsam.yaml; trained on ground-truth-masked RGB; at test time the stage-1
# SAM (runs/default_model/pretrain/sam.safetensors) segments the object.
# Budget (since 2026-12-24): the wall-clock of GraspSAM's stage 2, not its steps; then, as GraspSAM's
# stage 2b (finetune.yaml) continues stage 2, grconvnet_finetune.yaml continues this run for stage 2b's
# wall-clock. Its 224 px
# full-resolution residual trunk costs ~3 s per batch of 8 on one thread of this 2-core CPU alone, in
# float32 and bfloat16 alike (~4.5 s beside the other two runs), so GraspSAM's 4128 steps would take
# 3.5-5 h; the budget fits one epoch of the plain + far renders. (Until then: GraspSAM's 12 epochs,
# 109 min on one thread beside the other runs on a CPU with bfloat16 units, docs/default_model.md.)
# Run: python scripts/default_model.py baselines
model: {arch: grconvnet, baseline_modality: rgb, baseline_input_size: 224, baseline_channels: 32, baseline_dropout: 0.1}
data:
  # The plain renders and the far, randomised renders of the same scenes (data.yaml).
  datasets: [jacquard:data_sim/train_single, grasp-anything:data_sim/train_clutter,
             jacquard:data_sim/train_single_far, grasp-anything:data_sim/train_clutter_far]
  train_split: train
  val_split: val
  map_overlap: narrowest  # the same targets and augmentation as GraspSAM's (graspsam.yaml)
  augment: dihedral
loss: {mask_weight: 0.0, fg_weight: 1.0, bg_weight: 1.0, geometry_region: grasp}
optim: {lr: 1.0e-3, weight_decay: 0.0}
trainer:
  # The wall-clock budget of GraspSAM's stage 2 (~50 min of one thread, trained side by side with a
  # stage-2 run on this 2-core CPU): the epochs that fit it (687 steps; the cosine completes), capped at 55 min.
  epochs: 1
  max_minutes: 55
  batch_size: 8
  accelerator: cpu
  seed: 0
  output_dir: runs/default_model/grconvnet
  checkpoint_every_n_steps: 100  # last.ckpt for a resume
  precision: bf16-mixed
  loggers: [csv]
  progress_bar: false
