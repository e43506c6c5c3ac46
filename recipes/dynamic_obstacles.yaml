# DynamicObstacles: reach a goal while avoiding moving obstacles (paper 4.3). -> datasets/dynamic_obstacles/
# Every field can be overridden on the command line, e.g. --episodes=4 --root=out/dynamic_obstacles --camera.enabled=true.
name: dynamic_obstacles
episodes: 100
seed: 0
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
camera:
  enabled: false
  names: [front]
  width: 96
  height: 96
workers: 0  # all cores
