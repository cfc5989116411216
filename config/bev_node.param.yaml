# bev_node parameters (oebevseg_ros/bev_node.py declares each with its type, range and
# description; `ros2 param describe /bev_node <name>` shows them). Read-only ones are fixed at
# start-up; the others can be changed with `ros2 param set`.
/**:
  ros__parameters:
    checkpoint: models/demo_cl.pt            # required: written by `oebevseg train`
    rig_calibration: ""                      # required: <bag>.rig.yaml from `oebevseg convert`
    device: cpu                              # cpu, cuda, cuda:N (never a silent fallback)
    image_transport: compressed              # compressed (CompressedImage) or raw (Image)
    camera_topic: /{camera}/image_rect_compressed
    camera_info_topic: /{camera}/camera_info
    lidar_topic: /LIDAR_TOP                  # camera + LiDAR models
    radar_topic: /{radar}                    # camera + radar models: one per rig radar
    odom_topic: /odom                        # "" for none: static mountings
    reference: auto                          # LiDAR topic if there is one, else CAM_FRONT
    slop_ms: 60.0                            # [0, 1000], settable
    max_delay_ms: 0.0                        # [0, 5000]
    camera_offsets_ms: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # CAMERA_ORDER, [-1000, 1000] ms
    queue_size: 10                           # [1, 1000]
    stale_timeout_s: 1.0                     # [0.05, 3600], settable
    degraded_mode: false                     # settable: mask stale cameras out and go on
    grid_topic: /bev/vehicle_grid
    heatmap_topic: /bev/center_heatmap
    publish_heatmap: true                    # settable
    frame_id: base_link
    threshold: 0.0                           # [0, 1], settable: cells below it publish 0
    bf16: false
    torch_threads: 0                         # [0, 256]; 0: cores // model processes
    model_process: true                      # the model in a child process (its own GIL)
    model_workers: 0                         # [0, 16]; 0: 2 on a CPU of 2+ cores, 1 on a GPU
