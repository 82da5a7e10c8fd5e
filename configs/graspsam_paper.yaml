# The paper's recipe (GraspSAM, ICRA 2025, "Training Details"): GraspSAM-t = EfficientSAM ViT-t + Rein,
# 10 positive points from the ground-truth mask, batch 8 on 4 GPUs, 50 epochs, AdamW lr 1e-5 with
# cosine annealing, no augmentation, loss = 2 * L_mask (MSE) + 1 * L_grasp (fg 1, bg 0.01).
# Run: graspsam train configs/graspsam_paper.yaml data.datasets=[grasp-anything:/data/grasp-anything]
model:
  arch: graspsam
  backbone: efficient_sam_vitt
  adapter: rein
  sam_checkpoint: null        # null: the weights registry's cached official download
data:
  datasets: []                # FORMAT:ROOT, e.g. [jacquard:/data/jacquard]
  train_split: train          # Base (seen) set minus the validation carve-out
  val_split: val              # best-checkpoint selection; never the Base/New test splits
  num_workers: 4
prompt:
  train: 10points
  val: 10points
loss:
  mask_weight: 2.0            # lambda_1
  grasp_weight: 1.0           # lambda_2
  fg_weight: 1.0              # lambda_3
  bg_weight: 0.01             # lambda_4
  mask_loss: mse              # dice_bce = the official code's choice
optim:
  lr: 1.0e-5
  weight_decay: 0.01
  scheduler: cosine
  min_lr: 1.0e-7
trainer:
  epochs: 50
  batch_size: 2               # per GPU: 4 GPUs x 2 = the paper's batch of 8
  devices: 4
  strategy: ddp
  precision: "32"
  seed: 0
  output_dir: runs/graspsam_t_rein
  checkpoint_every_n_steps: 500
  monitor: val/loss
