"""The acting steps of `TXLPolicy.select_action`, each a small class that owns its state (cleared by `reset()` at
an episode start, where it has any) and reads the acting fields of the config it is handed, so a folder can act
with other acting fields than it was trained with (configuration_txl.ACTING_FIELDS).

    scores = mean over networks of NetworkActor(states [+ MirrorView.states]) -> (B, C)     (step_scores)
    command = CollisionShield(ExpectedDecoder(scores)) -> (B, A)                          (commands_from)

  NetworkActor     one network's step: its own one-step engine (the Transformer-XL memory, stepper.TXLStepper),
                   the likeliest mixture component's heads, and its own ChunkEnsembler
  ChunkEnsembler   temporal ensembling of action chunks (ACT's ACTTemporalEnsembler): policy.chunk > 1
  MirrorView       the scene reflected in the base's x-z plane as a second opinion: policy.mirror
  ExpectedDecoder  bins nearest to the expected joint-target change, with error diffusion: policy.decode=expected
  CollisionShield  replaces a command that would bring the arm too close to an obstacle: policy.shield

Shapes: B lanes, D state width, C = sum(action_nvec) scores, A = len(action_nvec), K bins per joint.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from armdata.constants import OBS_STATE
from armdata.errors import ConfigError
from policies.txl.configuration_txl import TXLConfig
from policies.txl.heads import argmax_commands, head_log_probs, head_offsets, mixture_parts
from policies.txl.kinematics import ArmCapsules
from policies.txl.network import TransformerXL
from policies.txl.stepper import TXLStepper

SHIELD_STEP = 0.05  # s between the times at which the shield checks moving obstacles (policy.shield_lookahead)
ESCAPE_CHECKS = 48  # policy.shield_escape: candidates (most likely first) checked for an escape before the fallback


def by_rank_then_score(idx: Tensor, rank: Tensor, score: Tensor) -> Tensor:
    """Candidate indices idx (R,) with their rank (R,) and score (R,) -> idx by rank, then the highest score first
    (ties keep their order)."""
    if not len(idx):
        return idx
    return idx[torch.argsort(rank * (score.max() - score.min() + 1) - score, stable=True)]


def no_grad(fn):
    """`torch.no_grad()` as a decorator, without its cost (a context object, two grad-mode switches: a few us) when
    grad mode is already off, as it is inside select_action: these run on every decision."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not torch.is_grad_enabled():
            return fn(*args, **kwargs)
        with torch.no_grad():
            return fn(*args, **kwargs)

    return wrapper


def weights_version(module: torch.nn.Module) -> tuple:
    """Tensor._version counts in-place writes (optimizer steps, load_state_dict): a cheap "weights changed" test."""
    return tuple(p._version for p in module.parameters())


class NetworkActor:
    """One network acting: states (B, D) (and images (B, N, 3, h, w)) -> scores (B, C) whose per-head argmax is
    its greedy command: the current command's logits, or with action chunks the ensembled log-probabilities.

    The stepper copies the weights when it is built; `reset()` rebuilds it at the next step if they changed."""

    def __init__(self, model: TransformerXL):
        self.model = model
        self.stepper: TXLStepper | None = None
        self.version: tuple | None = None
        self.chunks = ChunkEnsembler()

    def reset(self) -> None:
        self.chunks.reset()
        if self.stepper is not None and self.version == weights_version(self.model):
            self.stepper.reset()
        else:
            self.stepper = None

    @no_grad
    def logits(self, states: Tensor, images: Tensor | None, cfg: TXLConfig) -> Tensor:
        """One step with the cached memory -> logits (B, chunk * C), the current command's first. Lanes = rows."""
        if states.dim() != 2:
            raise ValueError(f"select_action takes one observation per lane, {OBS_STATE} of shape (B, D); "
                             f"got {tuple(states.shape)}")
        if self.stepper is None or self.stepper.batch_size != states.size(0):
            self.stepper = TXLStepper(self.model, batch_size=states.size(0))
            self.version = weights_version(self.model)
            self.lanes = torch.arange(states.size(0), device=states.device)
        if torch.is_inference_mode_enabled():  # (the controller acts in inference mode)
            logits = self.stepper.step(states, images)
        else:
            with torch.inference_mode():
                logits = self.stepper.step(states, images)
        if cfg.mixture > 1:  # the likeliest component's heads
            comp, log_pi = mixture_parts(logits, cfg.mixture, cfg.chunk * sum(cfg.action_nvec))  # (B, M, .), (B, M)
            logits = comp[self.lanes, log_pi.argmax(-1)]
        return logits

    @no_grad
    def __call__(self, states: Tensor, images: Tensor | None, cfg: TXLConfig) -> Tensor:
        logits = self.logits(states, images, cfg)
        return self.chunks(logits, cfg) if cfg.chunk > 1 else logits


class ChunkEnsembler:
    """Temporal ensembling of action chunks (Zhao et al. 2023): this step's logits (B, chunk * C) -> (B, C)
    log-probabilities.

    Step t's command is chosen from sum_a w_a p_{t-a}(offset a) / sum_a w_a over the steps t - a of this episode
    that predicted it (a < chunk), w_a = exp(-chunk_decay * age), per head. Without chunk_ensemble, this step's
    current-command logits.

    The votes are a ring of `chunk` slots (slot (t + a) mod chunk sums what the steps so far said of step t + a),
    so a step adds its predictions in place and frees one slot, instead of shifting the sums (the same additions
    in the same order: the same bits)."""

    def __init__(self):
        self.votes: tuple[Tensor, Tensor] | None = None  # ring (B, chunk, C) weighted probabilities, (B, chunk) weights
        self.t = 0  # this step's slot
        self.key: tuple | None = None

    def reset(self) -> None:
        self.votes = None

    def reset_lanes(self, lanes: Tensor) -> None:
        """Lanes (B,) bool start a new episode: their votes are dropped (the ring's slots carry no episode time, so
        the lane goes on from the shared slot as a fresh ensembler would from slot 0)."""
        if self.votes is not None:
            self.votes[0][lanes] = 0.0
            self.votes[1][lanes] = 0.0

    def tools(self, k: int, decay: float, logits: Tensor) -> None:
        """The weights by age and, per slot of this step, the ring order of a step's offsets (built once)."""
        key = (k, decay, logits.device, logits.dtype)
        if self.key == key:
            return
        w = torch.exp(-decay * torch.arange(k, device=logits.device, dtype=logits.dtype))  # (k,) by age
        order = [(torch.arange(k, device=logits.device) - t) % k for t in range(k)]  # ring slot j <- offset j - t
        self.w_col = None if bool((w == 1).all()) else w[:, None]  # (x * 1 is x: no multiply for decay 0)
        self.ring = [(o, w[o]) for o in order]
        self.key = key

    @no_grad
    def __call__(self, logits: Tensor, cfg: TXLConfig) -> Tensor:
        nvec, k = cfg.action_nvec, cfg.chunk
        C, B = sum(nvec), logits.size(0)
        if not cfg.chunk_ensemble:
            return logits[:, :C]
        self.tools(k, cfg.chunk_decay, logits)
        p = head_log_probs(logits.view(B, k, C), nvec).exp()  # (B, k, C): what this step says of steps t .. t+k-1
        if self.w_col is not None:
            p = self.w_col * p
        votes = self.votes
        if votes is None or votes[0].size(0) != B:
            votes = self.votes = (torch.zeros_like(p), torch.zeros(B, k, device=p.device, dtype=p.dtype))
            self.t = 0
        acc, wsum = votes
        t = self.t
        order, w = self.ring[t]
        acc.add_(p[:, order])  # offset a of this step is a steps old when used
        wsum.add_(w)
        now = acc[:, t] / wsum[:, t:t + 1]  # (B, C)
        acc[:, t] = 0.0  # this slot now collects step t + k
        wsum[:, t] = 0.0
        self.t = (t + 1) % k
        return now.clamp_min(1e-30).log()


class MirrorView:
    """policy.mirror: the scene reflected in the base's x-z plane (y -> -y, the arm's mirrored joints turned the
    other way), scored as more lanes of the same network(s); its per-head scores are brought back into this scene's
    frame by `columns`. It holds constants only (built once per setting), no episode state."""

    def __init__(self):
        self.key: tuple | None = None
        self.cache: tuple[Tensor, Tensor, Tensor] | None = None  # (D,) scale, (D,) shift, (C,) columns

    def tools(self, cfg: TXLConfig, device) -> tuple[Tensor, Tensor, Tensor]:
        key = (tuple(cfg.mirror_signs), tuple(cfg.mirror_joint_signs), tuple(map(tuple, cfg.state_range)),
               tuple(cfg.action_nvec), str(device))
        if self.key != key:
            cfg.check_mirror()
            s = torch.tensor(cfg.mirror_signs, dtype=torch.float32)
            low, high = torch.tensor(cfg.state_range, dtype=torch.float32).unbind(-1)
            span = high - low
            # the cleaning's x = (raw - low) / span (0 where span is 0): raw -> -raw is x -> -x - 2 low / span
            flip = (s < 0) & (span > 0)
            scale = torch.where(flip, -1.0, 1.0)
            shift = torch.where(flip, -2 * low / torch.where(span > 0, span, 1.0), 0.0)
            cols = torch.arange(sum(cfg.action_nvec))
            for j, (start, k) in enumerate(zip(head_offsets(cfg.action_nvec), cfg.action_nvec)):
                if j < len(cfg.mirror_joint_signs) and cfg.mirror_joint_signs[j] < 0:
                    cols[start:start + k] = cols[start:start + k].flip(0)  # bin i <-> bin K - 1 - i
            self.cache = (scale.to(device), shift.to(device), cols.to(device))
            self.key = key
        return self.cache

    def states(self, states: Tensor, cfg: TXLConfig, tools: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """(..., D) normalised states -> those of the reflected scene: what the cleaning makes of the reflected raw
        readings, clamped to [0, 1] as it clamps a reading beyond its dataset's range. `tools`: (scale, shift) of
        `tools()`, when the caller has them."""
        scale, shift = tools if tools is not None else self.tools(cfg, states.device)[:2]
        return torch.addcmul(shift, states, scale).clamp_(0.0, 1.0)

    def columns(self, cfg: TXLConfig, device) -> Tensor:
        """(C,) column order that turns per-head scores of the mirror image into this scene's (and back)."""
        return self.tools(cfg, device)[2]

    def bins(self, actions: Tensor, cfg: TXLConfig) -> Tensor:
        """(..., A) command bins -> the mirror image's (a mirrored joint's bin i becomes K - 1 - i)."""
        self.tools(cfg, actions.device)
        out = actions.clone()
        for j, sgn in enumerate(cfg.mirror_joint_signs):
            if sgn < 0:
                out[..., j] = cfg.action_nvec[j] - 1 - actions[..., j]
        return out


class ExpectedDecoder:
    """decode="expected": scores (B, C) -> the bins nearest to each joint's expected change, sum_k p_k deltas_k, plus
    the residual the last step's rounding left (error diffusion): over an episode the executed changes sum to the
    expected ones within half a bin, where argmax would round every step the same way. The gripper keeps its
    argmax. `carry` keeps what rounding left for the next step."""

    def __init__(self):
        self.residual: Tensor | None = None  # (B, 6) rad, this episode
        self.key: tuple | None = None
        self.deltas: Tensor | None = None  # (K,) rad per bin
        self.edges: Tensor | None = None  # (K - 1,) ascending midpoints

    def reset(self) -> None:
        self.residual = None

    def reset_lanes(self, lanes: Tensor) -> None:
        """Lanes (B,) bool start a new episode: no residual carries into it."""
        if self.residual is not None:
            self.residual = torch.where(lanes[:, None], 0.0, self.residual)

    @no_grad
    def propose(self, scores: Tensor, cfg: TXLConfig) -> tuple[Tensor, Tensor]:
        """-> (command bins (B, A), wanted joint-target changes (B, 6) rad)."""
        K, B = cfg.action_nvec[0], scores.size(0)
        key = (tuple(cfg.command_deltas), tuple(cfg.action_nvec), scores.device, scores.dtype)
        if self.key != key:
            if len(cfg.command_deltas) != K:
                raise ConfigError(f"policy.decode='expected' needs command_deltas of the {K} bins per joint, got "
                                  f"{len(cfg.command_deltas)} values (armdata pretrain fills them)")
            self.deltas = torch.tensor(cfg.command_deltas, dtype=scores.dtype, device=scores.device)
            self.edges = 0.5 * (self.deltas[1:] + self.deltas[:-1])
            # the argmax of the heads after the 6 joints (the gripper): their columns, as argmax_commands takes them
            self.rest = [(o, o + k) for o, k in zip(head_offsets(cfg.action_nvec)[6:], cfg.action_nvec[6:])]
            self.key = key
        p = torch.softmax(scores[:, :6 * K].reshape(B, 6, K), -1)  # (B, 6, K)
        want = p @ self.deltas  # (B, 6) rad
        if self.residual is not None and self.residual.shape == want.shape:
            want = want + self.residual
        out = torch.empty(B, len(cfg.action_nvec), dtype=torch.int64, device=scores.device)
        out[:, :6] = torch.bucketize(want, self.edges)
        for j, (a, b) in enumerate(self.rest, 6):  # the gripper's bin: its argmax
            out[:, j] = scores[:, a:b].argmax(-1)
        return out, want

    def carry(self, sent: Tensor, proposal: Tensor, want: Tensor) -> None:
        """What rounding left carries to the next step; a joint the shield overruled (sent != proposal) starts
        afresh."""
        if sent is proposal:  # nothing overruled (where(True, x, 0) is x)
            self.residual = want - self.deltas[sent[:, :6]]
            return
        kept = sent[:, :6] == proposal[:, :6]
        self.residual = torch.where(kept, want - self.deltas[sent[:, :6]], 0.0)


class CollisionShield:
    """policy.shield: states (B, D), factorised scores (B, C) -> command bins (B, A).

    The greedy command (the argmax, or the decoder's `proposal`), unless its joint targets bring the arm's capsules
    within shield_margin of an obstacle (or, with shield_unstick, lead back to one of the last shield_history joint
    targets). Then the most likely (sum of the joints' log-probabilities) of the candidates that keep the margin,
    taken in this order:
      1. of the k^6 commands made of each joint's k most likely bins (k = shield_topk; holding the joint replaces
         the k-th when it is not among them), one that leads to joint targets not among the last shield_history
         ones (so not holding still: a memoryless policy in an unchanged state would ask for the blocked command
         again, for ever);
      2. of the 6 K commands that move one joint by any bin and hold the others, likewise;
      3. of the k^6, any (holding still included);
      4. none keeps the margin: the k^6 command with the most room.
    With shield_escape = n, keeping the margin also asks that the arm can get away afterwards (`escape_room`): from
    the candidate's joint targets, one steady escape motion keeps the margin at each of the next n control steps,
    against the obstacles where their velocity takes them then (plus the lookahead). The escape motions are holding
    still and the largest command step on any mix of joints 1-3 (the arm) or on one wrist joint; they are candidates
    too (after the 6 K). A greedy command that cannot be escaped is replaced before no command can avoid the
    obstacle, not after. Where no candidate has an escape, the shield takes, of those that keep the margin now, the
    one with the most escape room (the ESCAPE_CHECKS most likely and the escape motions are checked).
    With one lane the search checks the k^6 likeliest first until they settle the choice (`quick_pick`): the same
    command as the full search over every candidate, which several lanes take.
    Joint targets are clipped to the joints' ranges, as the env clips them, so a command past a limit is checked
    (and counted as a revisit) where it really leaves the arm. The gripper keeps its greedy bin. The check is the
    policy's own: `kinematics.ArmCapsules` at the next joint targets against the obstacle spheres of its state."""

    def __init__(self, model: TransformerXL):
        self.model = model  # its ArmKinematics and SetEncoder read the state
        self.history: Tensor | None = None  # (B, h, 6) the last joint targets, this episode
        self.fresh: Tensor | None = None  # (B,) bool: lanes whose episode starts at the next call
        self.key: tuple | None = None

    def reset(self) -> None:
        self.history = self.fresh = None

    def reset_lanes(self, lanes: Tensor) -> None:
        """Lanes (B,) bool start a new episode at the next call while the others go on: their history is then
        their first joint targets alone (each of the h slots holds them), as a reset shield's would be."""
        if self.history is not None:
            self.fresh = lanes.clone() if self.fresh is None else self.fresh | lanes

    @no_grad
    def __call__(self, states: Tensor, logits: Tensor, cfg: TXLConfig, proposal: Tensor | None = None) -> Tensor:
        self.tools(states, cfg)
        q = self.model.kin.joint_angles(states)  # (B, 6) rad
        B = states.size(0)
        hist = self.history
        if hist is not None and hist.size(0) == B and self.fresh is not None:
            hist = torch.where(self.fresh[:, None, None], q[:, None], hist)
        self.fresh = None
        hist = q[:, None] if hist is None or hist.size(0) != B else torch.cat([hist, q[:, None]], 1)
        self.history = hist = hist[:, -cfg.shield_history:]  # (B, h, 6), now included
        return self.choose(states, logits, q, hist, cfg, proposal)

    def tools(self, states: Tensor, cfg: TXLConfig) -> None:
        """The shield's constants for states' device and dtype, checked and built once per setting."""
        k, K, dev = cfg.shield_topk, cfg.action_nvec[0] if cfg.action_nvec else 0, states.device
        key = (k, tuple(cfg.command_deltas), cfg.shield_lookahead, cfg.shield_escape, cfg.control_period, dev,
               states.dtype)
        if self.key == key:
            return
        cfg.check_shield()
        self.capsules = ArmCapsules(self.model.kin, cfg.kin_arm).to(dev)
        self.deltas = torch.tensor(cfg.command_deltas, dtype=states.dtype, device=dev)
        # the env clips joint targets to the joints' ranges: a command past a limit moves nothing there
        from armdata.sim.scene import JOINT_RANGE_DEG

        self.joint_range = torch.tensor(JOINT_RANGE_DEG, dtype=states.dtype, device=dev).deg2rad().T  # (2, 6)
        self.combos = torch.cartesian_prod(*[torch.arange(k, device=dev)] * 6)  # (M, 6) ranks
        single = torch.full((6 * K, 6), K // 2, device=dev)  # (S, 6): one joint moves by any bin
        single[torch.arange(6 * K), torch.arange(6 * K) // K] = torch.arange(6 * K, device=dev) % K
        self.singles = single
        n = int(math.ceil(cfg.shield_lookahead / SHIELD_STEP - 1e-9))  # moving obstacles: checked at n + 1 times
        self.times = torch.linspace(0.0, cfg.shield_lookahead, n + 1, dtype=states.dtype, device=dev)  # (T,) s
        # the escape motions: holding, then the largest step (bin 0 or K - 1) on a mix of joints 1-3 or one wrist joint
        mix = torch.cartesian_prod(*[torch.tensor([K // 2, 0, K - 1])] * 3)  # (27, 3), holding first
        wrist = torch.full((6, 3), K // 2)
        wrist[torch.arange(6), torch.arange(6) // 2] = torch.tensor([0, K - 1] * 3)
        hold3 = torch.full((27, 3), K // 2)
        flee = torch.cat([torch.cat([mix, hold3], 1), torch.cat([hold3[:6], wrist], 1)])  # (33, 6)
        self.flees = flee[1:].to(dev)  # (E, 6) bins, holding left out (the k^6 hold already)
        self.flee_steps = self.deltas[self.flees]  # (E, 6) rad per control step
        steps = torch.arange(1, cfg.shield_escape + 1, dtype=states.dtype, device=dev)  # (n,)
        self.escape_steps = steps
        self.escape_times = (steps[:, None] * cfg.control_period + self.times).flatten()  # (n T,) s after the command
        self.key = key

    def spheres(self, states: Tensor, cfg: TXLConfig) -> tuple[Tensor, Tensor, Tensor | None]:
        """The state's obstacles now: centres (B, N, 3) m, radii (B, N) m (0: an empty slot) and velocities (B, N, 3)
        m/s (None for a set without them), of radius shield_radius where the set has no r (an element at the origin
        is an empty slot). One lane keeps only its obstacles: the checks skip its empty slots."""
        centres, radii = self.model.sets.spheres(states)  # (B, N, 3), (B, N) or None
        if radii is None:
            radii = (centres.abs().amax(-1) > 1e-4).to(centres.dtype) * cfg.shield_radius
        v = self.model.sets.velocities(states)
        if radii.size(0) == 1 and bool((radii > 0).any()):
            keep = radii[0] > 0
            centres, radii, v = centres[:, keep], radii[:, keep], None if v is None else v[:, keep]
        return centres, radii, v

    @staticmethod
    def at_times(spheres: tuple[Tensor, Tensor, Tensor | None], times: Tensor) -> tuple[Tensor, Tensor]:
        """`spheres`' obstacles where their velocities take them at times (T,) s: centres (B, T N, 3) m and radii
        (B, T N) m."""
        centres, radii, v = spheres
        ahead = centres.unsqueeze(-3) + times[:, None, None] * v.unsqueeze(-3)  # (B, T, N, 3)
        B, N = radii.shape
        return ahead.flatten(-3, -2), radii.unsqueeze(-2).expand(B, len(times), N).flatten(-2)

    def obstacles(self, spheres: tuple[Tensor, Tensor, Tensor | None], cfg: TXLConfig) -> tuple[Tensor, Tensor]:
        """The spheres to keep clear of now: centres (B, N', 3) m and radii (B, N') m, `spheres` where they are and,
        with shield_lookahead, also where their velocities take them at most SHIELD_STEP s apart, up to that far."""
        return self.at_times(spheres, self.times) if cfg.shield_lookahead > 0 else spheres[:2]

    def escape_spheres(self, spheres: tuple[Tensor, Tensor, Tensor | None]) -> tuple[Tensor, Tensor]:
        """The obstacles at each escape step's times: centres (B, n, T N, 3) m and radii (B, n, T N) m."""
        ahead, radii = self.at_times(spheres, self.escape_times)  # (B, n T N, 3), (B, n T N)
        B, n = ahead.size(0), len(self.escape_steps)
        return ahead.view(B, n, -1, 3), radii.view(B, n, -1)

    def holding_room(self, targets: Tensor, ahead: Tensor, radii: Tensor) -> Tensor:
        """Candidate joint targets (B, P, 6) held still -> their smallest room (B, P) m over every escape step."""
        B, P = targets.shape[:2]
        return self.capsules(targets, ahead.view(B, 1, -1, 3).expand(-1, P, -1, -1),
                             radii.view(B, 1, -1).expand(-1, P, -1))

    def escape_room(self, targets: Tensor, escape: tuple[Tensor, Tensor], margin: float,
                    hold: Tensor | None = None) -> Tensor:
        """Candidate joint targets (B, P, 6) -> their escape room (B, P) m: over the escape motions, the largest of
        the smallest room along the motion, each of its n steps checked against the obstacles at that step's times
        (m control periods after the command, plus the lookahead's; `escape_spheres`). Holding still is checked
        first (or given: `holding_room`); a candidate that keeps the margin holding is not checked further (its
        room is holding's)."""
        ahead, radii = escape
        if hold is None:
            hold = self.holding_room(targets, ahead, radii)  # (B, P)
        lane, cand = torch.nonzero(hold < margin, as_tuple=True)  # (R,) each: not escaped by holding
        if not len(lane):
            return hold
        E = len(self.flees)
        lo, hi = self.joint_range
        moved = torch.clamp(targets[lane, cand][:, None, None] + self.escape_steps[:, None]
                            * self.flee_steps[:, None], lo, hi)  # (R, E, n, 6)
        room = self.capsules(moved, ahead[lane][:, None].expand(-1, E, -1, -1, -1),
                             radii[lane][:, None].expand(-1, E, -1, -1))  # (R, E, n)
        out = hold.clone()
        out[lane, cand] = torch.maximum(hold[lane, cand], room.amin(-1).amax(-1))
        return out

    def first_escape(self, lane: int, escape: tuple[Tensor, Tensor], nxt: Tensor, order: Tensor, margin: float
                     ) -> tuple[int | None, Tensor]:
        """Lane's candidates `order` (R,) (indices into nxt (B, M', 6), most wanted first, all keeping the margin
        now) -> (the first with an escape or None, the escape rooms checked (R,); past the first, holding's). Holding
        is checked for all at once; the escape motions only for those before the first that holding escapes, four
        at a time."""
        mine = (escape[0][lane:lane + 1], escape[1][lane:lane + 1])
        hold = self.holding_room(nxt[lane:lane + 1, order], *mine)[0]  # (R,)
        held = torch.nonzero(hold >= margin).flatten()
        first = int(held[0]) if len(held) else len(order)
        rooms = hold.clone()
        for i in range(0, first, 4):
            j = min(i + 4, first)
            room = self.escape_room(nxt[lane:lane + 1, order[i:j]], mine, margin, hold[None, i:j])[0]  # (j - i,)
            good = torch.nonzero(room >= margin).flatten()
            if len(good):
                return int(order[i + int(good[0])]), rooms
            rooms[i:j] = room
        return (int(order[first]) if first < len(order) else None), rooms

    def escaped(self, lane: int, escape: tuple[Tensor, Tensor], nxt: Tensor, order: Tensor, margin: float) -> int:
        """The first of `order` with an escape (`first_escape`); else the one with the most escape room."""
        pick, rooms = self.first_escape(lane, escape, nxt, order, margin)
        return pick if pick is not None else int(order[rooms.argmax()])

    def checked(self, nxt: Tensor, centres: Tensor, radii: Tensor, revisits, idx: Tensor | None = None
                ) -> tuple[Tensor, Tensor]:
        """Candidates idx (c,) of nxt (B, M', 6) (all without idx) -> their room (B, c) m now against the obstacles
        (B, N', 3), (B, N') and whether they are fresh (B, c)."""
        sub = nxt if idx is None else nxt[:, idx]  # (B, c, 6)
        T6 = self.model.kin.transforms(sub)
        c = sub.size(1)
        room = self.capsules(sub, centres.unsqueeze(1).expand(-1, c, -1, -1), radii.unsqueeze(1).expand(-1, c, -1),
                             T6)
        return room, ~revisits(sub, T6[-1])

    def quick_pick(self, escape: tuple[Tensor, Tensor] | None, nxt: Tensor, score: Tensor, M: int, centres: Tensor,
                   radii: Tensor, revisits, margin: float) -> tuple[int | None, tuple[Tensor, Tensor] | None]:
        """One lane: what the full search picks, found by checking the k^6 (the first M of nxt (1, M', 6)) likeliest
        first, 64 at a time: the first that keeps the margin and is fresh (with shield_escape, the first of those
        the arm can escape after; past ESCAPE_CHECKS of them, the escape motions, then the most escape room).
        -> (the pick, None), or where the k^6 do not settle it, (None, every candidate's room and freshness (1, M')
        each) for the full search."""
        n = nxt.size(1)
        order = torch.argsort(-score[0, :M], stable=True)  # (M,) likeliest first, ties by index
        room_all = torch.empty(n, dtype=nxt.dtype, device=nxt.device)
        fresh_all = torch.empty(n, dtype=torch.bool, device=nxt.device)
        seen, rooms, count = [], [], 0
        for i in range(0, M, 64):
            idx = order[i:i + 64]
            room, fresh = (x[0] for x in self.checked(nxt, centres, radii, revisits, idx))
            room_all[idx], fresh_all[idx] = room, fresh
            good = idx[(room >= margin) & fresh]
            if escape is None:
                if len(good):
                    return int(good[0]), None
                continue
            good = good[:ESCAPE_CHECKS - count]
            if len(good):
                pick, r = self.first_escape(0, escape, nxt, good, margin)
                if pick is not None:
                    return pick, None
                seen.append(good)
                rooms.append(r)
                count += len(good)
            if count >= ESCAPE_CHECKS:
                flees = self.ok_flees(nxt, score, centres, radii, revisits, margin)
                pick, r = self.first_escape(0, escape, nxt, flees, margin)
                if pick is not None:
                    return pick, None
                every = torch.cat([*seen, flees])
                return int(every[torch.cat([*rooms, r]).argmax()]), None
        rest = torch.arange(M, n, device=nxt.device)
        room_all[rest], fresh_all[rest] = (x[0] for x in self.checked(nxt, centres, radii, revisits, rest))
        return None, (room_all[None], fresh_all[None])

    def ok_flees(self, nxt: Tensor, score: Tensor, centres: Tensor, radii: Tensor, revisits, margin: float) -> Tensor:
        """One lane: the escape-motion candidates (the last E of nxt (1, M', 6)) that keep the margin, fresh ones
        first, then likeliest first (their place in the escape check's order)."""
        n, E = nxt.size(1), len(self.flees)
        idx = torch.arange(n - E, n, device=nxt.device)
        room, fresh = (x[0] for x in self.checked(nxt, centres, radii, revisits, idx))
        ok = room >= margin
        return by_rank_then_score(idx[ok], torch.where(fresh[ok], 0, 1), score[0, idx[ok]])

    def targets_after(self, q: Tensor, bins: Tensor) -> Tensor:
        """Joint targets q (..., 6) rad and joint bins (..., 6) -> the next joint targets, clipped to the joints'
        ranges as the env clips them."""
        lo, hi = self.joint_range
        return torch.clamp(q + self.deltas[bins], lo, hi)

    def choose(self, states: Tensor, logits: Tensor, q: Tensor, hist: Tensor, cfg: TXLConfig,
               proposal: Tensor | None = None) -> Tensor:
        """The rule for states (B, D), logits (B, C), their joint targets q (B, 6) and the last joint targets hist
        (B, h, 6) (q included) -> command bins (B, A)."""
        model, dev = self.model, states.device
        margin, unstick = cfg.shield_margin, cfg.shield_unstick
        k, K, B = cfg.shield_topk, cfg.action_nvec[0], states.size(0)
        greedy = argmax_commands(logits, cfg.action_nvec) if proposal is None else proposal  # (B, A)

        def revisits(targets: Tensor, T6: Tensor) -> Tensor:  # (B, n, 6) -> (B, n): one of the last again
            # (the bins are discrete: a revisited target is equal up to rounding); T6: the targets' flange frames
            back = ((targets.unsqueeze(2) - hist.unsqueeze(1)).abs().amax(-1) < 1e-5).any(-1)
            if cfg.shield_fresh > 0:  # or the TCP back near where one of them had it
                tcp = model.kin.flange_tcp(T6)  # (B, n, 3)
                near = (tcp.unsqueeze(2) - model.kin.tcp(hist).unsqueeze(1)).norm(dim=-1)
                back |= (near < cfg.shield_fresh).any(-1)
            return back

        now = self.spheres(states, cfg)
        centres, radii = self.obstacles(now, cfg)  # (B, N', 3), (B, N')
        escape = self.escape_spheres(now) if cfg.shield_escape > 0 else None  # built once a decision
        then = self.targets_after(q, greedy[:, :6])  # (B, 6)
        T_then = model.kin.transforms(then)  # posed once, for the capsules and the TCP
        passes = self.capsules(then, centres, radii, T_then) >= margin  # (B,)
        if unstick:  # going back to a recent target (holding still included) is a stall
            passes &= ~revisits(then.unsqueeze(1), T_then[-1].unsqueeze(1))[:, 0]
        if escape is not None and bool(passes.any()):
            passes &= self.escape_room(then.unsqueeze(1), escape, margin)[:, 0] >= margin
        if bool(passes.all()):
            return greedy  # the usual case: one check, not k^6 + 6 K
        lp = torch.log_softmax(logits[:, :6 * K].view(B, 6, K), -1)  # (B, 6, K)
        top_bin = lp.topk(k, -1).indices  # (B, 6, k), most likely first
        held = (top_bin == K // 2).any(-1)  # (B, 6)
        top_bin[..., -1] = torch.where(held, top_bin[..., -1], K // 2)
        joint = torch.arange(6, device=dev)
        M = len(self.combos)
        moves = [top_bin[:, joint, self.combos], self.singles.expand(B, -1, -1)]
        if escape is not None:
            moves.append(self.flees.expand(B, -1, -1))
        bins = torch.cat(moves, 1)  # (B, M', 6): M' = M + S [+ E]
        score = lp.gather(-1, bins.transpose(1, 2)).sum(1)  # (B, M')
        nxt = self.targets_after(q.unsqueeze(1), bins)  # (B, M', 6)
        n = bins.size(1)
        checked = None
        if B == 1:  # one lane: the k^6 likeliest first, until they settle what the full search would pick
            pick, checked = self.quick_pick(escape, nxt, score, M, centres, radii, revisits, margin)
            if pick is not None:
                return torch.cat([bins[:, pick], greedy[:, 6:]], dim=-1)
        room, fresh = checked if checked is not None else self.checked(nxt, centres, radii, revisits)  # (B, M')
        ok = room >= margin
        top = torch.arange(n, device=dev) < M
        tiers = torch.stack([ok & fresh & top, ok & fresh & ~top, ok & top], 1)  # (B, 3, M + S)
        first = tiers.any(-1).float().argmax(-1)  # (B,) the first tier with a candidate
        pick = tiers[torch.arange(B), first]  # (B, M + S)
        best = torch.where(pick.any(-1), torch.where(pick, score, -torch.inf).argmax(-1),
                           torch.where(top | (escape is not None), room, -torch.inf).argmax(-1))
        if escape is not None:  # of those keeping the margin now, in the tiers' order, the first with an escape
            rank = torch.where(tiers.any(1), tiers.float().argmax(1), len(tiers[0]))  # (B, M') its tier
            flee = torch.arange(n, device=dev) >= n - len(self.flees)
            best = best.clone()
            for b in torch.nonzero(~passes & ok.any(-1)).flatten().tolist():
                cand = torch.nonzero(ok[b]).flatten()
                order = by_rank_then_score(cand, rank[b, cand], score[b, cand])
                order = torch.cat([order[~flee[order]][:ESCAPE_CHECKS], order[flee[order]]])
                best[b] = self.escaped(b, escape, nxt, order, margin)
        # a lane whose greedy command passed keeps it
        chosen = torch.where(passes[:, None], greedy[:, :6], bins[torch.arange(B), best])  # (B, 6)
        return torch.cat([chosen, greedy[:, 6:]], dim=-1)
