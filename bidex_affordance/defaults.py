"""Defaults of the affordance package that commands, nodes and the executor share, in a
module that imports nothing (reading them must not load torch or the model)."""

#: the shipped checkpoints, relative to the checkout (``bidex.paths.repo_path`` finds them
#: from any working directory): the sequential model (``ours``), the joint ablation
#: (``ours-joint``) and the DDPM+Opt prior (``ddpm``)
AFFORDANCE_CHECKPOINT = "models/affordance.pt"
JOINT_CHECKPOINT = "models/affordance_joint.pt"
DDPM_CHECKPOINT = "models/ddpm.pt"
#: the grasp prior of the keypoint methods' grasp-ready start (``bidex train --model prior``)
GRASP_PRIOR = "models/grasp_prior.npz"

#: softmax temperature of keypoint sampling (``select_keypoint(mode="sample")``) wherever a
#: caller does not give one: the offline evaluation, the trials, the graph's nodes
DEFAULT_TEMPERATURE = 0.05
#: keypoint selection of refinement starts (offline evaluation, the trials and the graph):
#: softmax sampling, so the candidates start from different pairs
DEFAULT_SELECTION = "sample"
