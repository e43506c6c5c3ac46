"""Transformer-XL policy (LeRobot layout): configuration, modeling, processor.

Importing this package registers policy type "txl" with LeRobot (`PreTrainedConfig.register_subclass`) and its
processor steps (`ProcessorStepRegistry`). LeRobot's command-line tools find it with
`--policy.discover_packages_path=policies.txl`; in Python, `import policies.txl` before `make_policy`.
"""

from policies.txl.configuration_txl import TXLConfig
from policies.txl.modeling_txl import TXLPolicy
from policies.txl.processor_txl import make_txl_pre_post_processors

__all__ = ["TXLConfig", "TXLPolicy", "make_txl_pre_post_processors"]
