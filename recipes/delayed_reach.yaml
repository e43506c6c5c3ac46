# DelayedReach: remember a cued target through a delay, then reach it (paper 4.4). -> datasets/delayed_reach/
# Every field can be overridden on the command line, e.g. --episodes=4 --root=out/delayed_reach --camera.enabled=true.
name: delayed_reach
episodes: 100
seed: 0
env:
  task:
    type: delayed_reach
    delay_s: 30  # the paper uses 30, 60 and 90 s (recipes/paper.yaml builds all three)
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
  # keep, not clip: the arm rests at home ~90 % of an episode, so Q1..Q3 spans only the resting noise and
  # formulas 3-4 would flag (and clip) the whole reach. Spikes are still bounded by the mu +- 3 sigma clip.
  outliers: keep
  iqr_k: 1.5
  sigma_k: 3.0
  exempt: [joint_cmd, gripper.cmd, target, cue, go]  # exact controller and task information: not outliers
camera:
  enabled: false
  names: [front]
  width: 96
  height: 96
workers: 0  # all cores
