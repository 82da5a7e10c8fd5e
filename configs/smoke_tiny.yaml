# Seconds on a CPU: the tiny test model, 2 epochs, for checking a dataset folder and the pipeline.
model: {arch: graspsam, backbone: tiny, adapter: rein, img_size: 128}
data: {max_train_samples: 16, max_val_samples: 8}
optim: {lr: 1.0e-3}
trainer: {epochs: 2, batch_size: 4, accelerator: cpu, output_dir: runs/smoke, loggers: [csv], checkpoint_every_n_steps: 0}
