# Stage 9: the pose net alone, supervised by the true poses, from the packaged weights at the node's size.
# Why: with 1 degree + 2 cm of error on each given pose the packaged weights' depth error more than doubles,
# while with the true poses it is fine: the residual pose net (paper 3.6) is there to correct exactly that, but
# it learnt with millimetre noise. Here every given pose (synthetic rooms with the camera realism options, and
# RedKitchen frames 0-799 as a quarter of the samples, depth registered, frames 800-999 held out) errs by
# 0.7 degrees and 1.5 cm, and the pose net learns to map pass 1's warped source back onto the true relative
# pose (losses.pose_loss). The depth net is not trained at all (BatchNorm statistics included), so with exact
# poses the depth changes only through the pose net's correction. Needs the data:
#   scripts/fetch_real_data.sh                                   # -> data/real/redkitchen
#   riav-train --config config/train/9_pose_net.yaml             # resumable: run it again to continue
# Score model.pt / model_averaged.pt with benchmarks/pose_noise_table.py, the synthetic benchmark and the
# held-out tail (docs/training.md) before replacing the packaged weights.
objective: pose
min_depth: 0.4
max_depth: 10.0
max_minutes: 60
variant: full
height: 256
width: 320
num_views: 3
batch_size: 1
iters: 4
steps: 1200
lr: 2.0e-4
warmup_steps: 20
lr_milestones: [0.7]
lr_factor: 0.3
weight_decay: 5.0e-5
grad_clip: 1.0
data: synthetic
synthetic_seed_offset: 960000      # scenes no other stage used, below the benchmark's 10**6
synthetic_frames: 120
realism: {read_noise_std: 0.01, shot_noise: 0.02, motion_blur_shutter: 0.3, exposure_std: 0.08,
          white_balance_std: 0.03, vignetting: 0.25, jpeg_quality: 85}
real_data: rgbd_folder:data/real/redkitchen@0:800
real_share: 0.25
registration: config/real/redkitchen_registration.json
pose_noise_rotation_deg: 0.7
pose_noise_translation_m: 0.015
gt_pose_input_prob: 0.0            # always pass 1's depth, as at test time
color_augment: true
scale_augment: true
num_threads: 2
checkpoint_every: 50
average_start: 0.7
log_every: 10
preview_every: 200
init_checkpoint: riav_core/weights/riav_default.pt
out_dir: runs/recipe/9_pose_net
