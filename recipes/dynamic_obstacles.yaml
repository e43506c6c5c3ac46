# DynamicObstacles: reach a goal while avoiding moving obstacles (paper 4.3). -> datasets/dynamic_obstacles/
# Every field can be overridden on the command line, e.g. --episodes=4 --root=out/dynamic_obstacles --camera.enabled=true.
name: dynamic_obstacles
episodes: 100
seed: 0
# DART (Laskey et al. 2017): on this share of joint-steps the executed command is one bin off, the label stays the
# expert's answer, so the data shows how to recover
expert_noise: 0.1
# only the scenes the expert solves with a direct joint-space line, waited and advanced along by its space-time
# planner; its other plans are seeded random searches around the obstacles' whole sweeps, which no observation shows
# (docs/experiments/memory.md). About 40 % of scenes: 1500 episodes take about 3800 attempts
plans: [line]
max_attempts: 0  # 0: 3 x episodes + 10; give more for large builds (e.g. --max_attempts=9000 for 1500 episodes)
env:
  task:
    type: dynamic_obstacles
  sim:
    control_hz: 10  # = the dataset's fps
  actions:
    bins: 11
  sensors:  # simulated sensor imperfections, for the cleaning stage to remove (paper 3.1.1)
    noise_std: 0.01
    dropout_prob: 0.02
    dropout_burst: 3
    spike_prob: 0.002
cleaning:
  interpolate: true
  max_missing_ratio: 0.3
  outliers: clip
  iqr_k: 1.5
  sigma_k: 3.0
  exempt: [joint_cmd, gripper.cmd, goal_pos, obstacle]  # exact controller and task information: not outliers
  # left out of observation.state (kept raw in observation.sensors): the channels that show the lag behind the joint
  # targets, i.e. the last command, which a policy then copies (docs/experiments/path_planning.md, change 8)
  drop: [tcp_, joint_pos, joint_vel, gripper.opening]
camera:
  enabled: false
  names: [front]
  width: 96
  height: 96
workers: 0  # all cores
