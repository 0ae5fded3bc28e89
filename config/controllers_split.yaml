# The trajectory controllers of a dual-arm rig with two ShadowHands: one ros2_control
# joint_trajectory_controller per arm and per hand, each on its own topic, the arms' joints
# under the rig's own names (bidex_common/controllers.py explains every key).
#
#   bidex launch --controllers config/controllers_split.yaml
#
# The executor then sends each waypoint as four timed trajectory_msgs/JointTrajectory
# messages, one per controller; /joint_states may use the rig's names. In simulation the sim
# node follows the same four topics, so the file is tested before it meets the rig.
controllers:
  right_arm_controller:
    topic: right_arm_controller/joint_trajectory
    joints: right_arm                  # the model's group (base to wrist)
    rig_joints: [ur_r_shoulder_pan_joint, ur_r_shoulder_lift_joint, ur_r_elbow_joint,
                 ur_r_wrist_1_joint, ur_r_wrist_2_joint, ur_r_wrist_3_joint]
  left_arm_controller:
    topic: left_arm_controller/joint_trajectory
    joints: left_arm
    rig_joints: [ur_l_shoulder_pan_joint, ur_l_shoulder_lift_joint, ur_l_elbow_joint,
                 ur_l_wrist_1_joint, ur_l_wrist_2_joint, ur_l_wrist_3_joint]
  right_hand_controller:
    topic: right_hand_controller/joint_trajectory
    joints: right_hand                 # the ShadowHand's names (rh_FFJ3, ...) as they are
  left_hand_controller:
    topic: left_hand_controller/joint_trajectory
    joints: left_hand
