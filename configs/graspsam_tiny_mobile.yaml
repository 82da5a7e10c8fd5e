# GraspSAM-tiny: MobileSAM (TinyViT) + Rein, otherwise the paper's recipe, on one GPU (batch 8).
model: {arch: graspsam, backbone: mobile_sam, adapter: rein}
prompt: {train: 10points, val: 10points}
trainer: {epochs: 50, batch_size: 8, output_dir: runs/graspsam_tiny_rein}
