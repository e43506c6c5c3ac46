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
change_weight: 1.0             # > 1 weights the steps where a command changes (against the copycat shortcut)
clearance_weight: 1.0          # > 1 weights the steps within clearance_near m of an obstacle: 310 -> 286 / 400, off
clearance_near: 0.06
ema_decay: 0.0                 # > 0 (e.g. 0.999): validate and save a moving average of the weights: 597 -> 593 / 800, off
start_weight: 1.0              # > 1 weights each episode's first start_steps steps: 604 -> 596 / 800 at 5 (8 steps), off
start_steps: 8
chunk_weight: 1.0              # the later commands' loss weight (policy.chunk > 1), against 1 for the current one
avoid_weight: 0.0              # > 0: unlikelihood of the single-joint bins that would collide: 604 -> 598 / 800, off
avoid_margin: 0.02
veto_weight: 0.0               # > 0: the shield's veto trained in, on veto_datasets' states too: 604 -> 577 (1), 588 (10) / 800, off
veto_margin: 0.005
veto_datasets: []
mirror_augment: false          # true: each epoch a seeded half of the episodes plays mirrored (y -> -y): 698 -> 697 / 800, off
policy:
  d_model: 128
  n_layers: 4
  n_heads: 4
  d_head: 32
  d_inner: 512
  mem_len: 0                  # memoryless: with history in view the policy repeats its last command (copycat)
  dropout: 0.1                # 0.2: 597 -> 579 / 800 closed loop
  dropatt: 0.0
  gating: residual            # or gru (GTrXL, gate_bias 2)
  action_head: factorised     # or autoregressive: each joint also sees the bins chosen before it; 597 -> 482 / 800, off
  ar_dim: 64
  # > 1: a mixture of that many factorised chunk heads, one way round the obstacles per component. The shipped
  # folder grew 4 from a trained one-head folder (--init_policy, 6 epochs): 2137 -> 2181 / 2400 held-out seeds alone;
  # 1 here, as a mixture trained from scratch has not been measured
  mixture: 1
  # each step also predicts the next 7 commands (ACT); acting on their temporal ensemble (with argmax the newer
  # weighed exp(-0.5 age) more: alone 880 -> 896 / 1200, within noise; with the shield 1598 -> 1645 / 1800)
  chunk: 8
  chunk_ensemble: true
  chunk_decay: 0.0            # equal weights: with decode expected, 0 gave 320 and 0.5 315 / 400 (seed 1)
  # acting: each joint's bin nearest its expected change plus the last rounding's residual (error diffusion);
  # argmax keeps the likelier of two alternating bins and drifts off the path. Alone 896 -> 965 / 1200 on the
  # first 400 held-out seeds, 868 -> 933 on the next 400 (p ~ 1e-7)
  decode: expected
  # acting only: also score the scene's mirror image (y -> -y; joints 1, 4, 6 turned the other way) with the same
  # weights, and decode from the mean of both views' probabilities. One network alone 698 -> 725 / 800 (p ~ 1e-4)
  mirror: true
  cameras: []                 # dataset cameras whose frames the policy sees, e.g. [front] (datasets built with
                              # --camera.enabled=true); each passes a small CNN into image_dim features
  image_dim: 32
  set_inputs: [obstacle]      # obstacle slots pooled by one shared encoder (DeepSets): 38 -> 55 / 200 closed loop
  set_dim: 64
  kinematics: true            # D-H points of the joint targets, each obstacle's clearance to each link: 55 -> 93 / 200
  kin_goal: goal_pos          # the goal's offset from the TCP and its Jacobian-transpose step: 93 -> 145 / 200
  kin_goal_step: 0.0          # > 0 (e.g. 0.02 m): also the goal's damped-least-squares step; 597 -> 562 / 800, off
  kin_clearance_gradient: false  # each obstacle's clearance gradient in joint space: 145 -> 154 / 200, within noise
  kin_capsules: false           # each obstacle's clearance to each arm capsule (palm, pads...): 597 -> 560 / 800, off
  kin_frame: world              # or base: the scene seen from joint 1's heading; 597 -> 538 / 800, off
  # acting only: a greedy command that brings the arm's capsules within shield_margin m of an obstacle is replaced
  # by the most likely command that keeps it (top-k bins per joint, or one joint moved), not back to one of the
  # last shield_history joint targets; shield_unstick: a hold-still greedy command too. 597 -> 687 / 800.
  # shield_fresh: a command that leaves the TCP within that many m of a recent one counts as going back too
  # (a wrist turning about the TCP's axis gets nowhere): 1034 -> 1070 / 1200 over three training seeds
  shield: true
  shield_margin: 0.005
  shield_topk: 3
  shield_history: 30
  shield_unstick: true
  shield_fresh: 0.005
