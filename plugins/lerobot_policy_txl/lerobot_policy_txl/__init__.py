"""LeRobot plugin: armdata's Transformer-XL as policy type "txl".

LeRobot imports this package by its distribution name (`lerobot_policy_txl`) in every command that registers
third-party plugins (lerobot-train, lerobot-eval, lerobot-record, ...). Importing `policies.txl` registers
`TXLConfig` under "txl"; LeRobot then finds `policies.txl.modeling_txl.TXLPolicy` and
`policies.txl.processor_txl.make_txl_pre_post_processors` by its naming convention.
"""

from policies.txl import TXLConfig, TXLPolicy, make_txl_pre_post_processors

__all__ = ["TXLConfig", "TXLPolicy", "make_txl_pre_post_processors"]
