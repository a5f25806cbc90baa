# Stage 8: real video and SLAM-level pose noise, continuing from the packaged weights at the node's size.
# Why: the packaged weights have seen only synthetic rooms, and with 1 degree + 2 cm of error on each given pose
# their depth error more than doubles. Here a quarter of the samples are real RedKitchen frames 0-799 (7-Scenes,
# depth registered into the colour camera, config/real/redkitchen_registration.json; frames 800-999 stay held
# out for validation), the synthetic three quarters carry the camera realism options, and every given pose
# (synthetic and real) errs by 0.7 degrees and 1.5 cm per frame while the supervision stays exact: the pose net
# has to correct the poses for the cost volume to agree with the labels. Needs the data:
#   scripts/fetch_real_data.sh                                   # -> data/real/redkitchen
#   riav-train --config config/train/8_real_pose_noise.yaml      # resumable: run it again to continue
# About 12 s per step on 2 idle CPU threads (600 steps: ~2 h, in sittings of max_minutes; SIGTERM stops cleanly).
# Score model.pt and model_averaged.pt on the held-out tail, the synthetic benchmark and the pose-noise table
# (docs/training.md) before replacing the packaged weights.
min_depth: 0.4
max_depth: 10.0
max_minutes: 60
variant: full
height: 256
width: 320
num_views: 3
batch_size: 1
iters: 4
steps: 600
lr: 5.0e-5
warmup_steps: 20
lr_milestones: [0.75]
lr_factor: 0.4
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 950000      # scenes no other stage used, below the benchmark's 10**6
synthetic_frames: 120
realism: {read_noise_std: 0.01, shot_noise: 0.02, motion_blur_shutter: 0.3, exposure_std: 0.08,
          white_balance_std: 0.03, vignetting: 0.25, jpeg_quality: 85}
real_data: rgbd_folder:data/real/redkitchen@0:800
real_share: 0.25
registration: config/real/redkitchen_registration.json
pose_noise_rotation_deg: 0.7
pose_noise_translation_m: 0.015
gt_pose_input_prob: 0.2            # mostly pass-1 depth, as at test time, so the pose net learns from its input
color_augment: true
scale_augment: true
clamp_prediction: true
matching_weight: 0.2
num_threads: 2
checkpoint_every: 20
average_start: 0.6
log_every: 5
preview_every: 100
init_checkpoint: riav_core/weights/riav_default.pt
out_dir: runs/recipe/8_real_pose_noise
feature_bn_momentum: 0.01
bn_recalibration_samples: 0
