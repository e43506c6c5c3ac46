# Cross-entropy pretraining of the Transformer-XL policy (paper 3.2.3) on scripted DynamicObstacles: reach the goal while 2-3 obstacles move.
# pretrained/dynamic_obstacles: 1500 line-scene episodes (recipes/dynamic_obstacles.yaml), 12 epochs in 6 min 37 s on
# one thread of this machine (29-36 s per epoch, max RSS 1.5 GB).
#   armdata pretrain recipes/pretrain_dynamic_obstacles.yaml [--dataset=PATH ...] [--epochs=N] [--output=DIR] [--policy.d_model=..]
# Fields: policies/txl/train.py (PretrainConfig) and policies/txl/configuration_txl.py (TXLConfig).
# pretrained/README.md has the exact commands of the shipped folder; docs/experiments/memory.md the runs with and
# without memory.
dataset: [datasets/dynamic_obstacles]        # built by: armdata build recipes/dynamic_obstacles.yaml
output: out/policy_dynamic_obstacles
epochs: 12
lanes: 16                     # episodes in parallel (the batch)
segment_len: 32               # steps per segment; the memory carries mem_len steps across segments
val_fraction: 0.1             # validation episodes (split by episode)
seed: 0
lr: 0.001                     # Adam
lr_warmup: 200                # optimizer steps of linear warm-up at the start of the run
lr_schedule: step             # halve every lr_patience epochs
lr_patience: 4
lr_factor: 0.5
grad_clip: 1.0
chunk_weight: 1.0             # the later commands' loss weight (policy.chunk > 1), against 1 for the current one
policy:
  d_model: 128
  n_layers: 4
  n_heads: 4
  d_head: 32
  d_inner: 512
  # memoryless: each step attends to itself only. With mem_len: 256 (the whole 150-step episode) the validation loss
  # is lower and the closed loop worse (docs/experiments/memory.md)
  mem_len: 0
  dropout: 0.1
  dropatt: 0.0
  gating: gru                 # GTrXL: LayerNorm on each sublayer's input and gated residuals
  chunk: 8                    # each step also predicts the next 7 commands (ACT); acting on their temporal ensemble
  chunk_ensemble: true
  decode: expected            # each joint's bin nearest its expected change plus the last rounding's residual
  cameras: []                 # dataset cameras whose frames the policy sees, e.g. [front] (datasets built with
                              # --camera.enabled=true); each passes a small CNN into image_dim features
  image_dim: 32
  set_inputs: [obstacle]      # the obstacle slots (position and velocity) pooled by one shared encoder (DeepSets)
  set_dim: 64
  kinematics: true            # D-H points of the joint targets, each obstacle's clearance to each link
  kin_goal: goal_pos          # the goal's offset from the TCP and its Jacobian-transpose step
  # acting: the collision shield against the obstacles where they are and where their velocities take them over the
  # next 0.2 s, taking a command only if the arm can still get away from them over the 4 control steps after it
  # (the task's obstacles are spheres of 0.06 m; docs/policy.md#shield)
  shield: true
  shield_radius: 0.06
  shield_lookahead: 0.2
  shield_escape: 4
  shield_unstick: true        # a command back to a recent target (or with the TCP within shield_fresh of one) is
  shield_fresh: 0.01          # replaced too: a memoryless policy blocked once would ask for it again
