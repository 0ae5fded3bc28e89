# One hand of a bimanual grasp.
string side                                # "right" or "left"
geometry_msgs/PoseStamped wrist_pose       # wrist pose, frame in header.frame_id
string[] joint_names                       # finger joint names (same order as joint_positions)
float64[] joint_positions                  # rad
