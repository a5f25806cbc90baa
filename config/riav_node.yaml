# riav-depth-node parameters: the defaults of riav_ros/pipeline/params.py::NodeParams (test_params.py checks they agree).
#   riav-depth-node --ros-args --params-file config/riav_node.yaml [-p name:=value ...]   (later -p wins)
# The wildcard key applies to the node whatever its name or namespace (-r __ns:=/robot, -r __node:=...).
# Floating-point parameters must be written with a decimal point (ROS refuses an integer for a double).
/**:
  ros__parameters:
    # model (read-only after start-up)
    checkpoint: ""                # empty = the project's default weights
    device: cpu                   # cpu, cuda, cuda:N, mps
    torch_threads: 0              # torch CPU threads; 0 = torch's default
    backend: torch                # torch, onnxruntime (exported to ONNX on first use, cached)
    onnx_providers: "TensorrtExecutionProvider,CUDAExecutionProvider,CPUExecutionProvider"
    precision: fp32               # fp32, or bf16/fp16 where the device runs them natively (torch backend), or int8 (onnxruntime, cpu)
    inference_width: 320          # pixels, multiple of 32
    inference_height: 256
    # inference (changeable at runtime; applied to the next prediction)
    gru_iters: 12                 # 1..64; 12 = riav_core.model.config.DEFAULT_ITERS, the model's own default
    min_depth: 0.0                # metres; 0 = the checkpoint's trained range (official ScanNet: 0.25-20; packaged: 0.4-10)
    max_depth: 0.0
    depth_range_mode: fixed       # fixed | auto (planes follow the previous prediction within min..max)
    pose_alignment: false         # runtime; true: align each given pose to the first depth pass (SLAM-level pose error)
    pose_correction: false        # runtime; true: re-estimate measurement-frame rotation and direction from image features
    # keyframes (DeepVideoMVS rules)
    keyframe_buffer_size: 30      # read-only
    keyframe_pose_distance: 0.1
    optimal_t_score: 0.15         # metres
    optimal_R_score: 0.0
    tracking_lost_timeout: 1.0    # seconds without a usable pose -> keyframe buffer restarts; 0 = off
    n_measurement_frames: 2
    # synchronisation
    max_pose_gap: 0.1             # seconds between the two poses bracketing an image
    max_time_jump: 5.0            # seconds; larger forward jumps (and any backwards jump) reset the buffers
    pose_buffer_size: 400         # read-only
    pose_msg_type: PoseStamped    # read-only: PoseStamped or Odometry
    camera_from_pose_frame: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]   # x y z qx qy qz qw of the optical frame in the pose frame
    pose_source: topic            # read-only: topic (the pose topic) or tf (/tf + /tf_static)
    world_frame: map              # read-only; pose_source tf: the fixed frame of the poses
    camera_frame: ""              # read-only; pose_source tf: frame looked up, "" = the image's header.frame_id
    tf_buffer_duration: 10.0      # read-only; pose_source tf: seconds of transforms kept
    # input streams (read-only unless marked)
    cameras: []                   # e.g. [front, left]: one stream each (front/image, ... -> front/depth/image), one model
    image_transport: raw          # raw (Image on image) or compressed (CompressedImage on image/compressed)
    input_rectified: false        # true for image_rect streams: intrinsics from P, never undistort
    max_image_pixels: 0           # runtime; larger images are dropped (image_too_large); 0 = 4x camera_info's, 33 MP before any
    # QoS (read-only)
    input_reliability: best_effort   # best_effort (matches every camera driver) or reliable
    input_queue_depth: 5
    output_queue_depth: 2
    # outputs (runtime)
    output_resolution: model      # model or camera
    publish_depth: true
    publish_points: true
    publish_confidence: true      # only full-variant models have a confidence head
    points_stride: 1
    points_min_depth: 0.0
    points_max_depth: 10.0
    depth_encoding: 32FC1         # 32FC1 (metres, NaN invalid) or 16UC1 (millimetres, 0 invalid)
    min_confidence: 0.0           # 0 = off; pixels below it are invalid (full-variant models only)
    # diagnostics
    diagnostics_period: 1.0       # read-only, seconds
    stale_input_timeout: 2.0
    # online adaptation (docs/adaptation.md); read-only unless marked
    adapt: false                  # runtime; true: learn from the keyframes, predict with weights that validate no worse
    adapt_threads: 0              # CPU threads of the learner thread, 0 = the process's count
    adapt_validate_every: 25      # learner steps between validations (and possible swaps)
    adapt_holdout_every: 5        # every 5th keyframe prediction is held out for validation
    adapt_holdout_count: 8
    adapt_buffer_count: 48        # training keyframe predictions kept
    adapt_buffer_bytes: 134217728 # 128 MiB of image data, training and held-out together
    adapt_iters: 4                # GRU iterations of a learner step
    adapt_lr: 0.0001
    adapt_steps_per_keyframe: 1   # riav-replay --adapt only: synchronous steps after each keyframe
    adapt_seed: 0
    adapt_checkpoint: ""          # where the adopted weights are saved; "" = nowhere
    adapt_resume: true            # start from adapt_checkpoint when adaptation starts
