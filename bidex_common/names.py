"""Every topic, service and action name of the grasp graph, in one place.

The names are relative: a node resolves them in its namespace (``--ros-args -r
__ns:=/rig`` or ``bidex launch --namespace /rig`` puts the whole graph under ``/rig``), and
each can be remapped (``--ros-args -r object/cloud:=/my_rig/segmented_cloud``). In the root
namespace they resolve to the names the docs use (``/joint_states``, ``/bidex/grasp``, ...).
The sim's services are private (``~/spawn_object``: ``/sim/spawn_object`` for the node
``sim``); its clients name them by the node, ``sim/spawn_object``.
"""

from __future__ import annotations

# topics
JOINT_STATES = "joint_states"
COLOR_IMAGE = "camera/color/image_raw"
DEPTH_IMAGE = "camera/depth/image_raw"
CAMERA_INFO = "camera/color/camera_info"
CAMERA_EXTRINSIC = "camera/extrinsic"
OBJECT_POSE_GT = "object/pose_gt"
OBJECT_CLOUD = "object/cloud"
PERCEPTION_STATUS = "perception/status"
ARM_HAND_COMMAND = "arm_hand/command"
FIRST_HEATMAP = "affordance/first_heatmap"
SECOND_HEATMAP = "affordance/second_heatmap"
KEYPOINTS = "affordance/keypoints"
MARKERS = "bidex/markers"
REFINE_CANCEL = "refine/cancel"
# services
SPAWN_OBJECT = "sim/spawn_object"
RESET = "sim/reset"
PREDICT_AFFORDANCE = "affordance/predict"
REFINE_GRASPS = "refine/grasps"
FILTER_REACHABLE = "ik_filter/filter"
GRASP = "bidex/grasp"
# actions
GRASP_ACTION = "bidex/grasp_action"
EXECUTE_GRASP = "executor/execute_grasp"


def resolved(name: str, namespace: str = "/") -> str:
    """``name`` as a node in ``namespace`` resolves it (no remapping): ``"/rig/" + name``."""
    if name.startswith("/"):
        return name
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{name}"
