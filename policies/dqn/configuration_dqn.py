"""Configuration of the fine-tuned Q-policy (paper 3.3: Transformer-XL features -> Q-values, deep Q-learning).

`DQNConfig` is a `TXLConfig` (every field of the pretrained folder it was grown from: the trunk, its heads, how it
acted) plus the Q-head's fields, registered with LeRobot's policy registry as type "txl_dqn". It is the
`config.json` of a fine-tuned folder (`armdata finetune --output`), so `PreTrainedConfig.from_pretrained` and
`make_policy` load it as any LeRobot policy, and `armdata eval FOLDER` runs it.

What the Q-values are made of (policies/dqn/modeling_dqn.py): per action dimension d (6 joints of K bins, the
gripper of 2) and bin a, action branching with a shared state value (Tavakoli et al. 2018),

    Q_d(s, a) = V(s) + tau_d * (prior_d(s, a) - mean_a prior_d(s, .)) + (c_d(s, a) - mean_a c_d(s, .))

with `prior` the pretrained folder's own acting pipeline (its decoding, chunk ensembling and mirror view: what it
does alone) and `c` a correction whose last layer starts at zero, so the greedy action is the pretrained one at
step 0. With `shield`, the greedy command passes the pretrained folder's collision shield (its `shield_*` fields),
which ranks the commands it may send instead as the pretrained folder's shield does (by the pretrained network's
scores: `DQNPolicy.shielded`). `q_trunk` picks the features s is read from: "txl", the Transformer-XL trunk's
per-step output computed with the full memory; "mlp", a memoryless MLP on the current state (a baseline, no trunk
and no prior).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from armdata.errors import ConfigError, check, check_choice
from policies.txl.configuration_txl import ACTING_FIELDS, TXLConfig

Q_TRUNKS = ("txl", "mlp")
# what a fine-tuned folder may act with other values of (`armdata eval FOLDER --policy.shield=false`): the collision
# shield's fields. The pretrained acting fields (decoding, chunk ensembling, mirror view) make the prior Q reads.
Q_ACTING_FIELDS = tuple(f for f in ACTING_FIELDS if f.startswith("shield"))


@PreTrainedConfig.register_subclass("txl_dqn")
@dataclass
class DQNConfig(TXLConfig):
    # --- the Q-head (the fusion layer of paper 3.3.4) --------------------------------------------------------------
    # "txl": Q reads the Transformer-XL trunk's per-step features h (the input of its command head). "mlp": a
    # memoryless MLP on the current state (the baseline that shows what memory buys; the TXL fields are unused)
    q_trunk: str = "txl"
    # True: Q_d = V + tau_d * centred prior_d + correction, the prior being the pretrained acting pipeline's
    # per-bin preference (needs q_trunk=txl and the pretrained folder's weights); False: Q_d = V + correction
    # (from scratch: every bin starts equal)
    q_prior: bool = True
    q_hidden: int = 256  # width of the shared body (LayerNorm -> Linear -> LayerNorm -> ReLU)
    q_branch_hidden: int = 64  # width of each branch's correction layer
    q_tau: float = 1.0  # initial tau_d of the prior (learnt, kept > 0)
    # with the prior: a joint leaves the pretrained command only for a bin whose Q_d is higher by more than this
    # (in return units), when acting and when bootstrapping (IBRL's "the better of the pretrained and the Q
    # action, by Q", with a margin). One-bin differences are worth almost nothing in one step, so plain argmax
    # would let estimation noise reorder the pretrained preferences; 0 = plain argmax
    q_deviate: float = 2.0
    mlp_hidden: int = 256  # q_trunk=mlp: width of the state encoder
    mlp_layers: int = 2  # q_trunk=mlp: its layers

    def check_fields(self) -> None:
        super().check_fields()
        check_choice("policy.q_trunk", self.q_trunk, Q_TRUNKS)
        check(isinstance(self.q_prior, bool), "policy.q_prior", self.q_prior, "true or false")
        for name in ("q_hidden", "q_branch_hidden", "mlp_hidden", "mlp_layers"):
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= 1, f"policy.{name}", v, "an integer >= 1")
        check(isinstance(self.q_tau, int | float) and not isinstance(self.q_tau, bool) and self.q_tau > 0,
              "policy.q_tau", self.q_tau, "a number > 0")
        check(isinstance(self.q_deviate, int | float) and not isinstance(self.q_deviate, bool) and self.q_deviate >= 0,
              "policy.q_deviate", self.q_deviate, "a number >= 0 (0: plain argmax)")

    def check_rules(self) -> None:
        super().check_rules()
        problems = []
        if self.q_prior and self.q_trunk != "txl":
            problems.append(f"policy.q_prior=true needs policy.q_trunk='txl' (the prior is the pretrained "
                            f"Transformer-XL's acting pipeline), got q_trunk={self.q_trunk!r}")
        if self.shield and self.q_trunk != "txl":
            problems.append("policy.shield=true needs policy.q_trunk='txl' (the shield reads the state through the "
                            f"Transformer-XL's arm kinematics and obstacle set), got q_trunk={self.q_trunk!r}")
        if self.ensemble != 1:
            problems.append(f"policy.ensemble={self.ensemble} is invalid for a Q-policy: allowed 1 (fine-tune one "
                            "network)")
        if problems:
            raise ConfigError("the Q-policy config is invalid: " + "; ".join(problems))

    @property
    def feature_dim(self) -> int:
        """Width of what one step stores in replay and Q reads: the trunk's d_model, or the state width (mlp)."""
        return self.d_model if self.q_trunk == "txl" else self.state_dim
