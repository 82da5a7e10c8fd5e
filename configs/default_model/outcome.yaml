# The grasp-outcome model that reranks grasps (graspsam.inference.reranker), trained on the cluttered
# training scenes' simulated trials: successes and failures (grasp_label_negative/), true masks.
# Run: python scripts/default_model.py outcome   (then `bundle` ships it)
train: [data_sim/train_clutter]
# Scored whole for the record (the trials of the dense-label test scenes); never used for a choice.
test: [data_sim/test_clutter_dense]
output: runs/default_model/outcome/grasp_outcome.safetensors
# A variant measured on 2026-12-15 (docs/default_model_experiments.md) reads the prompt's clicks and
# sees every trial also with GraspSAM's predicted mask and with a mask spread onto a touching
# neighbour (prompt_channel: true, prompts: [10points], mask_model: graspsam_default,
# bleed_negatives: true, epochs: 12, depth_step: null). It lifted more with the 10-click protocol
# (169 against 161 of 200) but fewer with one click (50 against 65 of 100) or a box (62 against 83):
# it was trained with 10 clicks only. Trained with every kind (prompts: [10points, 1point, box],
# 2026-12-18) it lifted no more than its control. Not shipped.
prompt_channel: false
epochs: 15
batch_size: 128
lr: 0.002
weight_decay: 0.0001
seed: 0
width: 32
cells: 48
