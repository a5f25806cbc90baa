# Continuation of stage 2 (config/train_synthetic.yaml): the whole model with the authors' objective plus the
# matching term, on new scenes (seeds 100,000 +), starting from config/train_matching_continue.yaml's result,
# so the GRU learns to follow the sharper cost volume. Same per-step cost as stage 2 (~2.7 s on 2 CPU cores).
#   riav-train --config config/train_matching_continue.yaml    # -> runs/matching_continue/model.pt
#   riav-train --config config/train_synthetic_continue.yaml   # -> runs/synthetic_continue/model.pt
variant: full
height: 128
width: 160
num_views: 3
batch_size: 1
iters: 4
steps: 1300
lr: 2.0e-4
warmup_steps: 30
lr_milestones: [0.6, 0.85]
lr_factor: 0.4
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 100000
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
init_checkpoint: runs/matching_continue/model.pt
out_dir: runs/synthetic_continue
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 300     # exact BatchNorm statistics before the final checkpoint
