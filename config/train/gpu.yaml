# The GPU continuation: from the packaged weights at 256x320, batch 8, 8 GRU iterations, bf16, with weight
# averaging after the first lr drop; the recipe of stage 8 (camera realism, SLAM-level pose noise, and the real
# RedKitchen frames 0-799 when data/real/redkitchen is present). scripts/train_on_device.sh runs it (about 10
# minutes on one GPU) and writes model.pt and model_averaged.pt to $OUT; score both on the held-out tail, the
# validation scenes (benchmarks/error_sources.py) and the pose-noise table before replacing the packaged file.
variant: full
min_depth: 0.4                     # the packaged weights' planes (stage 5); 0.25-20 m would undo that retraining
max_depth: 10.0
height: 256
width: 320
num_views: 3
batch_size: 8
iters: 8
steps: 1500
lr: 1.0e-4
warmup_steps: 50
lr_milestones: [0.7, 0.9]
data: synthetic
synthetic_seed_offset: 300000      # scenes no CPU stage saw, disjoint from the benchmark's 10**6+
pose_noise_rotation_deg: 0.7       # SLAM-level error on every given pose (stage 8): the pose net learns to fix it
pose_noise_translation_m: 0.015
gt_pose_input_prob: 0.2
realism: {read_noise_std: 0.01, shot_noise: 0.02, motion_blur_shutter: 0.3, exposure_std: 0.08,
          white_balance_std: 0.03, vignetting: 0.25, jpeg_quality: 85}
clamp_prediction: true
matching_weight: 0.2
amp: bf16
num_workers: 6
checkpoint_every: 100
average_start: 0.7                 # SWA over the checkpoints after the first lr drop -> model_averaged.pt
preview_every: 250
max_minutes: 8
init_checkpoint: riav_core/weights/riav_default.pt
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 300     # exact BatchNorm statistics before the final checkpoint
