# Stage 1 of the recipe of the packaged weights: matching pre-training of F-Net, fusion and attention
# (riav_core/train/matching.py: two-hot cross-entropy on the cost volume), the stand-in for the
# ImageNet-initialised MnasNet the authors start from. About 0.5 s per step on a 2-core CPU.
#   riav-train --config config/train/1_matching.yaml    # -> runs/recipe/1_matching/model.pt
objective: matching
variant: full
height: 128
width: 160
num_views: 3
batch_size: 1
steps: 2400
lr: 5.0e-4
warmup_steps: 50
lr_milestones: [0.7, 0.9]
lr_factor: 0.5
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 500000
synthetic_frames: 120
color_augment: true
scale_augment: true
num_threads: 2
checkpoint_every: 200
log_every: 20
preview_every: 400
out_dir: runs/recipe/1_matching
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 300     # exact BatchNorm statistics before the final checkpoint
