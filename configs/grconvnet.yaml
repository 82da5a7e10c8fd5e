# Two-stage baseline (Table I, GR-ConvNet*): grconvnet3, 32 channels, 224 px, masked RGB input.
model: {arch: grconvnet, baseline_input_size: 224, baseline_modality: rgb, baseline_channels: 32, baseline_dropout: 0.1}
loss: {mask_weight: 0.0, fg_weight: 1.0, bg_weight: 1.0}
optim: {lr: 1.0e-3, weight_decay: 0.0}
trainer: {epochs: 50, batch_size: 8, output_dir: runs/grconvnet}
