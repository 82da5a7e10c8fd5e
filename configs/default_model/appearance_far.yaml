# Training renders seen from further away: every randomisation of the `randomized` preset, with the
# camera backed off up to 2.2x the annotated distances (objects ~30 % down to ~13 % of the image, the
# scale of wide real photographs such as Cornell's). The physics labels stay valid: every rectangle
# is re-projected from its world anchor. Measured in docs/default_model_experiments.md (2026-12-24).
#   used by the `*_far` sets of data.yaml (python scripts/default_model.py data)
preset: randomized
distance_scale: [1.0, 2.2]
