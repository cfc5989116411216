# bev_node parameters, one per row of oebevseg_ros/params.py (written by
# `python -m oebevseg_ros.params yaml`). `ros2 param describe /bev_node <name>`
# shows each one's type, range and description; the settable ones can be changed
# with `ros2 param set`.
/**:
  ros__parameters:
    checkpoint: package://oebevseg_ros/models/demo_cl.pt # required
    backend: auto
    extrinsics_source: tf
    rig_calibration: ""
    ego_motion_source: tf
    world_frame: map
    device: cpu
    cameras: [CAM_FRONT_LEFT, CAM_FRONT, CAM_FRONT_RIGHT, CAM_BACK_LEFT, CAM_BACK, CAM_BACK_RIGHT]
    radars: [RADAR_FRONT, RADAR_FRONT_LEFT, RADAR_FRONT_RIGHT, RADAR_BACK_LEFT, RADAR_BACK_RIGHT]
    image_transport: compressed
    reference: auto
    slop_ms: 60.0                           # [0, 1000], settable
    max_delay_ms: 0.0                       # [0, 5000]
    camera_offsets_ms: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0] # [-1000, 1000]
    queue_size: 10                          # [1, 1000]
    max_cloud_points: 2000000               # [1, 1e+09]
    stale_timeout_s: 1.0                    # [0.05, 3600], settable
    output_timeout_s: 10.0                  # [0.5, 3600], settable
    model_timeout_s: 0.0                    # [0, 3600]
    degraded_mode: false                    # settable
    publish_heatmap: true                   # settable
    peak_kernel: 5                          # [1, 99]
    peak_threshold: 0.2                     # [0, 0.99]
    frame_id: base_link
    threshold: 0.0                          # [0, 1], settable
    bf16: false
    torch_threads: 0                        # [0, 256]
    model_process: true
    model_workers: 0                        # [0, 16]
