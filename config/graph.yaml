# Parameters of the ROS 2 graph started by `bidex launch` (bidex/launcher.py).
# Standard ROS 2 parameter-file format: every node gets `--ros-args --params-file <this>`,
# and reads its own section. Descriptions: the PARAMETERS tables in bidex_sim_bridge/node.py
# bidex_perception/node.py, bidex_affordance/node.py, bidex_refine/node.py,
# bidex_arm_ik/ik_filter_node.py and bidex_arm_ik/executor_node.py (also `ros2 param describe`
# where ros2cli exists).
# Relative paths are taken from the working directory, else from the repository root.

sim:
  ros__parameters:
    autostart: true               # configure + activate at start (lifecycle)
    object_id: "pot/003"          # library id (bidex objects) or mesh path; "" = empty table
    object_extent: 0.0            # metres, for mesh paths (0 = as stored)
    mesh_dirs: ""                 # ':'-separated directories a spawn request may name meshes
                                  # in; "" = none: only library ids (no request string is
                                  # ever opened as a path outside these)
    max_object_id_chars: 256
    seed: 0                       # depth noise / extrinsic error draw
    physics_rate_hz: 100.0        # physics timer
    realtime_factor: 1.0          # >1 faster than real time, 0 = as fast as possible
    camera_rate_hz: 2.0           # RGB-D render + publish (each render ~0.1-0.2 s of a core
                                  # on this 2-core machine: 5 Hz starved the refine node)
    joint_state_rate_hz: 50.0
    pose_rate_hz: 10.0            # /object/pose_gt
    depth_noise_std_m: 0.0        # e.g. 0.001 for a RealSense-like camera
    extrinsic_error_deg: 0.0      # error of the *reported* extrinsic (/camera/extrinsic)
    extrinsic_error_m: 0.0
    interpolate_commands: true    # ramp /arm_hand/command over time_from_start
    base_frame: "base"
    camera_frame: "camera"
    controllers_file: ""          # a rig's controllers YAML (config/controllers_split.yaml;
                                  # bidex launch --controllers sets it for sim, perception,
                                  # executor); "" = every joint on arm_hand/command
    status_period_s: 60.0         # log sim vs wall time and render cost (0 = off)

perception:
  ros__parameters:
    autostart: true               # configure + activate at start (lifecycle)
    extrinsic_source: "file"      # "file" (calibrated YAML) or "topic" (/camera/extrinsic)
    extrinsic_file: "config/camera_extrinsic.yaml"
    n_points: 8192
    use_self_filter: true         # drop arm/hand points using /joint_states
    joint_state_max_age_s: 1.0
    table_height: 0.0
    normal_radius: 0.02
    seed: 0
    track_lifted_m: 0.3           # no cluster on the table: keep the one this close to the
                                  # last cloud's centroid (a lifted object; a whole 15 cm lift
                                  # can fall between two clouds); 0 = off
    track_max_age_s: 5.0
    sync_slop_s: 0.01             # colour/depth stamps closer than this form a pair
    max_rate_hz: 1.0              # clouds per second at most (0 = every new RGB-D pair); the
                                  # executor takes one cloud per grasp request
    base_frame: "base"
    controllers_file: ""          # as the sim's (bidex launch --controllers)
    log_throttle_s: 5.0
    status_period_s: 60.0         # log clouds published and their cost (0 = off)

affordance:
  ros__parameters:
    autostart: true               # configure + activate at start (lifecycle)
    checkpoint: "models/affordance.pt"  # bidex train; missing -> every request fails with why
    base_frame: "base"
    min_points: 128
    max_points: 65536
    normal_radius: 0.02
    torch_threads: 1
    max_pairs: 64                 # keypoint pairs per request at most
    status_period_s: 60.0

refine:
  ros__parameters:
    autostart: true               # configure + activate at start (lifecycle)
    method: "ours"                # when a request names none
    steps: 600                    # when a request gives <= 0
    n_candidates: 32
    max_steps: 20000
    max_candidates: 256
    max_grasps: 0                 # 0 = return every ranked candidate
    table_height: 0.0
    w_table: 125.0                # table penetration term (0 = no table)
    grid_resolution: 128
    grid_pad: 0.05
    surfel_radius: 0.0            # 0 = the cloud's median point spacing
    normal_radius: 0.02
    hand_assignment: "nearest_arm"
    max_keypoint_distance: 0.05
    min_points: 128
    base_frame: "base"
    request_timeout_s: 120.0
    torch_threads: 1
    grasp_prior: "models/grasp_prior.npz"   # the keypoint methods' grasp-ready start
    reach_field: "models/reach_field.pt"    # ours-reach: the arms' reachability field
    status_period_s: 60.0

ik_filter:
  ros__parameters:
    autostart: true               # configure + activate at start (lifecycle)
    pregrasp_offset: 0.10         # m along the palm's +y (away from the object)
    lift_height: 0.15
    pos_tol: 0.001
    rot_tol: 0.0174533            # 1 deg
    max_restarts: 20
    seed: 0
    max_joint_jump: 1.5707963
    arm_arm_margin: 0.02
    table_margin: 0.01
    hand_table_margin: 0.0
    interp_steps: 3
    base_frame: "base"
    max_grasps: 256
    max_reachable: 0              # 0 = check every candidate
    status_period_s: 60.0

executor:
  ros__parameters:
    autostart: true               # configure + activate at start (lifecycle)
    default_method: "ours"
    # timeouts of the steps of a grasp request [s]
    spawn_timeout_s: 60.0
    settle_after_spawn_s: 0.5
    cloud_timeout_s: 30.0
    cloud_max_age_s: 2.0
    min_points: 128
    affordance_timeout_s: 30.0
    affordance_selection: "sample"  # softmax sampling: every candidate its own keypoint pair
    affordance_temperature: 0.05
    affordance_pairs: 16          # pairs when a request gives n_candidates <= 0
    affordance_max_pairs: 64      # at most this many (the affordance node's max_pairs)
    refine_timeout_s: 130.0       # > the refine node's request_timeout_s: its reason comes back
    ik_timeout_s: 30.0
    plan_timeout_s: 30.0
    execute_timeout_s: 120.0      # also bounds goals sent straight to the action
    max_hold_s: 30.0              # an execution goal's hold_s at most this
    max_lift_height_m: 0.4        # an execution goal's lift_height_m at most this
    # a grasp request is refused at once (naming the field) beyond these
    max_steps: 20000              # = refine's max_steps
    max_candidates: 256           # = refine's max_candidates
    max_object_id_chars: 256
    cancel_wait_s: 15.0
    service_wait_s: 5.0
    server_gone_s: 3.0
    joint_state_timeout_s: 5.0
    arrive_tol_rad: 0.02
    arrive_slack_s: 3.0
    arrive_stall_s: 0.5
    executor_threads: 3            # more threads only cost CPU when idle (measured)
    base_frame: "base"
    controllers_file: ""          # as the sim's (bidex launch --controllers)
    object_tracking: "auto"        # execution checks see the object in: "pose_gt" (the sim's
                                   # truth), "cloud" (/object/cloud: a real rig), "auto"
                                   # (pose_gt while it is published)
    cloud_track_wait_s: 3.0
    # execution (bidex_arm_ik.execution.ExecutionConfig)
    pregrasp_s: 2.5
    approach_s: 1.5
    close_s: 1.0
    lift_s: 2.0
    hold_s: 2.0
    settle_s: 0.3
    lift_height_m: 0.15
    lift_waypoints: 6
    via_height_m: 0.12
    cartesian_transfer: true
    line_step_m: 0.04
    line_step_rad: 0.25
    max_step_jump_rad: 0.6
    max_joint_speed_rad_s: 2.5
    open_rad: 0.3
    squeeze_rad: 0.15
    palm_squeeze_m: 0.015
    success_lift_m: 0.10
    max_slip_m: 0.03
    max_push_m: 0.03
    max_arm_error_rad: 0.08
    max_approach_error_rad: 0.2
    arm_object_margin_m: 0.0
    finger_table_margin_m: 0.0
