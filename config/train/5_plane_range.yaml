# Stage 5: the whole model with the inverse-depth planes over 0.4-10 m instead of the ScanNet 0.25-20 m. The
# procedural rooms are at most 8 x 7 x 3.2 m (0.1 % / 99.9 % depth quantiles 0.59 / 6.9 m): 0.25-20 m leaves ~25
# of the 64 planes there, 0.4-10 m ~40, so a plane step is 1.6x finer where the scenes are. Running BatchNorm
# statistics are kept (re-measuring them scored worse after stage 4).
#   riav-train --config config/train/5_plane_range.yaml    # -> runs/recipe/5_plane_range/model.pt
min_depth: 0.4
max_depth: 10.0
max_minutes: 95
variant: full
height: 128
width: 160
num_views: 3
batch_size: 1
iters: 4
steps: 1500
lr: 2.0e-4
warmup_steps: 30
lr_milestones: [0.85]
lr_factor: 0.4
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 200000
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
preview_every: 500
init_checkpoint: runs/recipe/4_whole_model_continue/model.pt
out_dir: runs/recipe/5_plane_range
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 0       # re-measuring scored worse after stage 4: keep the running statistics
