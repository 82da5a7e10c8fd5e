# Table IV "w/o AD": frozen encoder, decoder only. The encoder's outputs are cached after the first
# epoch, so later epochs cost only the decoder (in memory; set cache_dir for large datasets).
model: {arch: graspsam, backbone: efficient_sam_vitt, adapter: none}
trainer: {epochs: 50, batch_size: 8, cache_features: true, cache_dir: null, output_dir: runs/graspsam_t_none}
