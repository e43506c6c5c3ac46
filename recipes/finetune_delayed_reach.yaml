# Online deep Q-learning from the pretrained DelayedReach folder (paper 3.3): Q on the frozen Transformer-XL's per-step
# features, initialised to the folder's own commands, the expert's demonstrations kept in replay (DQfD margin).
#   armdata finetune recipes/finetune_delayed_reach.yaml [--env_steps=N] [--output=DIR] [--resume=true] [--field=value ..]
# Fields: policies/dqn/train.py (FinetuneConfig); docs/finetune.md says what each does.
# budget: 10,000 env steps with --workers=1 took 3 min 15 s to 5 min 40 s here (3 evaluations of 20 episodes
# included; pretrained/finetuned/delayed_reach is such a run, pretrained/README.md has its command); the 100,000
# below, about an hour by that rate, has not been run (docs/experiments/finetune.md)
policy: pretrained/delayed_reach
task: delayed_reach
output: out/finetune_delayed_reach
env_steps: 100000
env_overrides: [--task.delay_s=30]  # the env is the folder's training env (its first dataset's: no delay) with
                                    # these changes; the paper's first Table 4 cell
gamma: 0.998             # passes the discount check at 30, 60 and 90 s; 0.998^900 = 0.17 keeps the reach
                         # visible at the cue (0.99^900 = 1e-4 would not)
n_step: 10
batch_size: 256
lr: 0.0001
updates_per_step: 0.25     # learner updates per online env step
learning_starts: 1000      # online transitions before the first update
demo_episodes: 2        # expert episodes per lane (2 workers x 2 lanes); only successful ones are kept
demo_ratio: 0.25           # share of each batch from the demonstrations
margin: 0.8                # DQfD's large margin on the demonstrated command
value_warmup: 500          # updates in which only the state value learns (the commands stay the pretrained ones)
explore: nudge             # one-bin moves around the greedy command, never uniform commands from this start
eps_start: 0.05
eps_end: 0.01
workers: 2
lanes: 2
round_steps: 32
eval_every: 10000
eval_episodes: 50
q:
  deviate: 2.0             # a joint leaves the pretrained command only for a bin whose Q is higher by > 2
