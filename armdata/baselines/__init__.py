"""Classic, non-learned or tabular baselines for `armdata eval NAME` (registered in `armdata.eval.baselines`).

- `pid`: joint-space PID (`simple-pid`) tracking IK targets along straight Cartesian segments through each task's
  waypoints (`armdata.baselines.pid.PIDController`).
- `fuzzy`: a Mamdani fuzzy controller (`scikit-fuzzy`): distance to the waypoint and the arm's clearance from the
  nearest obstacle -> a Cartesian step along the IK direction and a repulsion away from that obstacle
  (`armdata.baselines.fuzzy.FuzzyController`).
- `qlearning`: tabular Q-learning (`armdata.baselines.qlearning`).

The classic controllers read only the raw sensor vector the policies get (noise, spikes and dropped readings
included) plus the robot's own kinematic model built from the public `EnvConfig` (`armdata.baselines.common`),
never the episode's simulator state. Anything tuned or trained is so on seeds below 1,000,000
(the pid and fuzzy tuning: docs/experiments/baselines.md). This package imports nothing at import time: each module is loaded by its
registration.
"""
