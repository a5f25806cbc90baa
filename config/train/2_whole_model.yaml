# Stage 2 of the default-weights recipe, sized for a 2-core CPU: the whole full-variant model with the authors'
# objective, starting from stage 1 (config/train_matching.yaml: matching pre-training of F-Net, the stand-in for
# the ImageNet weights the authors start from), plus a small matching term that keeps the features sharp while
# the GRU learns to follow them. The authors' regime (ScanNet, 256x256, batch 32, 8 iterations, ~100k steps on
# 4 GPUs) is in ARCHITECTURE_FACTS.md §7; on a GPU see config/train_gpu.yaml.
#   riav-train --config config/train_matching.yaml      # stage 1 -> runs/matching/model.pt
#   riav-train --config config/train_synthetic.yaml     # stage 2 -> runs/default_weights/model.pt
variant: full
height: 128
width: 160
num_views: 3
batch_size: 1
iters: 4
steps: 1800
lr: 3.0e-4
warmup_steps: 50
lr_milestones: [0.7, 0.9]
lr_factor: 0.5
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 0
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
preview_every: 250
init_checkpoint: runs/matching/model.pt
out_dir: runs/default_weights
feature_bn_momentum: 0.01          # MnasNet keeps 0.0003, right only for ImageNet weights (riav_core/train/batchnorm.py)
bn_recalibration_samples: 300     # exact BatchNorm statistics before the final checkpoint
