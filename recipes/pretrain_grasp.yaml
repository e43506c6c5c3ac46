# Cross-entropy pretraining of the Transformer-XL policy (paper 3.2.3) on scripted Grasp: pick the randomly placed cube and lift it 10 cm.
#   armdata pretrain recipes/pretrain_grasp.yaml [--dataset=PATH ...] [--epochs=N] [--output=DIR] [--policy.d_model=..]
# Fields: policies/txl/train.py (PretrainConfig) and policies/txl/configuration_txl.py (TXLConfig).
dataset: [datasets/grasp]        # built by: armdata build recipes/grasp.yaml
output: out/policy_grasp
epochs: 70                    # Figure 3 / Table 1 span 15; closed-loop precision needs the later, smaller lr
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
  decode: expected            # acting: the bins nearest the expected changes (error diffusion)
  cameras: []                 # dataset cameras whose frames the policy sees, e.g. [front] (datasets built with
                              # --camera.enabled=true); each passes a small CNN into image_dim features
  image_dim: 32
