"""The fine-tuned Q-policy (paper 3.3): the pretrained Transformer-XL's features -> factorised Q-values, trained
online by deep Q-learning (`armdata finetune`), in LeRobot's layout.

Importing this package registers policy type "txl_dqn" with LeRobot (`PreTrainedConfig.register_subclass`), so
`PreTrainedConfig.from_pretrained` and `make_policy` load a fine-tuned folder; `armdata eval FOLDER` runs it.

  configuration_dqn.py  DQNConfig (a TXLConfig plus the Q-head's fields)
  modeling_dqn.py       DQNPolicy, QNetwork, QHead (action branching, dueling, LayerNorm, the pretrained prior)
  prior.py              the pretrained acting pipeline, step by step: trunk features, prior, its command
  losses.py             double-DQN n-step targets, Huber TD loss, DQfD's large-margin loss
  replay.py             n-step transitions on frozen-trunk features; the demonstrations beside them
  sequences.py          init=scratch: whole episodes, sampled as sequences, for a trunk that learns with Q
  actors.py             simulator lanes in worker processes; exploration; n-step returns; training seeds
  train.py              `armdata finetune RECIPE`: the loop (FinetuneConfig)
  self_imitation.py     the self-imitation baseline (behaviour cloning on the policy's own successes)
  folder.py             fine-tuned folders: save / load;  controller.py  a folder as an armdata.eval controller
"""

from policies.dqn.configuration_dqn import DQNConfig
from policies.dqn.modeling_dqn import DQNPolicy

__all__ = ["DQNConfig", "DQNPolicy"]
