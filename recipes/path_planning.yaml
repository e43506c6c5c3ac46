# PathPlanning: reach a goal around static obstacles (paper 4.2). -> datasets/path_planning/
# Every field can be overridden on the command line, e.g. --episodes=4 --root=out/path_planning --camera.enabled=true.
name: path_planning
episodes: 100
seed: 0
# DART (Laskey et al. 2017): on this share of joint-steps the executed command is one bin off, the label stays the
# expert's answer, so the data shows how to recover
expert_noise: 0.1
env:
  task:
    type: path_planning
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
  exempt: [joint_cmd, gripper.cmd, goal_pos, obstacle, start_pos]  # exact controller and task information: not outliers
  # left out of observation.state (kept raw in observation.sensors): the TCP's own channels, the measured joint
  # angles and velocities and the gripper opening show the lag behind the joint targets, i.e. the last command, which a
  # policy then copies (docs/experiments/path_planning.md, change 8)
  drop: [tcp_, joint_pos, joint_vel, gripper.opening]
camera:
  enabled: false
  names: [front]
  width: 96
  height: 96
workers: 0  # all cores
