"""The fine-tuned Q-policy: Transformer-XL features -> factorised Q-values (paper 3.3, formulas 18-21).

Read top to bottom:
  DQNPolicy     LeRobot interface (reset / select_action, hub-style loading): the trunk and the prior
                (`prior.PretrainedPrior`) make each step's features, `QNetwork` its Q-values, the command is their
                per-branch argmax (`greedy`), through the collision shield with policy.shield (`shielded`)
  QNetwork      features (+ prior) -> Q (B, C): an optional state encoder (the memoryless MLP baseline), then
  QHead         action branching with a shared state value (BDQ, Tavakoli et al. 2018), LayerNorm in the body
                (RLPD, Ball et al. 2023), the pretrained prior scaled by a learnt tau, and a correction whose last
                layer starts at zero
  branches      the per-branch (B, A, K_max) view of a (B, C) row, shared by the losses

Shapes: B rows, D state width, F feature width (d_model, or D for the MLP), C = sum(action_nvec) Q-values in the
layout of the command heads (policies/txl/heads.py), A = len(action_nvec) branches, K_max = max(action_nvec).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from armdata.constants import OBS_STATE
from policies.dqn.configuration_dqn import DQNConfig
from policies.dqn.prior import PretrainedPrior
from policies.txl.acting import CollisionShield, no_grad
from policies.txl.heads import argmax_commands
from policies.txl.network import TransformerXL


class DQNPolicy(PreTrainedPolicy):
    """Greedy per-branch argmax of `QNetwork` on the trunk's per-step features.

    `select_action` steps the Transformer-XL trunk with its cached memory (O(mem_len) per decision) and the
    pretrained acting pipeline beside it (`PretrainedPrior`), then the Q-head; with policy.shield the greedy command
    passes `CollisionShield` (policies/txl/acting.py), which ranks what it may send instead as the pretrained
    folder's shield does. Call `reset()` at every episode start. `armdata finetune` trains `q` alone on a pretrained
    trunk; a trunk grown from scratch (no prior) learns with it (policies/dqn/sequences.py)."""

    config_class = DQNConfig
    name = "txl_dqn"

    def __init__(self, config: DQNConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        if not isinstance(config, DQNConfig):
            raise TypeError(f"DQNPolicy needs a DQNConfig (policy type 'txl_dqn'), got {type(config).__name__}")
        super().__init__(config)
        config.validate_features()
        self.model = TransformerXL(config) if config.q_trunk == "txl" else None
        if self.model is not None:
            self.model.requires_grad_(False)
        self.q = QNetwork(config)
        self.prior = PretrainedPrior(self.model, config.q_prior) if self.model is not None else None
        self.shield = CollisionShield(self.model) if self.model is not None else None
        self.agreement = [0, 0]  # joint commands equal to the pretrained one, joint commands (with a prior)
        self.keep_q, self.last_q = False, None  # keep_q: select_action keeps its Q-values in last_q

    # --- LeRobot interface -------------------------------------------------------------------------------------
    def get_optim_params(self):
        return self.q.parameters()

    def reset(self) -> None:
        if self.prior is not None:
            self.prior.reset()
        if self.shield is not None:
            self.shield.reset()

    def reset_lanes(self, lanes: Tensor) -> None:
        """Lanes (B,) bool start a new episode at the next step while the others go on (the prior's own lanes are
        reset by its owner)."""
        if self.shield is not None:
            self.shield.reset_lanes(lanes)

    @no_grad
    def features(self, states: Tensor) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """One step: states (B, D) -> (features (B, F), prior (B, C) or None, pretrained command (B, A) or None).
        Advances the trunk's memory: call once per step, then `commit` the command sent."""
        if states.dim() != 2:
            raise ValueError(f"select_action takes one observation per lane, {OBS_STATE} of shape (B, D); got "
                             f"{tuple(states.shape)}")
        if self.prior is None:
            return states, None, None
        return self.prior(states, self.config)

    def commit(self, sent: Tensor) -> None:
        """The command sent this step (B, A) (the expected decoder's residual depends on it)."""
        if self.prior is not None:
            self.prior.carry(sent)

    @no_grad
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """batch[OBS_STATE] (B, D) -> command bins (B, A) int64: per branch, the argmax of Q, or the pretrained
        command unless the argmax beats it by more than policy.q_deviate (`greedy`); with policy.shield, through
        the collision shield (`shielded`)."""
        states = batch[OBS_STATE]
        x, prior, pretrained = self.features(states)
        q = self.q(x, prior)
        if self.keep_q:  # a recording keeps the Q-values (B, C) it acted on
            self.last_q = q
        scores = None if self.prior is None else self.prior.scores  # the pretrained network's, this step
        action = self.shielded(states, q, self.act(q, pretrained), scores)
        if pretrained is not None:
            self.agreement[0] += int((action[:, :-1] == pretrained[:, :-1]).sum())
            self.agreement[1] += action[:, :-1].numel()
        self.commit(action)
        return action

    def shielded(self, states: Tensor, q: Tensor, command: Tensor, scores: Tensor | None = None) -> Tensor:
        """States (B, D), their Q-values (B, C) and the command about to be sent (B, A) -> the command sent: with
        policy.shield, `command` unless it brings the arm too close to an obstacle (or, with shield_unstick, back
        to a recent target), else the shield's pick of the commands that keep the margin, ranked by `scores`
        (B, C): the pretrained network's own (`PretrainedPrior.scores`), so that the grown Q-policy acts as the
        shielded pretrained folder at step 0; None (no prior): by Q, the sum over branches of Q_d. Call once per
        step (the shield keeps each lane's recent joint targets)."""
        if not self.config.shield:
            return command
        return self.shield(states, q if scores is None else scores, self.config, command)

    def act(self, q: Tensor, pretrained: Tensor | None) -> Tensor:
        """Q (B, C) and the pretrained command (B, A) (None without a prior) -> the greedy command (B, A)."""
        return greedy(q, pretrained, self.config.action_nvec, self.config.q_deviate if self.config.q_prior else 0.0)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.select_action(batch)[:, None]

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        raise NotImplementedError("a Q-policy is trained online by `armdata finetune` (policies/dqn/train.py), "
                                  "not on a dataset by lerobot-train")

    # --- hub-style folders ---------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: DQNConfig | None = None,
                        strict: bool = True, **kwargs) -> DQNPolicy:
        """Load a fine-tuned folder (or Hub repo id), checking its config and weights first
        (`policies.dqn.folder.PolicyFolderError` names what is wrong)."""
        from policies.dqn.folder import check_weights, load_config

        path = Path(pretrained_name_or_path)
        if path.is_dir():
            if config is None:
                config = load_config(path)
            check_weights(path, cls(config))
        policy = super().from_pretrained(pretrained_name_or_path, config=config, strict=strict, **kwargs)
        policy.rebuild_prior()
        return policy

    def rebuild_prior(self) -> None:
        """After the trunk's weights change (loading): the prior copies the command head when it is built."""
        if self.model is not None:
            self.prior = PretrainedPrior(self.model, self.config.q_prior)


class QNetwork(nn.Module):
    """features (B, F) (+ prior (B, C)) -> Q (B, C). The memoryless baseline (q_trunk=mlp) encodes the state first;
    with the Transformer-XL trunk the features are its output and the encoder is the identity."""

    def __init__(self, config: DQNConfig):
        super().__init__()
        self.nvec = list(config.action_nvec)
        if config.q_trunk == "mlp":
            layers, width = [], config.state_dim
            for _ in range(config.mlp_layers):
                layers += [nn.Linear(width, config.mlp_hidden), nn.LayerNorm(config.mlp_hidden), nn.ReLU()]
                width = config.mlp_hidden
            self.encoder = nn.Sequential(*layers)
        else:
            self.encoder, width = nn.Identity(), config.d_model
        self.head = QHead(width, self.nvec, config.q_hidden, config.q_branch_hidden, config.q_tau, config.q_prior)

    def forward(self, x: Tensor, prior: Tensor | None = None) -> Tensor:
        return self.head(self.encoder(x), prior)

    def value_parameters(self) -> list[nn.Parameter]:
        """What learns while the advantages stay at their start (`FinetuneConfig.value_warmup`)."""
        return [*self.encoder.parameters(), *self.head.value_parameters()]


class QHead(nn.Module):
    """Action branching with a shared state value:

        z = ReLU(LayerNorm(W1 LayerNorm(x)))                       (B, H) shared body
        V = w_v z                                                  (B, 1)
        c_d = W2_d ReLU(W1_d z)                                    (B, K_d) per branch; W2_d starts at zero
        Q_d(a) = V + tau_d (prior_d(a) - mean prior_d) + (c_d(a) - mean c_d)

    so at initialisation every branch's argmax is the prior's (and with no prior all bins are equal)."""

    def __init__(self, in_dim: int, nvec: list[int], hidden: int, branch_hidden: int, tau: float, prior: bool):
        super().__init__()
        self.nvec, self.use_prior = list(nvec), prior
        A, K = len(nvec), max(nvec)
        self.body = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU())
        self.value = nn.Linear(hidden, 1)
        self.branch_in = nn.Linear(hidden, A * branch_hidden)  # all branches' hidden layers in one matmul
        self.branch_out = nn.Parameter(torch.zeros(A, branch_hidden, K))  # (A, h, K_max): zero, so c = 0 at start
        self.branch_bias = nn.Parameter(torch.zeros(A, K))
        self.log_tau = nn.Parameter(torch.full((A,), math.log(tau))) if prior else None
        self.register_buffer("mask", branch_mask(nvec), persistent=False)  # (A, K_max) real bins
        self.register_buffer("cols", branch_columns(nvec), persistent=False)  # (C,) flat index into A * K_max

    def forward(self, x: Tensor, prior: Tensor | None = None) -> Tensor:
        B, A = x.size(0), len(self.nvec)
        z = self.body(x)  # (B, H)
        v = self.value(z)  # (B, 1)
        hb = torch.relu(self.branch_in(z)).view(B, A, -1)  # (B, A, h)
        c = torch.einsum("bah,ahk->bak", hb, self.branch_out) + self.branch_bias  # (B, A, K_max)
        adv = centred(c, self.mask)
        if self.use_prior:
            if prior is None:
                raise ValueError("this Q-head adds the pretrained prior: pass prior (B, C)")
            p = branches(prior, self.nvec, fill=0.0)  # (B, A, K_max)
            adv = adv + self.log_tau.exp()[:, None] * centred(p, self.mask)
        q = v[:, :, None] + adv  # (B, A, K_max)
        return q.flatten(1)[:, self.cols]  # (B, C) in the heads' layout

    def value_parameters(self) -> list[nn.Parameter]:
        return [*self.body.parameters(), *self.value.parameters()]

    @property
    def tau(self) -> Tensor | None:
        return None if self.log_tau is None else self.log_tau.detach().exp()


def greedy(q: Tensor, pretrained: Tensor | None, nvec: list[int], deviate: float) -> Tensor:
    """Per branch: the bin of highest Q_d, unless a pretrained command (B, A) is given and that bin's Q_d is not
    higher than the pretrained bin's by more than `deviate`; then the pretrained bin. Q (B, C) -> (B, A) int64."""
    best = argmax_commands(q, nvec)
    if pretrained is None:
        return best
    qb = branches(q, nvec)
    gain = qb.gather(-1, best[..., None]).squeeze(-1) - qb.gather(-1, pretrained[..., None]).squeeze(-1)  # (B, A)
    return torch.where(gain > deviate, best, pretrained)


# --- the per-branch view ----------------------------------------------------------------------------------------
def branch_mask(nvec: list[int]) -> Tensor:
    """(A, K_max) bool: True where branch d has bin a."""
    K = max(nvec)
    return torch.arange(K)[None, :] < torch.tensor(nvec)[:, None]


def branch_columns(nvec: list[int]) -> Tensor:
    """(C,) int64: for each column of the heads' (B, C) layout, its index in the flattened (A, K_max) view."""
    K = max(nvec)
    return torch.cat([d * K + torch.arange(k) for d, k in enumerate(nvec)])


def branches(x: Tensor, nvec: list[int], fill: float = float("-inf")) -> Tensor:
    """(B, C) in the heads' layout -> (B, A, K_max), bins a branch lacks set to `fill`."""
    B, K = x.size(0), max(nvec)
    out = x.new_full((B, len(nvec) * K), fill)
    out[:, _columns(tuple(nvec), x.device)] = x
    return out.view(B, len(nvec), K)


@functools.lru_cache(maxsize=8)
def _columns(nvec: tuple[int, ...], device) -> Tensor:
    with torch.inference_mode(False):  # (a cached tensor made in inference mode could not enter autograd later)
        return branch_columns(list(nvec)).to(device)


def centred(x: Tensor, mask: Tensor) -> Tensor:
    """(B, A, K_max) minus each branch's mean over its real bins (the dueling identifiability term); padding -> 0."""
    m = mask.to(x.dtype)
    mean = (x * m).sum(-1, keepdim=True) / m.sum(-1, keepdim=True)
    return (x - mean) * m
