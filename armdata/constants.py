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

# --- LeRobot dataset feature keys -------------------------------------------------------------------------------
OBS_STATE = "observation.state"  # float32 (D_state,): cleaned + min-max normalised sensor vector
OBS_SENSORS = "observation.sensors"  # float32 (D_raw,): raw sensor channels (NaN = dropped reading)
OBS_IMAGES = "observation.images"  # prefix: observation.images.<camera>, video
SIM_QPOS = "sim.qpos"  # float64 (nq,): full simulator joint positions, for exact replay
SIM_QVEL = "sim.qvel"  # float64 (nv,)
SIM_MOCAP_POS = "sim.mocap_pos"  # float64 (nmocap*3,): obstacle / marker positions
ACTION = "action"  # int64 (n_joints + 1,): discrete command bin per joint, then gripper 0=open 1=close
JOINT_TARGET = "command.joint_target"  # float32 (n_joints + 1,): continuous joint targets (rad), gripper (0/1)
REWARD = "next.reward"  # float32 (1,)
REWARD_TERMS = "next.reward_terms"  # float32 (len(REWARD_TERM_NAMES),)
DONE = "next.done"  # bool (1,)
SUCCESS = "next.success"  # bool (1,)

# Reward terms of paper section 3.3.3, in this order in REWARD_TERMS and in info["reward_terms"].
REWARD_TERM_NAMES = ("success", "progress", "failure", "collision", "time_penalty")

# Our own metadata file beside LeRobot's meta/info.json: recipe, provenance, cleaning stats, command bins.
ARMDATA_META = "meta/armdata.json"

N_JOINTS = 6
