# Stage 3: more matching pre-training from stage 2, on new scenes (seeds 600,000+), batch 2, a decaying learning
# rate. Why: on held-out frames the cost volume's winner-take-all depth was the bottleneck (δ<1.25 0.44 at 1/4
# resolution while the final depth reached 0.59). Only F-Net, fusion and attention learn; the GRU passes through.
#   riav-train --config config/train/3_matching_continue.yaml    # -> runs/recipe/3_matching_continue/model.pt
objective: matching
variant: full
height: 128
width: 160
num_views: 3
batch_size: 2
steps: 2000
lr: 4.0e-4
warmup_steps: 30
lr_milestones: [0.6, 0.85]
lr_factor: 0.4
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 600000
synthetic_frames: 120
color_augment: true
scale_augment: true
num_threads: 2
checkpoint_every: 200
log_every: 20
preview_every: 700
init_checkpoint: runs/recipe/2_whole_model/model.pt
out_dir: runs/recipe/3_matching_continue
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 300     # exact BatchNorm statistics before the final checkpoint
