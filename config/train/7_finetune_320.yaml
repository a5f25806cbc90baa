# Stage 7: fine-tune at the node's default inference size, 320x256. Why: at 320x256 the cost volume's
# winner-take-all depth is far better than at 160x128 (validation δ<1.25 0.562 -> 0.662), but a model trained at
# 160x128 does not pass it on (final depth 0.798 -> 0.779): the GRU and the convex upsampling must learn the
# finer size. ~22 s per step on 2 CPU threads. From 60 % of the run on, every checkpoint joins a running weight
# average (SWA) in model_averaged.pt. The packaged weights ran this stage three times, each on new scenes and
# from the previous run's model.pt, and are the model_averaged.pt of the third (docs/training.md):
#   riav-train --config config/train/7_finetune_320.yaml    # -> runs/recipe/7_finetune_320/model.pt
# Seeds must stay below 10**6 (the benchmark's; build_dataset refuses them).
min_depth: 0.4
max_depth: 10.0
max_minutes: 90
variant: full
height: 256
width: 320
num_views: 3
batch_size: 1
iters: 4
steps: 200
lr: 1.0e-4
warmup_steps: 10
lr_milestones: [0.75]
lr_factor: 0.4
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 700000
synthetic_frames: 120
pose_noise_rotation_deg: 0.05
pose_noise_translation_m: 0.001
gt_pose_input_prob: 0.4
color_augment: true
scale_augment: true
clamp_prediction: true
matching_weight: 0.2
num_threads: 2
checkpoint_every: 20
average_start: 0.6               # SWA over the checkpoints after the learning-rate drop -> model_averaged.pt
log_every: 5
preview_every: 100
init_checkpoint: runs/recipe/6_pose_noise/model.pt
out_dir: runs/recipe/7_finetune_320
feature_bn_momentum: 0.01
bn_recalibration_samples: 0
