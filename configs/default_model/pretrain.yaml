# Stage 1 of the bundled graspsam_default: promptable segmentation pretraining of a fresh SAM
# (TinyViT 32/64/96/128 at 256 px, every parameter trained) on the simulated training scenes.
# Loss on the mask upsampled to 256 px; seeded dihedral augmentation; linear warm-up then cosine over
# max_steps (the run's length, independent of the machine). max_minutes is only a safety cap.
# Run: python scripts/default_model.py pretrain   (docs/default_model.md)
datasets:
  - jacquard:data_sim/train_single
  - grasp-anything:data_sim/train_clutter450  # the first 450 scenes of train_clutter (data.yaml)
backbone: mobile_sam_sim
train_split: train
val_split: val
batch_size: 8
epochs: 1000  # unused: max_steps sets the length
max_steps: 5000
warmup_steps: 200
augment: true
lr: 4.0e-4
weight_decay: 0.01
seed: 0
max_minutes: 75
max_val_samples: 96
num_threads: 2
output_dir: runs/default_model/pretrain
