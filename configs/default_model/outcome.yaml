# The grasp-outcome model that reranks grasps (graspsam.inference.reranker), trained on the cluttered
# training scenes' simulated trials: successes and failures (grasp_label_negative/).
# Run: python scripts/default_model.py outcome   (then `bundle` ships it)
train: [data_sim/train_clutter]
# Scored whole for the record (the trials of the dense-label test scenes, true masks); never used
# for a choice.
test: [data_sim/test_clutter_dense]
output: runs/default_model/outcome/grasp_outcome.safetensors
# Every trial is seen three ways: with the object's true mask; with the mask the bundled GraspSAM
# predicts for 10 clicks on it (the mask the reranker gets at test time); and with the object's mask
# united with a touching neighbour's, the neighbour's successful grasps then counting as failures
# (a mask that spread onto a neighbour). The prompt channel shows the model the clicks, so it can
# tell which part of a spread mask the user meant.
prompt_channel: true
clicks: 10
mask_model: graspsam_default
bleed_negatives: true
epochs: 12
batch_size: 128
lr: 0.002
weight_decay: 0.0001
seed: 0
width: 32
cells: 48
