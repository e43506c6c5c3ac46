"""The collision shield's escape check against moving obstacles (policy.shield_escape): a command keeps the margin
only if, from its joint targets, one steady escape motion keeps it over the next control steps."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from policy_helpers import tiny_policy_config
from test_txl_shield import DELTAS, HIGH, LOW, _next
from test_txl_shield_moving import MOVING, NAMES, Q, _approaching, _logits, _policy, _room, _room_at, _state

from armdata.errors import ConfigError
from policies.txl import TXLPolicy
from policies.txl.acting import SHIELD_STEP
from policies.txl.heads import argmax_commands

PERIOD = 0.1  # s per command, as the datasets record at 10 Hz


def _escaping(**kw):
    return _policy(shield_escape=3, control_period=PERIOD, **kw)


def _rooms_along(policy, targets: np.ndarray, centre: np.ndarray, v: np.ndarray) -> float:
    """Room of one steady motion, plainly: the smallest over its steps of the room at each step's joint targets
    against the obstacle at that step's times (m periods after the command, plus the lookahead's)."""
    cfg = policy.config
    la = cfg.shield_lookahead
    times = np.linspace(0.0, la, int(np.ceil(la / SHIELD_STEP - 1e-9)) + 1) if la > 0 else np.zeros(1)
    rooms = []
    for m, q in enumerate(targets, 1):
        qt = torch.as_tensor(q, dtype=torch.float32)
        rooms += [_room_at(policy, qt, [centre + (m * PERIOD + t) * v]) for t in times]
    return min(rooms)


def _escape_room_plainly(policy, q1: np.ndarray, centre: np.ndarray, v: np.ndarray) -> float:
    """The documented escape room, by enumeration: holding still, the largest step on any mix of joints 1-3, or on
    one wrist joint; the best motion's smallest room over shield_escape steps."""
    a = max(abs(x) for x in DELTAS)
    motions = [np.array([*mix, 0.0, 0.0, 0.0]) for mix in itertools.product((0.0, -a, a), repeat=3)]
    for j in range(3, 6):
        for s in (-a, a):
            d = np.zeros(6)
            d[j] = s
            motions.append(d)
    n = policy.config.shield_escape
    best = -np.inf
    for d in motions:
        targets = [np.clip(q1 + m * d, LOW, HIGH) for m in range(1, n + 1)]
        best = max(best, _rooms_along(policy, np.array(targets), centre, v))
    return best


@pytest.mark.parametrize("speed", [0.15, 0.6])
def test_escape_room_is_the_best_steady_motion_of_the_documented_set(speed):
    """escape_room against a plain enumeration of the motions its doc names, for a slow obstacle (holding escapes
    or a motion does) and a fast one (none does)."""
    greedy, centre, v = _approaching(speed)
    policy = _escaping(shield_lookahead=0.1)
    state = _state(Q, [(*centre, *v)])
    q1 = _next(Q, greedy[0, :6].numpy())
    shield = policy.collision_shield
    shield.tools(state, policy.config)
    escape = shield.escape_spheres(shield.spheres(state, policy.config))
    got = float(shield.escape_room(torch.tensor(q1, dtype=torch.float32)[None, None], escape,
                                   policy.config.shield_margin)[0, 0])
    want = _escape_room_plainly(policy, q1, centre, v)
    if want >= policy.config.shield_margin:  # escaped: the room of the first motion that escapes may be returned
        assert got >= policy.config.shield_margin
    else:
        assert got == pytest.approx(want, abs=1e-4)


def test_a_command_the_arm_can_flee_after_stands_where_a_long_lookahead_refuses_it():
    """The obstacle closes 1.5 cm per control step on the greedy target, 3 cm of room now: held still there, the arm
    is hit within 0.4 s, so a lookahead of 0.4 s refuses the command. The arm can back away faster than that, so
    with the escape check (3 steps) the greedy command stands."""
    greedy, centre, v = _approaching(0.15)
    state = _state(Q, [(*centre, *v)])
    long_look = _policy(shield_lookahead=0.4)
    assert not torch.equal(long_look.collision_shield(state, _logits(), long_look.config), greedy)
    escaping = _escaping(shield_lookahead=0.1)
    assert torch.equal(escaping.collision_shield(state, _logits(), escaping.config), greedy)


def test_a_command_that_cannot_be_escaped_is_replaced_before_no_command_keeps_the_margin():
    """The obstacle closes 6 cm per step, faster than the arm can move: the greedy target keeps the margin over the
    next 0.1 s (so without the escape check it stands) but no motion gets the arm away after it. The shield takes
    a command that keeps the margin now and has more escape room than the greedy one."""
    greedy, centre, v = _approaching(0.6)
    centre = centre - 0.04 * v / np.linalg.norm(v)  # 7 cm of room: 1 cm after the first 0.1 s
    state = _state(Q, [(*centre, *v)])
    plain = _policy(shield_lookahead=0.1)
    assert torch.equal(plain.collision_shield(state, _logits(), plain.config), greedy)
    policy = _escaping(shield_lookahead=0.1)
    chosen = policy.collision_shield(state, _logits(), policy.config)
    assert not torch.equal(chosen, greedy) and chosen[0, 6] == greedy[0, 6]
    q_greedy, q_chosen = (_next(Q, c[0, :6].numpy()) for c in (greedy, chosen))
    assert _escape_room_plainly(policy, q_greedy, centre, v) < policy.config.shield_margin
    assert _escape_room_plainly(policy, q_chosen, centre, v) > _escape_room_plainly(policy, q_greedy, centre, v)
    assert _room(policy, chosen[:, :6], [centre]) >= policy.config.shield_margin
    assert _room(policy, chosen[:, :6], [centre + 0.1 * v]) >= policy.config.shield_margin


def test_far_obstacles_leave_the_greedy_command_alone():
    policy = _escaping(shield_lookahead=0.3)
    state = _state(Q, [(1.5, 1.5, 0.5, 0.0, -0.3, 0.0)])
    greedy = argmax_commands(_logits(), policy.config.action_nvec)
    assert torch.equal(policy.collision_shield(state, _logits(), policy.config), greedy)


def test_escape_steps_and_the_control_period_are_checked_and_named():
    for bad in (-1, 21, 1.5, True):
        with pytest.raises(ConfigError, match="shield_escape"):
            tiny_policy_config(state_dim=len(NAMES), **{**MOVING, "shield_escape": bad, "control_period": PERIOD})
    with pytest.raises(ConfigError, match="control_period"):  # a folder saved before it has 0
        TXLPolicy(tiny_policy_config(state_dim=len(NAMES), **{**MOVING, "shield_escape": 3}))


def test_the_escape_motions_are_candidates_when_the_policy_wants_to_hold():
    """The policy all but holds (its likeliest bins per joint move by at most 0.003 rad) while an obstacle comes at
    0.6 m/s: only the largest steps on two joints at once get away, and the shield takes one (an escape motion:
    not among the k^6, nor a one-joint move)."""
    greedy, centre, v = _approaching(0.6)
    torch.manual_seed(2)
    holding = torch.randn(1, 6 * 11 + 2) * 0.1
    for j in range(6):
        holding[0, j * 11 + 4: j * 11 + 7] += torch.tensor([3.0, 5.0, 3.0])
    policy = _escaping(shield_lookahead=0.1)
    state = _state(Q, [(*centre, *v)])
    chosen = policy.collision_shield(state, holding, policy.config)[0, :6].numpy()
    moved = chosen != 5
    assert moved.sum() >= 2 and set(chosen[moved]) <= {0, 10}, chosen
    assert _escape_room_plainly(policy, _next(Q, chosen), centre, v) >= policy.config.shield_margin


@pytest.mark.parametrize("escape", [0, 3])
def test_one_lane_chooses_as_the_full_search_over_many_lanes(escape):
    """A single lane takes a shortcut (the k^6 checked likeliest first, a chunk at a time, until they settle the
    choice); several lanes run the full search. Both pick the same command, lane by lane, over scenes where the
    shield steps in: an obstacle at four speeds and three distances coming at the greedy target, the policy's
    scores perturbed in each."""
    policy = _policy(shield_lookahead=0.2, shield_escape=escape, control_period=PERIOD, shield_unstick=True,
                     shield_fresh=0.01)
    g = torch.Generator().manual_seed(0)
    states, logits = [], []
    for speed in (0.15, 0.3, 0.45, 0.6):
        for back in (0.0, 0.03, 0.06):
            _, centre, v = _approaching(speed)
            states.append(_state(Q, [(*(centre - back * v / np.linalg.norm(v)), *v)]))
            logits.append(_logits() + 0.5 * torch.randn(1, 6 * 11 + 2, generator=g))
    states, logits = torch.cat(states), torch.cat(logits)
    policy.collision_shield.reset()
    together = policy.collision_shield(states, logits, policy.config)
    alone = []
    for b in range(len(states)):
        policy.collision_shield.reset()
        alone.append(policy.collision_shield(states[b:b + 1], logits[b:b + 1], policy.config))
    greedy = argmax_commands(logits, policy.config.action_nvec)
    assert (together != greedy).any(-1).sum() >= 6  # the shield stepped in on half the lanes or more
    assert torch.equal(torch.cat(alone), together)
