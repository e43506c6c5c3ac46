# Cross-entropy pretraining of the Transformer-XL policy (paper 3.2.3) on scripted DelayedReach (paper 4.4): remember a cue over a 30-90 s delay.
#   armdata pretrain recipes/pretrain_delayed_reach.yaml [--dataset=PATH ...] [--epochs=N] [--output=DIR] [--policy.d_model=..]
# Fields: policies/txl/train.py (PretrainConfig) and policies/txl/configuration_txl.py (TXLConfig).
# One policy for every delay: it trains on DelayedReach at 30, 60 and 90 s delays (recipes/paper.yaml builds them;
# every delay it is evaluated at is in its data: the attention that retrieves the cue has seen it at that distance) and
# at no delay at all, for reach practice (the reach is 4-12 % of a delayed episode's steps, 45 % of an undelayed one):
#   armdata build recipes/delayed_reach.yaml --episodes=1000 --env.task.delay_s=0 --root=datasets/delayed_reach_0
# pretrained/README.md has the exact commands of the shipped folder and its training time here.
# Longest episode: 1 s cue + 90 s delay + 8 s reach at 10 Hz = 990 steps. mem_len 1024 > 990, so one attention hop
# of the first layer reaches the cue's own step from the go signal of the longest episode (the receptive field,
# n_layers x mem_len + 1 = 4097 steps, is not what matters: with stop-gradient memory, information relayed through
# several layers' memories is not trained end to end; docs/experiments/memory.md).
dataset: [datasets/delayed_reach_0, datasets/paper/delayed_reach_30, datasets/paper/delayed_reach_60,
          datasets/paper/delayed_reach_90]
output: out/policy_delayed_reach
epochs: 6                     # 1 h 55 min on one thread here, beside other jobs (10-38 min per epoch; pretrained/delayed_reach)
lanes: 16                     # episodes in parallel (the batch)
segment_len: 32               # steps per segment; the memory carries mem_len steps across segments
val_fraction: 0.1             # validation episodes (split by episode)
seed: 0
lr: 0.0005                    # Adam
lr_warmup: 500                # optimizer steps of linear warm-up at the start of the run
lr_schedule: step             # halve every lr_patience epochs
lr_patience: 2
lr_factor: 0.5
grad_clip: 1.0
policy:
  d_model: 128
  n_layers: 4
  n_heads: 4
  d_head: 32
  d_inner: 512
  mem_len: 1024               # > the longest episode (990 steps): the cue stays in every layer's memory
  dropout: 0.1
  dropatt: 0.0
  gating: gru                 # GTrXL: LayerNorm on each sublayer's input and gated residuals (stable on long memories)
  cameras: []                 # dataset cameras whose frames the policy sees, e.g. [front] (datasets built with
                              # --camera.enabled=true); each passes a small CNN into image_dim features
  image_dim: 32
  # acting: each joint's bin nearest its expected change plus the last rounding's residual (error diffusion);
  # argmax under-moves where the probability is spread over neighbouring bins
  decode: expected
