# Cross-entropy pretraining of the Transformer-XL policy (paper 3.2.3) on scripted DelayedReach (paper 4.4): remember a cue over a 30-90 s delay.
#   armdata pretrain recipes/pretrain_delayed_reach.yaml [--dataset=PATH ...] [--epochs=N] [--output=DIR] [--policy.d_model=..]
# Fields: policies/txl/train.py (PretrainConfig) and policies/txl/configuration_txl.py (TXLConfig).
# Longest episode: 1 s cue + 90 s delay + 8 s reach at 10 Hz = 990 steps. The receptive field is
# n_layers x mem_len + 1 = 4 x 256 + 1 = 1025 steps, so the cue is still within reach at the go signal.
# Several delays train one policy: --dataset=datasets/delayed_reach_30 --dataset=datasets/delayed_reach_90
dataset: [datasets/delayed_reach]        # built by: armdata build recipes/delayed_reach.yaml
output: out/policy_delayed_reach
epochs: 60                    # Figure 3 / Table 1 span 15; closed-loop precision needs the later, smaller lr
lanes: 16                     # episodes in parallel (the batch)
segment_len: 32               # steps per segment; the memory carries mem_len steps across segments
val_fraction: 0.1             # validation episodes (split by episode)
seed: 0
lr: 0.001                     # Adam
lr_schedule: plateau          # halve after lr_patience epochs without validation improvement (Table 1)
lr_patience: 5
lr_factor: 0.5
grad_clip: 1.0
policy:
  d_model: 128
  n_layers: 4
  n_heads: 4
  d_head: 32
  d_inner: 512
  mem_len: 256
  dropout: 0.1
  dropatt: 0.0
  gating: residual            # or gru (GTrXL, gate_bias 2)
  cameras: []                 # dataset cameras whose frames the policy sees, e.g. [front] (datasets built with
                              # --camera.enabled=true); each passes a small CNN into image_dim features
  image_dim: 32
