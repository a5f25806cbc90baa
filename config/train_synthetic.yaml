# Default-weights recipe: the full variant on procedural synthetic sequences, sized for a 2-core CPU.
# The authors' regime (ScanNet, 256x256, batch 32, 8 iterations, ~100k steps on 4 GPUs) is in
# ARCHITECTURE_FACTS.md §7; on a GPU raise height/width/batch_size/iters/steps accordingly.
variant: full
height: 128
width: 160
num_views: 3
batch_size: 1
iters: 4
steps: 3000
lr: 3.0e-4
warmup_steps: 100
lr_milestones: [0.6, 0.85]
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
num_threads: 2
checkpoint_every: 100
log_every: 10
preview_every: 250
out_dir: runs/default_weights
