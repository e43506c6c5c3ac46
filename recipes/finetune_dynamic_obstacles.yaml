# Online deep Q-learning from the pretrained DynamicObstacles folder (paper 3.3): Q on the frozen Transformer-XL's per-step
# features, initialised to the folder's own commands, the expert's demonstrations kept in replay (DQfD margin).
#   armdata finetune recipes/finetune_dynamic_obstacles.yaml [--env_steps=N] [--output=DIR] [--resume=true] [--field=value ..]
# Fields: policies/dqn/train.py (FinetuneConfig); docs/finetune.md says what each does.
# budget: 50,000 env steps in 22 min 23 s here, the shield checking every command (docs/experiments/finetune.md)
policy: pretrained/dynamic_obstacles
task: dynamic_obstacles
shield: true             # act through the pretrained folder's collision shield (its shield_* fields), as that folder acts
output: out/finetune_dynamic_obstacles
env_steps: 50000
gamma: 0.98              # 0.99 fails the discount check (penalised past 10 s)
n_step: 10
batch_size: 256
lr: 0.0001
updates_per_step: 0.25     # learner updates per online env step
learning_starts: 1000      # online transitions before the first update
demo_episodes: 4          # expert episodes per lane (2 workers x 2 lanes); only successful ones are kept
demo_ratio: 0.25           # share of each batch from the demonstrations
margin: 0.8                # DQfD's large margin on the demonstrated command
value_warmup: 500          # updates in which only the state value learns (the commands stay the pretrained ones)
explore: nudge             # one-bin moves around the greedy command, never uniform commands from this start
eps_start: 0.05
eps_end: 0.01
workers: 2
lanes: 2
round_steps: 32
eval_every: 5000
eval_episodes: 50
q:
  deviate: 2.0             # a joint leaves the pretrained command only for a bin whose Q is higher by > 2
