# Two-stage baseline (Table I, GG-CNN*): trained on ground-truth-masked images at 300 px; at test time
# EfficientSAM ViT-t segments the prompted object. GG-CNN's own recipe: batch 8, 50 epochs.
model: {arch: ggcnn, baseline_input_size: 300, baseline_modality: rgb}
loss: {mask_weight: 0.0, fg_weight: 1.0, bg_weight: 1.0}   # no object weighting: the baselines never had one
optim: {lr: 1.0e-3, weight_decay: 0.0}
trainer: {epochs: 50, batch_size: 8, output_dir: runs/ggcnn}
