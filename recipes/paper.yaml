# The datasets of the paper's experiments (section 4): all four tasks, DelayedReach at 30, 60 and 90 s.
#   armdata build recipes/paper.yaml                 -> datasets/paper/<member name>/
#   armdata build recipes/paper.yaml --episodes=10   (arguments other than --root/--suite go to every member)
suite: paper
members:
  - {recipe: grasp.yaml}
  - {recipe: path_planning.yaml}
  - {recipe: dynamic_obstacles.yaml}
  - {recipe: delayed_reach.yaml, name: delayed_reach_30, args: ["--env.task.delay_s=30"]}
  - {recipe: delayed_reach.yaml, name: delayed_reach_60, args: ["--env.task.delay_s=60"]}
  - {recipe: delayed_reach.yaml, name: delayed_reach_90, args: ["--env.task.delay_s=90"]}
