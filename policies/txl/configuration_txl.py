"""Configuration of the Transformer-XL policy (paper 3.2; Dai et al. 2019; optional GTrXL gating, Parisotto et al.).

One dataclass, registered with LeRobot's policy registry as type "txl": it is the `config.json` of a saved policy
folder, the `policy:` block of a pretraining recipe (recipes/pretrain_<task>.yaml) and `--policy.<field>=value` on
the command line. Like LeRobot's ACTConfig its fields are flat (so `--policy.chunk=8` stays one flag), grouped
below as network, heads, inputs, acting, and the fields `armdata pretrain` fills from the dataset. Every rule that
ties fields together is checked once, in `check_rules` (run by `__post_init__`, so a recipe is refused before any
data is read); the rules that need the dataset's features are in `validate_features`. docs/policy.md describes
each option, when to use it and what it costs.

The default size is chosen for a 2-core CPU: 4 layers x d_model 128 with mem_len 256 cached states per layer.
Transformer-XL's receptive field grows by mem_len per layer (Dai et al. 3.2), so 4 x 256 = 1024 steps covers
DelayedReach's longest episode (1 s cue + 90 s delay + 8 s reach at 10 Hz = 990 steps).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig

from armdata.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE
from armdata.errors import ConfigError, check, check_choice
from armdata.sim.dh import TABLES

GATINGS = ("residual", "gru")
DECODES = ("argmax", "expected")  # policy.decode
# fields that change how a trained policy acts, not what it learnt: a saved folder may act with other values
ACTING_FIELDS = ("decode", "shield", "shield_margin", "shield_topk", "shield_history", "shield_unstick",
                 "shield_fresh", "shield_radius", "shield_lookahead", "shield_escape", "chunk_ensemble", "chunk_decay",
                 "mirror")
KIN_JOINTS = tuple(f"joint_cmd.j{k}" for k in range(1, 7))  # the joint-target channels policy.kinematics reads

# Options measured as no gain and deleted (docs/experiments/txl_options.md), with the value that meant "off". A
# folder's config.json that holds one at that value loads without it (one log line); at any other value it is
# refused, since the policy it describes can no longer be built.
REMOVED_FIELDS: dict[str, object] = {
    "action_head": "factorised", "ar_dim": 64, "kin_goal_step": 0.0, "kin_goal_damping": 0.05,
    "kin_clearance_gradient": False, "kin_capsules": False, "kin_frame": "world", "kin_frame_pairs": [],
    "kin_frame_angles": [],
}

log = logging.getLogger(__name__)


def drop_removed_fields(raw: dict, where: str) -> dict:
    """A config.json's dict without the keys of deleted options (`REMOVED_FIELDS`): each one at its old default is
    dropped with a log line; one at another value is a ConfigError naming it."""
    out = dict(raw)
    for key, default in REMOVED_FIELDS.items():
        if key not in out:
            continue
        value = out.pop(key)
        if value != default and not (isinstance(default, float) and value == float(default)):
            raise ConfigError(f"{where}: policy.{key}={value!r} is an option that no longer exists (it was measured "
                              f"as no gain and removed; docs/experiments/txl_options.md). A folder trained with it "
                              f"cannot be loaded; allowed only its old default {default!r}")
        log.info("%s: dropping policy.%s=%r (a removed option, at its old default)", where, key, value)
    return out


@PreTrainedConfig.register_subclass("txl")
@dataclass
class TXLConfig(PreTrainedConfig):
    # --- network -------------------------------------------------------------------------------------------------
    d_model: int = 128  # width of the residual stream
    n_layers: int = 4  # the paper uses 6 (3.2.1); 4 keeps one decision well under 1 ms on one CPU thread
    n_heads: int = 4
    d_head: int = 32  # per head; n_heads * d_head need not equal d_model (Dai et al. keep them separate)
    d_inner: int = 512  # position-wise FFN width (formula 15)
    # cached hidden states per layer (segment recurrence); receptive field n_layers * mem_len. 0: memoryless, every
    # step attends to itself only (in training too), so no history can show a policy its last command
    mem_len: int = 256
    dropout: float = 0.1  # on embeddings, attention output and FFN (paper 3.2.3: dropout against overfitting)
    dropatt: float = 0.0  # on attention probabilities
    # "residual": Transformer-XL as published (post-LayerNorm residuals).
    # "gru": GTrXL, identity-map reordering (LayerNorm on each submodule's input, ReLU on its output) and a
    #        GRU-type gate in place of each residual connection (the trunk RL from scratch is stable with)
    gating: str = "residual"
    gate_bias: float = 2.0  # GTrXL's b_g: z starts near 0, so each layer starts close to the identity

    # --- heads ---------------------------------------------------------------------------------------------------
    # > 1: a mixture of this many factorised heads, each over the whole chunk, with per-step mixture weights,
    # trained on the joint likelihood of the chunk (a mixture density head, as robomimic's GMM policies): a way
    # round an obstacle on the left and one on the right stay two modes instead of averaging to the middle. Acting
    # uses the likeliest component's heads, so decoding, chunks, mirror and shield are unchanged
    mixture: int = 1
    # > 1: action chunks (ACT, Zhao et al. 2023). Each step also predicts the episode's next chunk - 1 commands (one
    # more factorised head per offset, trained on the later commands; the reported loss is the current step's alone)
    chunk: int = 1

    # --- inputs (optional encoders) ------------------------------------------------------------------------------
    # dataset cameras whose frames the policy sees, e.g. [front]: each frame passes a small CNN (`ImageEncoder`)
    # and its `image_dim` features join the state vector before the input projection. [] = state only
    cameras: list[str] = field(default_factory=list)
    image_dim: int = 32  # features per camera frame
    # numbered state-channel groups that form a set, by name prefix: [obstacle] makes obstacle0.*, obstacle1.*, ...
    # the elements of one set. Each element, with the rest of the state as context, passes one shared encoder and
    # the results are pooled (mean and max; DeepSets, Zaheer et al. 2017). The pooled 2 * set_dim features join the
    # input vector. [] = none
    set_inputs: list[str] = field(default_factory=list)
    set_dim: int = 64  # features per element
    # True: the D-H forward kinematics (paper Table 2) of the joint-target channels joint_cmd.j1..j6 gives the
    # positions in metres of the frame origins {1..6} and of the TCP, which join the input vector; and each set
    # element with a centre (fields x, y, z; radius r where it has one) is encoded with its offset from, and its
    # clearance to, every link segment
    kinematics: bool = False
    # with kinematics, a state-channel prefix whose .x .y .z are a point the TCP is to reach (e.g. goal_pos): its
    # saturated offset from the TCP, the distance, and that offset through the arm's Jacobian transpose (the
    # resolved-rate step the expert takes) join the input. "" = none
    kin_goal: str = ""

    # --- acting (ACTING_FIELDS: a trained folder may act with other values) ----------------------------------------
    # with chunk > 1: step t's command is the per-joint argmax of the mean of the probabilities that steps
    # t - chunk + 1 .. t predicted for it, weighted exp(-chunk_decay * age) (ACT's temporal ensembling).
    # chunk_ensemble false: each step acts on its own current-step head
    chunk_ensemble: bool = True
    chunk_decay: float = 0.0  # > 0 trusts the newer predictions more, < 0 the older
    # How a step's per-joint probabilities become command bins. "argmax": each joint's most likely bin.
    # "expected": the bin nearest to the expected joint-target change (sum_k p_k deltas_k) plus the residual the
    # previous steps' rounding left (error diffusion), so the executed changes sum to the expected ones within half
    # a bin. Needs command_deltas; the gripper keeps its argmax
    decode: str = "argmax"
    # True: every step also scores the scene reflected in the base's x-z plane (y -> -y) and decodes from the mean
    # of the two views' per-head probabilities (a second opinion that costs no training). Needs mirror_signs, no
    # cameras and command bins symmetric about holding
    mirror: bool = False
    # True: a greedy command whose joint targets bring the arm's collision capsules within shield_margin m of an
    # obstacle is replaced by the most likely command that keeps the margin, among the shield_topk bins of each
    # joint and the one-joint moves (`acting.CollisionShield`). Needs kinematics and an obstacle set with x, y, z and
    # either r or shield_radius
    shield: bool = False
    shield_margin: float = 0.005
    shield_topk: int = 3
    shield_history: int = 30  # joint targets remembered as "been there"
    # True: a greedy command that keeps the margin but leads back to one of those targets (holding still included)
    # is replaced the same way: a memoryless policy whose state does not change would repeat it for ever
    shield_unstick: bool = False
    # > 0: a candidate whose TCP stays within shield_fresh m of the TCP of one of those targets also counts as going
    # back; 0: the joint targets alone decide
    shield_fresh: float = 0.0
    # > 0: every obstacle's radius (m) for a set without an r field (all obstacles one size, as in DynamicObstacles);
    # an element at the origin is an empty slot
    shield_radius: float = 0.0
    # > 0: moving obstacles (a set with vx, vy, vz) are also checked where their velocity takes them, at most
    # acting.SHIELD_STEP s apart, up to this many s ahead (the next control step and the servo lag); 0: where they
    # are now
    shield_lookahead: float = 0.0
    # > 0: with moving obstacles, a command keeps the margin only if the arm can still get away after it: from its
    # joint targets, one steady escape motion (holding still, or the largest command step on any mix of joints 1-3
    # or on one wrist joint) keeps the margin at each of this many control steps, against the obstacles where their
    # velocity takes them (`acting.CollisionShield`); 0: the next joint targets alone are checked
    shield_escape: int = 0
    # > 1: the folder holds this many networks of this one config, trained apart and joined by `armdata ensemble`;
    # the command is decoded from the mean of their per-head probabilities. Training takes 1
    ensemble: int = 1

    # --- filled from the dataset by `armdata pretrain` (or by lerobot's make_policy) --------------------------------
    action_nvec: list[int] = field(default_factory=list)  # classes per action dimension: K bins per joint, 2 gripper
    command_deltas: list[float] = field(default_factory=list)  # rad per command bin (CommandCodec.deltas)
    set_index: list[list[int]] = field(default_factory=list)  # state indices of each set element, a row each
    set_fields: list[str] = field(default_factory=list)  # the fields of one element (e.g. [x, y, z, r])
    kin_arm: str = ""  # the dataset's D-H table (armdata.sim.dh.TABLES)
    control_period: float = 0.0  # s per command: 1 / the dataset's fps
    kin_joint_index: list[int] = field(default_factory=list)  # state indices of joint_cmd.j1..j6
    kin_goal_index: list[int] = field(default_factory=list)  # state indices of kin_goal's .x .y .z
    state_range: list[list[float]] = field(default_factory=list)  # every channel's [min, max] of formula 5
    mirror_signs: list[int] = field(default_factory=list)  # per state channel, its raw value's sign in the mirror
    mirror_joint_signs: list[int] = field(default_factory=list)  # per joint head, -1 where the mirror reverses it

    # --- LeRobot integration -----------------------------------------------------------------------------------
    device: str | None = "cpu"
    push_to_hub: bool = False
    # The state is already min-max normalised to [0, 1] by armdata's cleaning stage (paper formula 5); the command
    # bins are int64 class indices, which MEAN_STD or MIN_MAX would turn into floats.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.IDENTITY,
            "VISUAL": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )
    optimizer_lr: float = 1e-3  # Adam, paper 3.2.3 (used by lerobot-train; `armdata pretrain` has its own)

    def __post_init__(self):
        super().__post_init__()
        self.check_fields()
        self.check_rules()

    def check_fields(self) -> None:
        """Each field on its own: type and range."""

        def integer(name: str, low: int, allowed: str) -> None:
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= low, f"policy.{name}", v, allowed)

        def number(name: str, ok, allowed: str) -> None:
            v = getattr(self, name)
            check(isinstance(v, int | float) and not isinstance(v, bool) and ok(v), f"policy.{name}", v, allowed)

        def flag(name: str) -> None:
            check(isinstance(getattr(self, name), bool), f"policy.{name}", getattr(self, name), "true or false")

        def indices(name: str, allowed: str) -> None:
            v = getattr(self, name)
            check(isinstance(v, list) and all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in v),
                  f"policy.{name}", v, allowed)

        for name in ("d_model", "n_layers", "n_heads", "d_head", "d_inner", "image_dim", "set_dim"):
            integer(name, 1, "an integer >= 1")
        integer("mem_len", 0, "an integer >= 0 (0: no memory across segments)")
        number("dropout", lambda v: 0 <= v < 1, "a number in [0, 1)")
        number("dropatt", lambda v: 0 <= v < 1, "a number in [0, 1)")
        check_choice("policy.gating", self.gating, GATINGS)
        number("gate_bias", lambda v: True, "a number (GTrXL: 2)")
        integer("mixture", 1, "an integer >= 1 (1: one factorised head)")
        integer("chunk", 1, "an integer >= 1 (1: the current command only)")
        flag("chunk_ensemble")
        number("chunk_decay", lambda v: abs(v) < 1e3, "a number (0: equal weights; > 0 favours newer predictions)")
        integer("ensemble", 1, "an integer >= 1 (1: one network; more: armdata ensemble joins them)")
        check(isinstance(self.cameras, list) and all(isinstance(c, str) and c for c in self.cameras)
              and len(set(self.cameras)) == len(self.cameras), "policy.cameras", self.cameras,
              "a list of distinct camera names of the dataset (e.g. [front]), or []")
        check(isinstance(self.set_inputs, list) and all(isinstance(p, str) and p for p in self.set_inputs),
              "policy.set_inputs", self.set_inputs, "a list of state-channel prefixes (e.g. [obstacle]), or []")
        flag("kinematics")
        check(isinstance(self.kin_goal, str), "policy.kin_goal", self.kin_goal,
              "a state-channel prefix with .x .y .z (e.g. goal_pos), or \"\"")
        check_choice("policy.decode", self.decode, DECODES)
        flag("mirror")
        flag("shield")
        number("shield_margin", lambda v: 0 <= v < 1, "a distance in m in [0, 1)")
        integer("shield_topk", 2, "an integer >= 2 (bins per joint tried; holding is always one)")
        integer("shield_history", 1, "an integer >= 1 (joint targets remembered; 1 = only the current one)")
        flag("shield_unstick")
        number("shield_fresh", lambda v: 0 <= v < 1, "a distance in m in [0, 1)")
        number("shield_radius", lambda v: 0 <= v < 1, "a radius in m in [0, 1) (0: the set's r field)")
        number("shield_lookahead", lambda v: 0 <= v <= 2, "a time in s in [0, 2] (0: obstacles where they are)")
        v = self.shield_escape
        check(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 20, "policy.shield_escape", v,
              "an integer in [0, 20] (control steps of escape checked; 0: none)")
        number("control_period", lambda v: 0 <= v <= 10, "a time in s in [0, 10] (1 / the dataset's fps)")
        check(isinstance(self.action_nvec, list) and all(isinstance(k, int) and k >= 2 for k in self.action_nvec),
              "policy.action_nvec", self.action_nvec, "a list of class counts >= 2 (e.g. [11]*6 + [2])")
        check(isinstance(self.command_deltas, list) and all(isinstance(x, int | float) for x in self.command_deltas),
              "policy.command_deltas", self.command_deltas, "a list of rad per bin (filled by armdata pretrain)")
        check(isinstance(self.set_index, list) and all(
            isinstance(r, list) and r and all(isinstance(i, int) and i >= 0 for i in r) for r in self.set_index)
              and len({len(r) for r in self.set_index}) <= 1, "policy.set_index", self.set_index,
              "rows of state indices, one per set element, all of one length (filled by armdata pretrain)")
        check(isinstance(self.set_fields, list) and all(isinstance(f, str) and f for f in self.set_fields),
              "policy.set_fields", self.set_fields, "a list of field names (filled by armdata pretrain)")
        if self.kin_arm:
            check_choice("policy.kin_arm", self.kin_arm, tuple(TABLES))
        indices("kin_joint_index", "state indices of joint_cmd.j1..j6 (filled by armdata pretrain)")
        indices("kin_goal_index", "the state indices of the kin_goal channels .x .y .z (filled by armdata pretrain)")
        check(isinstance(self.state_range, list) and all(
            isinstance(r, list) and len(r) == 2 and all(isinstance(x, int | float) for x in r) and r[0] <= r[1]
            for r in self.state_range), "policy.state_range", self.state_range,
              "[min, max] per state channel (filled by armdata pretrain)")
        for name in ("mirror_signs", "mirror_joint_signs"):
            v = getattr(self, name)
            check(isinstance(v, list) and all(x in (1, -1) and not isinstance(x, bool) for x in v), f"policy.{name}",
                  v, "a list of +1 / -1 (filled by armdata pretrain)")
        check(self.optimizer_lr > 0, "policy.optimizer_lr", self.optimizer_lr, "> 0")
        if self.n_obs_steps != 1:
            raise ConfigError(f"policy.n_obs_steps={self.n_obs_steps!r} is invalid: allowed 1 (the policy keeps "
                              "its own history in the Transformer-XL memory)")

    def check_rules(self) -> None:
        """Every rule that ties fields together and needs no dataset, in one place; one ConfigError naming all that
        break. The ones that need the dataset's features are in `validate_features`."""
        problems = []
        if self.kin_goal and not self.kinematics:
            problems.append(f"policy.kin_goal={self.kin_goal!r} is invalid: allowed \"\" unless policy.kinematics is "
                            "true (the offset is taken from the TCP it computes)")
        if self.kin_goal_index and not self.kin_goal:
            problems.append(f"policy.kin_goal_index={self.kin_goal_index} is given without kin_goal")
        if self.set_index and not self.set_inputs:
            problems.append(f"policy.set_index={self.set_index} is given without policy.set_inputs")
        if self.shield and not (self.kinematics and self.set_inputs):
            problems.append(f"policy.shield=true needs policy.kinematics=true and an obstacle set "
                            f"(kinematics={self.kinematics}, set_inputs={self.set_inputs})")
        if self.mirror and self.cameras:
            problems.append(f"policy.mirror=true reflects the state only: allowed without cameras (policy.cameras "
                            f"{self.cameras})")
        if problems:
            raise ConfigError("the policy config is invalid: " + "; ".join(problems))

    # --- derived sizes -----------------------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        """Width of `observation.state`, from `input_features`."""
        ft = (self.input_features or {}).get(OBS_STATE)
        if ft is None:
            raise ConfigError(f"policy.input_features has no {OBS_STATE!r} (got {list(self.input_features or {})}):"
                              " the Transformer-XL policy reads the cleaned, normalised state vector")
        return int(ft.shape[0])

    @property
    def image_keys(self) -> list[str]:
        """The observation keys of `cameras` (observation.images.<camera>)."""
        return [f"{OBS_IMAGES}.{c}" for c in self.cameras]

    @property
    def image_shape(self) -> tuple[int, int, int] | None:
        """(3, H, W) of the camera frames (all cameras share it), from `input_features`; None without cameras."""
        if not self.cameras:
            return None
        return tuple(int(n) for n in self.input_features[self.image_keys[0]].shape)

    @property
    def set_context_index(self) -> list[int]:
        """State indices outside every set element: the context each element is encoded with."""
        inside = {i for row in self.set_index for i in row}
        return [i for i in range(self.state_dim) if i not in inside]

    @property
    def receptive_field(self) -> int:
        """Steps of history one decision can depend on: mem_len per layer, plus the current step."""
        return self.n_layers * self.mem_len + 1

    # --- rules that need the dataset's features ----------------------------------------------------------------
    def check_mirror(self) -> None:
        """ConfigError naming what keeps policy.mirror from working with this config, if anything does."""
        problems = self.mirror_problems()
        if problems:
            raise ConfigError("policy.mirror=true is invalid for this policy: " + "; ".join(problems))

    def mirror_problems(self) -> list[str]:
        """Why policy.mirror cannot act with this config ([] if it can)."""
        problems = []
        d = (self.input_features or {}).get(OBS_STATE)
        n = int(d.shape[0]) if d is not None and len(d.shape) == 1 else None
        if not self.mirror_signs or not self.mirror_joint_signs:
            problems.append("mirror needs mirror_signs and mirror_joint_signs, which armdata pretrain fills when the "
                            "arm has a mirror symmetry and every state channel a known mirror image (they are empty)")
        elif n is not None and len(self.mirror_signs) != n:
            problems.append(f"mirror_signs has {len(self.mirror_signs)} entries, the state {n} channels")
        if n is not None and len(self.state_range) != n:
            problems.append(f"mirror needs state_range for the state's {n} channels (has {len(self.state_range)} "
                            "rows; armdata pretrain fills it)")
        if self.cameras:
            problems.append(f"mirror reflects the state only: allowed without cameras (policy.cameras "
                            f"{self.cameras})")
        deltas = list(self.command_deltas)
        if not deltas or any(abs(a + b) > 1e-9 for a, b in zip(deltas, deltas[::-1])):
            problems.append(f"mirror needs command bins symmetric about holding (command_deltas {deltas})")
        n_joints = len(self.mirror_joint_signs)
        if self.mirror_joint_signs and (len(self.action_nvec) < n_joints
                                        or any(k != len(deltas) for k in self.action_nvec[:n_joints])):
            problems.append(f"mirror_joint_signs {self.mirror_joint_signs} needs that many joint heads of "
                            f"{len(deltas)} bins first in action_nvec {self.action_nvec}")
        return problems

    def check_shield(self) -> None:
        """ConfigError naming what keeps policy.shield from working with this config, if anything does."""
        problems = self.shield_problems()
        if problems:
            raise ConfigError("policy.shield=true is invalid for this policy: " + "; ".join(problems))

    def shield_problems(self) -> list[str]:
        """What keeps policy.shield from working with this config ([] = nothing)."""
        out = []
        fields = set(self.set_fields)
        if not (self.kinematics and self.set_inputs and {"x", "y", "z"} <= fields
                and ("r" in fields or self.shield_radius > 0)):
            out.append(f"shield needs policy.kinematics=true and an obstacle set with fields x, y, z and r, or "
                       f"policy.shield_radius > 0 (kinematics={self.kinematics}, set_inputs={self.set_inputs}, "
                       f"set_fields={self.set_fields}, shield_radius={self.shield_radius})")
        for name in ("shield_lookahead", "shield_escape"):
            if getattr(self, name) > 0 and not {"vx", "vy", "vz"} <= fields:
                out.append(f"{name}={getattr(self, name)} needs an obstacle set with fields vx, vy, vz "
                           f"(set_fields={self.set_fields})")
        if self.shield_escape > 0 and not self.control_period > 0:
            out.append(f"shield_escape={self.shield_escape} needs control_period > 0, the dataset's s per command "
                       f"(got {self.control_period}; armdata pretrain fills it)")
        joints = self.action_nvec[:-1]
        if self.action_nvec and (len(joints) != 6 or len(set(joints)) != 1 or len(self.command_deltas) != joints[0]):
            out.append(f"shield needs 6 joint heads of K bins and command_deltas of K values (action_nvec "
                       f"{self.action_nvec}, {len(self.command_deltas)} command_deltas; armdata pretrain fills them)")
        if joints and self.shield_topk > joints[0]:
            out.append(f"shield_topk {self.shield_topk} exceeds the {joints[0]} bins per joint")
        return out

    def join_state_features(self) -> None:
        """A dataset's `observation.state` (the robot's channels) and `observation.environment_state` (the task's),
        as lerobot's `make_policy` copies them into input_features, become the one state vector the policy reads
        (the preprocessor joins the two in the same order)."""
        ins = self.input_features or {}
        if OBS_ENV_STATE not in ins:
            return
        task = ins.pop(OBS_ENV_STATE)
        robot = ins.get(OBS_STATE)
        if robot is None:  # a dataset with task channels only
            ins[OBS_STATE] = type(task)(type=FeatureType.STATE, shape=tuple(task.shape))
            return
        if len(robot.shape) != 1 or len(task.shape) != 1:
            raise ConfigError(f"input_features {OBS_STATE!r} {tuple(robot.shape)} and {OBS_ENV_STATE!r} "
                              f"{tuple(task.shape)} must both be 1-D to be joined into the policy's state")
        ins[OBS_STATE] = type(robot)(type=robot.type, shape=(robot.shape[0] + task.shape[0],))

    # --- PreTrainedConfig interface ----------------------------------------------------------------------------
    def validate_features(self) -> None:
        self.join_state_features()
        problems = []
        ins = self.input_features or {}
        outs = self.output_features or {}
        if OBS_STATE not in ins:
            problems.append(f"input_features lacks {OBS_STATE!r} (has {sorted(ins)})")
        elif len(ins[OBS_STATE].shape) != 1:
            problems.append(f"input_features[{OBS_STATE!r}] must be 1-D, got shape {tuple(ins[OBS_STATE].shape)}")
        shapes = set()
        for key in self.image_keys:
            if key not in ins:
                problems.append(f"input_features lacks {key!r} (policy.cameras {self.cameras}; has {sorted(ins)})")
            else:
                shapes.add(tuple(ins[key].shape))
        if any(len(s) != 3 or s[0] != 3 for s in shapes) or len(shapes) > 1:
            problems.append(f"camera features {self.image_keys} must all have one shape (3, H, W), got "
                            f"{sorted(shapes)}")
        if self.set_inputs and not self.set_index:
            problems.append(f"set_index is empty for set_inputs {self.set_inputs}: armdata pretrain fills it from "
                            "the dataset's state names (set_index_from_names)")
        if OBS_STATE in ins and len(ins[OBS_STATE].shape) == 1:
            bad = sorted(i for row in self.set_index for i in row if i >= ins[OBS_STATE].shape[0])
            if bad:
                problems.append(f"set_index holds {bad}, beyond the state's {ins[OBS_STATE].shape[0]} channels")
        if self.mirror:
            problems += self.mirror_problems()
        if self.kinematics:
            if not self.kin_arm:
                problems.append(f"kin_arm is empty: allowed one of {sorted(TABLES)} (armdata pretrain fills it)")
            if len(self.kin_joint_index) != 6:
                problems.append(f"kin_joint_index {self.kin_joint_index} must hold the 6 state indices of "
                                "joint_cmd.j1..j6 (armdata pretrain fills it)")
            if OBS_STATE in ins and len(self.state_range) != ins[OBS_STATE].shape[0]:
                problems.append(f"state_range has {len(self.state_range)} rows, the state "
                                f"{ins[OBS_STATE].shape[0]} channels (armdata pretrain fills it)")
            if self.kin_goal and len(self.kin_goal_index) != 3:
                problems.append(f"kin_goal_index {self.kin_goal_index} must hold the 3 state indices of "
                                f"{self.kin_goal}.x .y .z (armdata pretrain fills it)")
            if self.set_inputs and not {"x", "y", "z"} <= set(self.set_fields):
                problems.append(f"kinematics needs set elements with a centre (fields x, y, z); set_fields are "
                                f"{self.set_fields}")
        if self.shield:
            problems += self.shield_problems()
        if ACTION not in outs:
            problems.append(f"output_features lacks {ACTION!r} (has {sorted(outs)})")
        if not self.action_nvec:
            problems.append("action_nvec is empty: give the class count of each action dimension "
                            "(armdata pretrain reads it from the dataset's meta/armdata.json)")
        elif ACTION in outs and tuple(outs[ACTION].shape) != (len(self.action_nvec),):
            problems.append(f"output_features[{ACTION!r}] has shape {tuple(outs[ACTION].shape)} but action_nvec "
                            f"{self.action_nvec} has {len(self.action_nvec)} entries")
        if problems:
            raise ConfigError("TXLConfig features are invalid: " + "; ".join(problems))

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.optimizer_lr)

    def get_scheduler_preset(self):
        return None

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None


def set_index_from_names(prefixes: list[str], names: list[str]) -> list[list[int]]:
    """The state indices of each element of the sets named by `prefixes`: channels `<prefix><k>.<field>`, one row
    per (prefix, k) in that order, fields in channel order; every row must have the same fields."""
    rows, fields = [], set()
    for prefix in prefixes:
        groups: dict[int, list[int]] = {}
        for i, name in enumerate(names):
            m = re.fullmatch(rf"{re.escape(prefix)}(\d+)\.(.+)", name)
            if m:
                groups.setdefault(int(m.group(1)), []).append(i)
        if not groups:
            numbered = sorted({m.group(1) for n in names if (m := re.fullmatch(r"(.*?)\d+\..+", n))})
            raise ConfigError(f"policy.set_inputs entry {prefix!r} is invalid: allowed a prefix of numbered state "
                              f"channels ({numbered or 'this dataset has none'})")
        for k in sorted(groups):
            rows.append(groups[k])
            fields.add(tuple(names[i].split(".", 1)[1] for i in groups[k]))
    if len(fields) > 1:
        raise ConfigError(f"policy.set_inputs={prefixes!r} is invalid: allowed sets whose elements all have the "
                          f"same fields (got {sorted(fields)})")
    return rows


def set_fields_from_names(index: list[list[int]], names: list[str]) -> list[str]:
    """The field names of one set element (`set_index_from_names` makes them equal for all): e.g. [x, y, z, r]."""
    return [names[i].split(".", 1)[1] for i in index[0]] if index else []


# policy.mirror: how each state channel's raw value changes when the scene is reflected in the base's x-z plane.
# World-frame vectors lose the sign of y (positions, velocities: P.y, P.vy), a yaw psi becomes -psi (cos4 stays,
# sin4 turns), joint angles and their rates follow the arm's joint signs; heights, radii, x, the gripper, cues stay.
MIRROR_NEGATED_FIELDS = ("y", "vy", "sin4")
MIRROR_KEPT_FIELDS = ("x", "z", "r", "vx", "vz", "cos4")
MIRROR_JOINT_PREFIXES = ("joint_cmd", "joint_pos", "joint_vel")
MIRROR_KEPT_PREFIXES = ("gripper", "cue", "go")
# sensor-frame readings (the gyroscope's and accelerometer's axes turn with the TCP): no fixed sign per channel
MIRROR_UNKNOWN_PREFIXES = ("tcp_angvel", "tcp_acc")


def mirror_signs_from_names(names: list[str], joint_signs: tuple[int, ...] | list[int]) -> tuple[list[int],
                                                                                                     list[str]]:
    """(per-channel signs under the mirror image, the channels without one). `joint_signs`: the arm's
    (armdata.sim.dh.mirror_signs), joint k's at index k - 1."""
    signs, unknown = [], []
    for name in names:
        prefix, _, fld = name.rpartition(".")
        head = re.sub(r"\d+$", "", prefix)
        if head in MIRROR_JOINT_PREFIXES and re.fullmatch(r"j\d+", fld) and 1 <= int(fld[1:]) <= len(joint_signs):
            signs.append(int(joint_signs[int(fld[1:]) - 1]))
        elif head in MIRROR_UNKNOWN_PREFIXES:
            unknown.append(name)
        elif fld in MIRROR_NEGATED_FIELDS:
            signs.append(-1)
        elif fld in MIRROR_KEPT_FIELDS or (head or name) in MIRROR_KEPT_PREFIXES:
            signs.append(1)
        else:
            unknown.append(name)
    return (signs if not unknown else []), unknown
