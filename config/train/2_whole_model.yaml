# Stage 2: the whole full-variant model with the authors' objective, from stage 1, plus a small matching
# term that keeps the features sharp while the GRU learns to follow them. ~2.7 s per step on a 2-core CPU.
#   riav-train --config config/train/2_whole_model.yaml    # -> runs/recipe/2_whole_model/model.pt
variant: full
height: 128
width: 160
num_views: 3
batch_size: 1
iters: 4
steps: 1800
lr: 3.0e-4
warmup_steps: 50
lr_milestones: [0.7, 0.9]
lr_factor: 0.5
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 0
synthetic_frames: 120
pose_noise_rotation_deg: 0.3
pose_noise_translation_m: 0.01
gt_pose_input_prob: 0.4
color_augment: true
scale_augment: true
clamp_prediction: true
matching_weight: 0.2
num_threads: 2
checkpoint_every: 100
log_every: 10
preview_every: 250
init_checkpoint: runs/recipe/1_matching/model.pt
out_dir: runs/recipe/2_whole_model
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 300     # exact BatchNorm statistics before the final checkpoint
