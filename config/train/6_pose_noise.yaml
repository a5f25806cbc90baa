# Stage 2d: the whole model again, from the packaged stage-2c weights, with realistic (1 mm, 0.05 deg) instead of
# 1 cm / 0.3 deg per-frame pose noise on the given poses.
# Why: the training samples' baselines are ~10 cm, so 1 cm of independent noise per axis and frame changes the
# given baseline by ~15 % per sample (measured: the stage-2c model's median depth/GT ratio on training samples
# spreads 0.63-1.37 with the noisy poses, 0.68-1.04 with the true ones) while the supervision is the exact depth.
# The cost volume is then often right and the label says otherwise, which teaches the network to distrust
# matching. Relative poses from SLAM/VO between neighbouring keyframes err by millimetres, not centimetres.
# Planes stay at 0.4-10 m (stage 2c); scenes are drawn from seeds no earlier stage used (400,000+).
#   riav-train --config config/train_synthetic_clean.yaml    # -> runs/synthetic_clean/model.pt
min_depth: 0.4
max_depth: 10.0
max_minutes: 100
variant: full
height: 128
width: 160
num_views: 3
batch_size: 1
iters: 4
steps: 1150                        # planned 1,600; cut at step 134 when steps took ~5 s (not 3.7 s), so the lr drop lands inside the session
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
init_checkpoint: riav_core/weights/riav_default.pt
out_dir: runs/synthetic_clean
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 0       # stage 2b: the re-measured final checkpoint scored worse; keep the running statistics
