# Stage 2e: fine-tune the packaged stage-2d weights at the node's default inference resolution, 320x256.
# Why: measured with the stage-2d weights on validation scenes (benchmarks/error_sources.py --size 320x256), the
# cost volume's winner-take-all depth is far better at 320x256 than at 160x128 (delta 0.562 -> 0.662), but the
# final depth is not (0.798 -> 0.779): the GRU and the convex upsampling, trained at 160x128, do not pass the finer
# matching on. Everything else as stage 2d (millimetre pose noise, 0.4-10 m planes); scenes from seeds 700,000+,
# which no earlier stage used. A 320x256 step takes ~23 s on 2 CPU threads (5 s at 160x128), hence few steps and a
# lower learning rate than stage 2d.
#   riav-train --config config/train_synthetic_320.yaml    # -> runs/synthetic_320/model.pt
# Session 7: 200 steps, 77 min; the final checkpoint is the packaged stage-2e weights (MODEL_CARD.md).
# Session 8, stage 2f: the same recipe from the stage-2e weights on new scenes, 240 steps, 89 min:
#   riav-train --config config/train_synthetic_320.yaml -s init_checkpoint=stage2e.pt -s synthetic_seed_offset=800000 \
#       -s out_dir=runs/stage2f -s steps=240 -s max_minutes=95 -s 'lr_milestones=[0.6]'
# Its step-200 checkpoint was packaged in session 8. Session 9, stage 2g: from the stage-2f weights, 250 steps, 92 min:
#   riav-train --config config/train_synthetic_320.yaml -s init_checkpoint=stage2f.pt -s synthetic_seed_offset=900000 \
#       -s out_dir=runs/stage2g -s steps=250 -s max_minutes=92 -s 'lr_milestones=[0.6]'
# Session 10: the packaged weights became the weight average (SWA) of stage 2g's six checkpoints after the lr drop
# (steps 160-250), written with riav-average-checkpoints; this file now keeps that average as it trains
# (average_start: out_dir/model_averaged.pt beside model.pt). Stage 2h, from those weights, 180 steps, 60 min, half
# the sequences sampled the way the node picks frames; worse on validation, not packaged:
#   riav-train --config config/train_synthetic_320.yaml -s synthetic_seed_offset=950000 -s out_dir=runs/stage2h \
#       -s steps=180 -s max_minutes=68 -s 'lr_milestones=[0.6]' -s keyframe_sample_share=0.5 -s checkpoint_every=10
# Session 11, stage 2i: from the averaged weights at the low learning rate throughout, averaging every checkpoint:
#   riav-train --config config/train_synthetic_320.yaml -s synthetic_seed_offset=970000 -s out_dir=runs/stage2i \
#       -s steps=200 -s max_minutes=72 -s lr=4.0e-5 -s 'lr_milestones=[]' -s warmup_steps=5 -s average_start=0.0 \
#       -s checkpoint_every=10
# Worse on validation than its start, not packaged. Session 12, stage 2j: every sample chosen the way the node
# chooses frames (72 min cap, 192 steps); worse on validation, not packaged:
#   riav-train --config config/train_synthetic_320.yaml -s synthetic_seed_offset=980000 -s out_dir=runs/stage2j \
#       -s steps=200 -s max_minutes=72 -s 'lr_milestones=[0.6]' -s keyframe_sample_share=1.0 -s checkpoint_every=10
# Next: -s synthetic_seed_offset=990000 (200 steps use 26 sequences). Seeds must stay < 10**6 (build_dataset
# refuses more).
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
init_checkpoint: riav_core/weights/riav_default.pt
out_dir: runs/synthetic_320
feature_bn_momentum: 0.01
bn_recalibration_samples: 0
