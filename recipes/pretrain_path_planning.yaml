# Cross-entropy pretraining of the Transformer-XL policy (paper 3.2.3) on scripted PathPlanning: TCP from start to goal through static obstacles.
#   armdata pretrain recipes/pretrain_path_planning.yaml [--dataset=PATH ...] [--epochs=N] [--output=DIR] [--policy.d_model=..]
# Fields: policies/txl/train.py (PretrainConfig) and policies/txl/configuration_txl.py (TXLConfig).
dataset: [datasets/path_planning]        # built by: armdata build recipes/path_planning.yaml
output: out/policy_path_planning
epochs: 60                    # Figure 3 / Table 1 span 15; closed-loop precision needs the later, smaller lr
lanes: 16                     # episodes in parallel (the batch)
segment_len: 32               # steps per segment; the memory carries mem_len steps across segments
val_fraction: 0.1             # validation episodes (split by episode)
dataset_repeat: []            # per dataset, times its training episodes play per epoch ([] = once each)
seed: 0
lr: 0.001                     # Adam
lr_schedule: plateau          # halve after lr_patience epochs without validation improvement (Table 1)
lr_patience: 5
lr_factor: 0.5
grad_clip: 1.0
chunk_weight: 1.0              # the later commands' loss weight (policy.chunk > 1), against 1 for the current one
policy:
  d_model: 128
  n_layers: 4
  n_heads: 4
  d_head: 32
  d_inner: 512
  mem_len: 0                  # memoryless: each step attends to itself only, so no history shows the last command
  dropout: 0.1
  dropatt: 0.0
  gating: residual            # or gru (GTrXL, gate_bias 2)
  # > 1: a mixture of that many factorised chunk heads with per-step weights, acting on the likeliest component;
  # grown from a one-head folder with --init_policy (how pretrained/path_planning was made: pretrained/README.md)
  mixture: 1
  # each step also predicts the next 7 commands (ACT); acting on the temporal ensemble of the predictions for it
  chunk: 8
  chunk_ensemble: true
  chunk_decay: 0.0            # the votes' weight exp(-chunk_decay x age): 0 = equal weights
  # acting: each joint's bin nearest its expected change plus the last rounding's residual (error diffusion);
  # argmax would keep the likelier of two alternating bins every step
  decode: expected
  # acting only: also score the scene's mirror image (y -> -y; joints 1, 4, 6 turned the other way) with the same
  # weights, and decode from the mean of both views' probabilities
  mirror: true
  cameras: []                 # dataset cameras whose frames the policy sees, e.g. [front] (datasets built with
                              # --camera.enabled=true); each passes a small CNN into image_dim features
  image_dim: 32
  set_inputs: [obstacle]      # obstacle slots pooled by one shared encoder (DeepSets)
  set_dim: 64
  kinematics: true            # D-H points of the joint targets, each obstacle's clearance to each link
  kin_goal: goal_pos          # the goal's offset from the TCP and its Jacobian-transpose step
  # acting only: a greedy command that brings the arm's capsules within shield_margin m of an obstacle is replaced
  # by the most likely command that keeps it (top-k bins per joint, or one joint moved), not back to one of the
  # last shield_history joint targets; shield_unstick: a greedy command that goes back is replaced too;
  # shield_fresh: a command that leaves the TCP within that many m of a recent one counts as going back
  shield: true
  shield_margin: 0.005
  shield_topk: 3
  shield_history: 30
  shield_unstick: true
  shield_fresh: 0.005
