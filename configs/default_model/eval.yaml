# Evaluation of the bundled model against the two-stage baselines and the ground-truth oracle.
# Grasp success: the `graspsam eval` engine (top-1, IoU > 0.25 and angle < 30 deg), 10 positive clicks.
# Physical: `graspsam sim eval` (paper protocol: 6 cluttered objects, 10 clicks, lift 20 cm), per seed.
# Run: python scripts/default_model.py eval
prompt: 10points
seed: 0
graspsam: graspsam  # the registered detector; it loads the bundled graspsam_default
ggcnn: runs/default_model/ggcnn_far/export
grconvnet: runs/default_model/grconvnet_far/export
sam_backbone: mobile_sam_sim
sam_checkpoint: runs/default_model/pretrain/sam.safetensors
# The bundled model that the last `bundle` replaced, kept there by it: its rows ("previous bundle")
# give the before / after on the same scenes (scored when the folder exists).
previous: runs/default_model/previous
# Stage 2's model, trained on the plain renders only (the bundle before the randomised renders): its rows
# ("stage 2 only") show what stage 2b adds (scored when the folder exists).
plain: runs/default_model/graspsam/export
# The grasp-outcome model of the *_rerank rows (`python scripts/default_model.py outcome`, then `bundle`):
# each detector's grasps, plus candidates over its mask, reranked by it (graspsam.inference.reranker).
outcome: grasp_outcome_default
# Also `graspsam eval --model M --data configs/default_model/eval.yaml` (graspsam.evaluation.test_sets).
test_sets:
  single: {format: jacquard, base: data_sim/test_single_base, new: data_sim/test_single_new}
  clutter: {format: grasp-anything, root: data_sim/test_clutter}
  # The same scenes, images and prompts with each object tried 24 times instead of 8 (data.yaml): a
  # grasp on an object is judged against ~3x as many trial-verified rectangles.
  clutter_dense: {format: grasp-anything, root: data_sim/test_clutter_dense}
sim_scenes: 100  # the paper: 100 scenarios (5 attempts per object of the 20)
# Each seed is its own set of scenarios (another 20-object draw and other scenes); the table pools them
# with a 95 % interval. The stage-2 variants were chosen on seed 0's; from the width-expectile variants
# on (2026-12-14) seed 1's were looked at before some choices too (docs/default_model_experiments.md).
sim_seeds: [0, 1]
sim_image_size: 256
# A second sim eval per model with this many metres added to every predicted opening (a robot's
# pre-grasp clearance, `graspsam sim eval --opening-margin`); the first run executes the openings as
# predicted.
sim_clearance: 0.02
# Real photographs, to measure and choose on (never trained on): `python scripts/default_model.py real`
# scores each model of `real_models` with `graspsam eval` on every set, per prompt kind, top-1 and top-5.
# Cornell has no object masks: its mask (and so the click and the box) is the union of the labelled
# rectangles, so judge Cornell by grasp success, not mask IoU.
real_validation:
  cornell_val: cornell:../shared/reference/real_samples/cornell_val
  jacquard_samples: jacquard:../shared/reference/real_samples/jacquard
# Real photographs kept aside to test what real_validation chose; no choice looks at them. Cornell scenes
# pcd0102-pcd0149 (48) of the public Cornell grasping dataset: the scenes of its first folder (pcd01xx)
# that neither cornell_val nor shared/reference/real_samples/cornell holds. Put each scene's
# pcdNNNNr.png, pcdNNNNd.tiff, pcdNNNNcpos.txt and pcdNNNNcneg.txt into the folder; the real stage
# scores them when it is there (runs/default_model/eval/real_test_<model>.json) and the card shows them.
real_test:
  cornell_test: cornell:data_real/cornell_test
real_prompts: [1point, 10points, box]
real_top_k: [1, 5]
# key -> `graspsam eval` options; the bundled model as shipped, with object zoom at inference, and with
# object zoom and test-time augmentation (the settings for real photographs); the model it replaced
# (`previous`); stage 2's model (`plain`); the two-stage baselines on the stage-1 SAM's masks, as
# shipped and with test-time augmentation (the object zoom is GraspSAM's predictor's: the baselines
# see the whole masked image).
real_models:
  graspsam: [--model, graspsam]
  graspsam_zoom: [--model, graspsam, --zoom, "3.3"]
  graspsam_zoom_tta: [--model, graspsam, --zoom, "3.3", --tta]
  graspsam_previous: [--model, runs/default_model/previous]
  graspsam_previous_zoom_tta: [--model, runs/default_model/previous, --zoom, "3.3", --tta]
  graspsam_plain: [--model, runs/default_model/graspsam/export]
  graspsam_plain_zoom_tta: [--model, runs/default_model/graspsam/export, --zoom, "3.3", --tta]
  ggcnn: [--model, runs/default_model/ggcnn_far/export, --sam-backbone, mobile_sam_sim,
          --sam-checkpoint, runs/default_model/pretrain/sam.safetensors]
  ggcnn_tta: [--model, runs/default_model/ggcnn_far/export, --sam-backbone, mobile_sam_sim,
              --sam-checkpoint, runs/default_model/pretrain/sam.safetensors, --tta]
  grconvnet: [--model, runs/default_model/grconvnet_far/export, --sam-backbone, mobile_sam_sim,
              --sam-checkpoint, runs/default_model/pretrain/sam.safetensors]
  grconvnet_tta: [--model, runs/default_model/grconvnet_far/export, --sam-backbone, mobile_sam_sim,
                  --sam-checkpoint, runs/default_model/pretrain/sam.safetensors, --tta]
