"""The collision shield against moving obstacles (DynamicObstacles' state: x, y, z, vx, vy, vz per slot, one radius
for all): policy.shield_radius and policy.shield_lookahead."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_helpers import tiny_policy_config
from test_txl_kinematics import NAMES as STILL_NAMES
from test_txl_kinematics import _config as still_config
from test_txl_shield import DELTAS, _next

from armdata.errors import ConfigError
from policies.txl import TXLPolicy
from policies.txl.acting import SHIELD_STEP
from policies.txl.configuration_txl import set_index_from_names
from policies.txl.heads import argmax_commands
from policies.txl.kinematics import ArmCapsules

# the channel names DynamicObstaclesTask writes: joint targets, goal, three obstacle slots with velocities
NAMES = ([f"joint_cmd.j{k}" for k in range(1, 7)] + [f"goal_pos.{a}" for a in "xyz"]
         + [f"obstacle{k}.{a}" for k in range(3) for a in ("x", "y", "z", "vx", "vy", "vz")])
RANGE = [[-3.0, 3.0]] * 6 + [[-1.0, 1.0]] * 3 + [[-1.0, 1.0]] * 18
RADIUS = 0.06
MOVING = dict(set_inputs=["obstacle"], set_dim=16, set_index=set_index_from_names(["obstacle"], NAMES),
              set_fields=["x", "y", "z", "vx", "vy", "vz"], kinematics=True, kin_arm="spherical_wrist",
              kin_joint_index=list(range(6)), state_range=RANGE, shield=True, command_deltas=DELTAS,
              shield_margin=0.01, shield_topk=3, shield_radius=RADIUS)
Q = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])


def _policy(**kw) -> TXLPolicy:
    torch.manual_seed(1)
    return TXLPolicy(tiny_policy_config(state_dim=len(NAMES), **{**MOVING, **kw})).eval()


def _state(q: np.ndarray, obstacles: list[tuple]) -> torch.Tensor:
    """Joint targets and up to three obstacles (x, y, z, vx, vy, vz); the other slots empty (zeros), as the env
    writes them -> the normalised state (1, D)."""
    raw = np.zeros(len(NAMES))
    raw[:6], raw[6:9] = q, (0.5, 0.0, 0.3)
    for k, o in enumerate(obstacles):
        raw[9 + 6 * k: 15 + 6 * k] = o
    lo, hi = np.array(RANGE).T
    return torch.tensor((raw - lo) / (hi - lo), dtype=torch.float32)[None]


def _logits() -> torch.Tensor:
    """Joints 2 and 3 strongly one way (the TCP moves a few cm), the others unsure."""
    torch.manual_seed(1)
    logits = torch.randn(1, 6 * 11 + 2) * 0.1
    for j in (1, 2):
        logits[0, j * 11] += 5.0
    return logits


def _room(policy: TXLPolicy, bins: torch.Tensor, centres: list[np.ndarray]) -> float:
    """Room (m) at the joint targets that bins (1, 6) lead to, against spheres of RADIUS at `centres`."""
    return _room_at(policy, torch.as_tensor(_next(Q, bins[0].numpy()), dtype=torch.float32), centres)


def _room_at(policy: TXLPolicy, q: torch.Tensor, centres: list[np.ndarray]) -> float:
    """Room (m) at joint targets q (6,) rad against spheres of RADIUS at `centres`."""
    c = torch.tensor(np.array(centres), dtype=torch.float32)
    return float(ArmCapsules(policy.model.kin, "spherical_wrist")(q, c, torch.full((len(c),), RADIUS)))


def _approaching(speed: float):
    """An obstacle ahead of where the greedy command takes the TCP, with 3 cm of room from the arm there, moving at
    `speed` m/s straight back along the TCP's motion (towards it)."""
    policy = _policy()
    greedy = argmax_commands(_logits(), policy.config.action_nvec)
    now, then = (policy.model.kin(_state(q, []))[0, -1].numpy() for q in (Q, _next(Q, greedy[0, :6].numpy())))
    u = (then - now) / np.linalg.norm(then - now)
    lo, hi = 0.0, 0.5  # m from the TCP target: room there grows with it; bisect for 3 cm
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _room(policy, greedy[:, :6], [then + mid * u]) < 0.03 else (lo, mid)
    return greedy, then + hi * u, -speed * u


@pytest.mark.parametrize("speed, replaced", [(0.3, True), (-0.3, False)])
def test_lookahead_replaces_a_command_that_an_obstacle_is_moving_into(speed, replaced):
    """The obstacle has room now: without lookahead the greedy command stands. Coming at 0.3 m/s it closes 6 cm in
    0.2 s: with shield_lookahead=0.2 the shield chooses a command that keeps the margin from it at every checked
    time. Moving away (or empty slots, the two others here, which sit at the origin) changes nothing."""
    greedy, centre, v = _approaching(speed)
    state = _state(Q, [(*centre, *v)])
    still = _policy()
    assert torch.equal(still.collision_shield(state, _logits(), still.config), greedy)
    ahead = _policy(shield_lookahead=0.2)
    chosen = ahead.collision_shield(state, _logits(), ahead.config)
    assert chosen[0, 6] == greedy[0, 6]
    assert torch.equal(chosen, greedy) is not replaced
    times = np.linspace(0.0, 0.2, int(np.ceil(0.2 / SHIELD_STEP)) + 1)
    rooms = [_room(ahead, chosen[:, :6], [centre + t * v]) for t in times]
    assert min(rooms) >= ahead.config.shield_margin, rooms
    if replaced:
        assert _room(ahead, greedy[:, :6], [centre + 0.2 * v]) < 0.0  # the greedy target is hit by then


def test_the_obstacle_radius_and_the_velocities_are_required_and_named():
    no_r = {k: v for k, v in MOVING.items() if k != "shield_radius"}
    with pytest.raises(ConfigError, match="shield_radius"):
        TXLPolicy(tiny_policy_config(state_dim=len(NAMES), **no_r))
    with pytest.raises(ConfigError, match="shield_radius"):
        tiny_policy_config(state_dim=len(NAMES), **{**MOVING, "shield_radius": -0.1})
    with pytest.raises(ConfigError, match="shield_lookahead"):
        tiny_policy_config(state_dim=len(NAMES), **{**MOVING, "shield_lookahead": 5.0})


@pytest.mark.parametrize("field, value", [("shield_lookahead", 0.2), ("shield_escape", 3)])
def test_the_moving_obstacle_checks_need_velocities_and_say_so(field, value):
    still = [f"obstacle{k}.{a}" for k in range(3) for a in "xyz"]
    names = NAMES[:9] + still
    with pytest.raises(ConfigError, match=f"{field}={value} needs an obstacle set with fields vx, vy, vz"):
        TXLPolicy(tiny_policy_config(
            state_dim=len(names), **{**MOVING, "set_index": set_index_from_names(["obstacle"], names),
                                     "set_fields": ["x", "y", "z"], "state_range": RANGE[:18], field: value,
                                     "control_period": 0.1}))


def test_a_set_without_velocities_has_none_and_one_with_them_reads_them_in_m_per_s():
    assert TXLPolicy(still_config()).model.sets.velocities(torch.rand(2, len(STILL_NAMES))) is None
    _, centre, v = _approaching(0.3)
    got = _policy().model.sets.velocities(_state(Q, [(*centre, *v)]))[0]  # (3 slots, 3)
    np.testing.assert_allclose(got[0].numpy(), v, atol=1e-6)
    assert float(got[1:].abs().max()) < 1e-6  # the empty slots
