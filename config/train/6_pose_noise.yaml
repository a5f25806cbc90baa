# Stage 6: realistic (1 mm, 0.05 deg) instead of 1 cm / 0.3 deg per-frame noise on the given poses.
# Why: training baselines are ~10 cm, so 1 cm of independent noise per axis and frame changes the given baseline
# by ~15 % while the supervision is the exact depth: the label contradicts a correct cost volume and teaches the
# network to distrust matching. SLAM/VO poses between neighbouring keyframes err by millimetres.
#   riav-train --config config/train/6_pose_noise.yaml    # -> runs/recipe/6_pose_noise/model.pt
min_depth: 0.4
max_depth: 10.0
max_minutes: 100
variant: full
height: 128
width: 160
num_views: 3
batch_size: 1
iters: 4
steps: 1150
lr: 2.0e-4
warmup_steps: 30
lr_milestones: [0.85]
lr_factor: 0.4
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 400000
synthetic_frames: 120
pose_noise_rotation_deg: 0.05
pose_noise_translation_m: 0.001
gt_pose_input_prob: 0.4
color_augment: true
scale_augment: true
clamp_prediction: true
matching_weight: 0.2
num_threads: 2
checkpoint_every: 100
log_every: 10
preview_every: 500
init_checkpoint: runs/recipe/5_plane_range/model.pt
out_dir: runs/recipe/6_pose_noise
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 0       # re-measuring scored worse after stage 4: keep the running statistics
