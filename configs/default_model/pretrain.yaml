# Stage 1 of the bundled graspsam_default: promptable segmentation pretraining of a fresh SAM
# (TinyViT 32/64/96/128 at 256 px, every parameter trained) on the simulated training scenes.
# Run: python scripts/default_model.py pretrain   (docs/default_model.md)
datasets:
  - jacquard:data_sim/train_single
  - grasp-anything:data_sim/train_clutter
backbone: mobile_sam_sim
train_split: train
val_split: val
batch_size: 8
epochs: 7
lr: 5.0e-4
weight_decay: 0.01
seed: 0
max_minutes: 16  # wall-clock cap on a shared 2-core CPU; the run saves what it has when it stops
max_val_samples: 64
num_threads: 2
output_dir: runs/default_model/pretrain
