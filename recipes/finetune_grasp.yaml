# Online deep Q-learning from the pretrained Grasp folder (paper 3.3): Q on the frozen Transformer-XL's per-step
# features, initialised to the folder's own commands, the expert's demonstrations kept in replay (DQfD margin).
#   armdata finetune recipes/finetune_grasp.yaml [--env_steps=N] [--output=DIR] [--resume=true] [--field=value ..]
# Fields: policies/dqn/train.py (FinetuneConfig); docs/finetune.md says what each does.
# budget: 6,000 env steps took 126 s of wall time here (2 actors x 2 lanes; docs/experiments/finetune.md); the
# default 20,000 has not been run yet
policy: pretrained/grasp
task: grasp
output: out/finetune_grasp
env_steps: 20000
gamma: 0.98              # 0.99 fails policies/dqn/discount.py: the slowest success (penalised past 9 s)
                         # would be worth less than failing at once; 0.98^64 = 0.27 at a typical success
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
eval_every: 2000
eval_episodes: 50
q:
  deviate: 2.0             # a joint leaves the pretrained command only for a bin whose Q is higher by > 2
