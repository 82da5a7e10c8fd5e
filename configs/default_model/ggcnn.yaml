# Two-stage ggcnn baseline for the bundled model's table: same simulated training data and batch size
# as configs/default_model/graspsam.yaml; trained on ground-truth-masked RGB; at test time the stage-1
# SAM (runs/default_model/pretrain/sam.safetensors) segments the object.
# Budget: 12 epochs (4128 steps on the 900 cluttered scenes since 2026-12-14), as GraspSAM's,
# in bfloat16 mixed precision like it: 78 min on one thread beside the GraspSAM and GR-ConvNet runs
# (in float32 its 2340 steps on the 450 scenes had taken 83 min on one core).
# Run: python scripts/default_model.py baselines
model: {arch: ggcnn, baseline_modality: rgb, baseline_input_size: 300}
data:
  datasets: [jacquard:data_sim/train_single, grasp-anything:data_sim/train_clutter]
  train_split: train
  val_split: val
  map_overlap: narrowest  # the same targets and augmentation as GraspSAM's (graspsam.yaml)
  augment: dihedral
loss: {mask_weight: 0.0, fg_weight: 1.0, bg_weight: 1.0, geometry_region: grasp}
optim: {lr: 1.0e-3, weight_decay: 0.0}
trainer:
  epochs: 12
  batch_size: 8
  accelerator: cpu
  seed: 0
  output_dir: runs/default_model/ggcnn
  checkpoint_every_n_steps: 100  # last.ckpt for a resume
  precision: bf16-mixed
  loggers: [csv]
  progress_bar: false
