"""Names shared by the simulator, the dataset writer, the cleaning stage and the policies.

On-disk feature keys live here and nowhere else (LeRobot keeps `OBS_STATE` etc. in one module the same way).
"""

# --- task names (recipes, commands) and their Gymnasium ids --------------------------------------------------
TASKS = ("grasp", "path_planning", "dynamic_obstacles", "delayed_reach")
GYM_IDS = {
    "grasp": "armdata/Grasp-v0",
    "path_planning": "armdata/PathPlanning-v0",
    "dynamic_obstacles": "armdata/DynamicObstacles-v0",
    "delayed_reach": "armdata/DelayedReach-v0",
}

# --- LeRobot dataset feature keys (the layout of format DATASET_FORMAT; docs/datasets.md) ---------------------
# LeRobot's conventions: a stock policy reads every `observation.*` key and predicts `action`, so those hold only
# what it can normalise (finite floats); everything else lives under other prefixes.
OBS_STATE = "observation.state"  # float32 (D_robot,): the robot's own channels, cleaned + min-max normalised
OBS_ENV_STATE = "observation.environment_state"  # float32 (D_task,): the task's channels (object, goal, ...), likewise
OBS_SENSORS = "observation.sensors"  # live only: the raw sensor vector an env hands a policy's preprocessor
OBS_EPISODE_STEP = "observation.episode_step"  # live only (lerobot-eval): the step within the episode, 0 at a reset
RAW_SENSORS = "sensors.raw"  # float32 (D_raw,): raw sensor channels on disk (NaN = dropped reading)
OBS_IMAGES = "observation.images"  # prefix: observation.images.<camera>, video
SIM_QPOS = "sim.qpos"  # float64 (nq,): full simulator joint positions, for exact replay
SIM_QVEL = "sim.qvel"  # float64 (nv,)
SIM_MOCAP_POS = "sim.mocap_pos"  # float64 (nmocap*3,): obstacle / marker positions
ACTION = "action"  # float32 (n_joints + 1,): the joint targets (rad) the command reaches, then the gripper (0/1)
COMMAND_BINS = "command.bins"  # int64 (n_joints + 1,): the paper's discrete command, bin per joint, gripper last
JOINT_TARGET = "command.joint_target"  # float32 (n_joints + 1,): servo targets after the executed command
REWARD = "next.reward"  # float32 (1,)
REWARD_TERMS = "next.reward_terms"  # float32 (len(REWARD_TERM_NAMES),)
DONE = "next.done"  # bool (1,)
SUCCESS = "next.success"  # bool (1,)

# The robot's own sensor channels, by group (the part of a channel name before its first "."): they go to
# OBS_STATE, every other channel (the task's) to OBS_ENV_STATE. The envs list them first, so the two joined are
# the cleaned state vector in channel order (what a Transformer-XL policy reads).
ROBOT_CHANNEL_GROUPS = ("tcp_pos", "tcp_linvel", "tcp_angvel", "tcp_acc", "joint_pos", "joint_vel", "gripper",
                        "joint_cmd")

# Reward terms of paper section 3.3.3, in this order in REWARD_TERMS and in info["reward_terms"].
REWARD_TERM_NAMES = ("success", "progress", "failure", "collision", "time_penalty")

# Our own metadata file beside LeRobot's meta/info.json: recipe, provenance, cleaning stats, command bins.
ARMDATA_META = "meta/armdata.json"
DATASET_FORMAT = "armdata/2"  # its "format"; armdata/1 (before the LeRobot layout) is rewritten by `armdata migrate`

N_JOINTS = 6
