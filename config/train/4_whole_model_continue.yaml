# Stage 4: the whole model again from stage 3, on new scenes (seeds 100,000+), so the GRU learns to follow the
# sharper cost volume. The packaged lineage continues from this run's step-600 checkpoint (-s steps=600 stops
# there; its later, low-learning-rate steps scored worse on validation).
#   riav-train --config config/train/4_whole_model_continue.yaml    # -> runs/recipe/4_whole_model_continue/model.pt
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
init_checkpoint: runs/recipe/3_matching_continue/model.pt
out_dir: runs/recipe/4_whole_model_continue
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 300     # exact BatchNorm statistics before the final checkpoint
