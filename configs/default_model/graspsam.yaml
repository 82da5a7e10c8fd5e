# Stage 2 of the bundled graspsam_default: GraspSAM on top of the stage-1 SAM, which stays frozen.
# Paper recipe (loss 2 * mask + 1 * grasp, fg 1 / bg 0.01, AdamW, cosine) with the changes a CPU budget
# forces: lr 1e-3 for a decoder and adapter trained from scratch, 12 epochs, mixed prompts (box or 10
# points) so both prompt kinds work. The paper's Rein adapter (low-rank on TinyViT) on the frozen encoder
# (since 2026-12-14; until then adapter none, whose frozen-encoder outputs can be cached: docs/default_model.md).
# Mask loss: the official code's Dice + BCE instead of the paper's MSE. The simulated objects cover
# ~2-3 % of the image (0.4-6 %), and with MSE the refined mask collapsed to empty in our earlier runs.
# Grasp targets (not the paper's; docs/training.md): angle and width supervised on the ground-truth grasp
# pixels only, the narrowest grasp kept where rectangles overlap, seeded dihedral augmentation. The width term weighs 10x the others: at
# weight 1 the openings' error (~2.3 cm) was as large as the labels' margin and many grasps closed on
# the object's top (docs/default_model.md). Too-narrow openings count 4x in the width loss (an expectile
# loss, loss.width_under_weight): the width head opens wider where it is unsure (2026-12-14).
# Since 2026-12-14: the 900 cluttered training scenes of data.yaml (12 epochs = 4128 steps),
# and bfloat16 mixed precision (trainer.precision; that CPU's AMX units; weights kept in float32; on a CPU
# without bfloat16 units it is emulated and ~10x slower: there use trainer.precision=32),
# as the two baselines: 65 min on one thread beside both baselines' training (docs/default_model.md).
# Stage 2b (finetune.yaml) continues this model on the plain and the far, randomised renders together.
# Run: python scripts/default_model.py train
model:
  arch: graspsam
  backbone: mobile_sam_sim
  adapter: rein
  sam_checkpoint: runs/default_model/pretrain/sam.safetensors
data:
  datasets: [jacquard:data_sim/train_single, grasp-anything:data_sim/train_clutter]
  train_split: train
  val_split: val
  map_overlap: narrowest
  augment: dihedral
prompt: {train: mixed, val: 10points}
loss: {mask_weight: 2.0, grasp_weight: 1.0, fg_weight: 1.0, bg_weight: 0.01, mask_loss: dice_bce, geometry_region: grasp,
       width_weight: 10.0, width_under_weight: 4.0}
optim: {lr: 1.0e-3, weight_decay: 0.01, scheduler: cosine, min_lr: 1.0e-5}
trainer:
  epochs: 12
  batch_size: 8
  accelerator: cpu
  seed: 0
  output_dir: runs/default_model/graspsam
  checkpoint_every_n_steps: 100  # last.ckpt for a resume
  precision: bf16-mixed
  loggers: [csv]
  progress_bar: false
  cache_features: true
