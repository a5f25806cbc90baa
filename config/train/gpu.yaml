# The GPU continuation: from the packaged weights at 256x320, batch 8, 8 GRU iterations, bf16, with weight
# averaging after the first lr drop. scripts/train_on_device.sh runs it (about 10 minutes on one GPU) and writes
# model.pt and model_averaged.pt to $OUT; score both on the validation scenes (benchmarks/error_sources.py).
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
pose_noise_rotation_deg: 0.05      # as stage 6: 1 cm per frame on ~10 cm baselines taught a per-frame scale error
pose_noise_translation_m: 0.001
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
