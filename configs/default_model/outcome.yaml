# The grasp-outcome model that reranks grasps (graspsam.inference.reranker), trained on the cluttered
# training scenes' simulated trials: successes and failures (grasp_label_negative/), true masks.
# Run: python scripts/default_model.py outcome
train: [data_sim/train_clutter]
# Scored whole for the record (the trials of the dense-label test scenes); never used for a choice.
test: [data_sim/test_clutter_dense]
output: runs/default_model/outcome/grasp_outcome.safetensors
epochs: 15
batch_size: 128
lr: 0.002
weight_decay: 0.0001
seed: 0
width: 32
cells: 48
