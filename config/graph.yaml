# Parameters of the ROS 2 graph started by `bidex launch` (bidex/launcher.py).
# Standard ROS 2 parameter-file format: every node gets `--ros-args --params-file <this>`,
# and reads its own section. Descriptions: the PARAMETERS tables in bidex_sim_bridge/node.py
# and bidex_perception/node.py (also `ros2 param describe` where ros2cli exists).
# Relative paths are taken from the working directory, else from the repository root.

sim:
  ros__parameters:
    object_id: "pot/003"          # library id (bidex objects) or mesh path; "" = empty table
    object_extent: 0.0            # metres, for mesh paths (0 = as stored)
    seed: 0                       # depth noise / extrinsic error draw
    physics_rate_hz: 100.0        # physics timer
    realtime_factor: 1.0          # >1 faster than real time, 0 = as fast as possible
    camera_rate_hz: 5.0           # RGB-D render + publish
    joint_state_rate_hz: 50.0
    pose_rate_hz: 10.0            # /object/pose_gt
    depth_noise_std_m: 0.0        # e.g. 0.001 for a RealSense-like camera
    extrinsic_error_deg: 0.0      # error of the *reported* extrinsic (/camera/extrinsic)
    extrinsic_error_m: 0.0
    interpolate_commands: true    # ramp /arm_hand/command over time_from_start
    base_frame: "base"
    camera_frame: "camera"
    status_period_s: 60.0         # log sim vs wall time and render cost (0 = off)

perception:
  ros__parameters:
    extrinsic_source: "file"      # "file" (calibrated YAML) or "topic" (/camera/extrinsic)
    extrinsic_file: "config/camera_extrinsic.yaml"
    n_points: 8192
    use_self_filter: true         # drop arm/hand points using /joint_states
    joint_state_max_age_s: 1.0
    table_height: 0.0
    normal_radius: 0.02
    seed: 0
    sync_slop_s: 0.01             # colour/depth stamps closer than this form a pair
    max_rate_hz: 0.0              # 0 = every new RGB-D pair
    base_frame: "base"
    log_throttle_s: 5.0
    status_period_s: 60.0         # log clouds published and their cost (0 = off)
