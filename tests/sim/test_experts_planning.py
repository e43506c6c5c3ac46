"""Planning experts (path_planning, dynamic_obstacles) and their helpers: honest success, determinism, exact
clearances, a correct space-time search, and the task-sampler invariants the planners rely on."""

import mujoco
import numpy as np
import pytest

from armdata.config import EnvConfig, task_config
from armdata.envs import make_env
from armdata.experts import make_expert
from armdata.experts import path_planning as pp
from armdata.experts.ik import IKSolver
from armdata.experts.planning import (
    ArmGeometry,
    Pursuit,
    SegmentObstacles,
    SpaceTimePlanner,
    ValidityChecker,
    clearance_retime,
    detour_paths,
    detour_points,
    plan_rrt_connect,
)
from armdata.rollout import run_expert_episode

PLANNING_TASKS = ("path_planning", "dynamic_obstacles")


@pytest.mark.parametrize("task", PLANNING_TASKS)
def test_expert_reaches_the_goal_without_touching_obstacles(task):
    cfg = EnvConfig(task=task_config(task))
    env = make_env(cfg)
    expert = make_expert(env)
    for seed in range(3):
        env.reset(seed=seed)
        expert.reset()
        assert expert.planned, seed
        while True:
            _, _, terminated, truncated, info = env.step(expert.act())
            assert not info["contacts"]["obstacle"], (seed, env.step_count)
            if terminated or truncated:
                break
        assert info["is_success"] and terminated, (seed, info["reason"])
        assert info["distance"] <= cfg.task.goal_tolerance


@pytest.mark.parametrize("task", PLANNING_TASKS)
def test_same_seed_gives_the_same_actions_whatever_ran_before(task):
    cfg = EnvConfig(task=task_config(task))
    a = run_expert_episode(cfg, 5)
    env = make_env(cfg)  # a second env that plans another episode first (OMPL's RNG is process-wide)
    run_expert_episode(cfg, 6, env=env)
    b = run_expert_episode(cfg, 5, env=env)
    assert a.action.tobytes() == b.action.tobytes()
    assert a.qpos.tobytes() == b.qpos.tobytes()


@pytest.mark.parametrize("task", PLANNING_TASKS)
def test_episode_without_a_plan_is_reported_failed(task):
    # far too little time to reach the goal: the expert must not be credited
    cfg = EnvConfig(task=task_config(task, max_seconds=0.5, time_threshold_s=0.4))
    ep = run_expert_episode(cfg, 0)
    assert not ep.success and not ep.success_flags.any()


def test_planned_commands_never_exceed_the_largest_bin():
    cfg = EnvConfig(task=task_config("path_planning"))
    env = make_env(cfg)
    expert = make_expert(env)
    env.reset(seed=1)
    expert.reset()
    steps = np.abs(np.diff(expert.plan, axis=0)).max(axis=1)
    assert steps.max() <= expert.max_step + 1e-9 < cfg.actions.max_delta


def test_checker_clearance_matches_exact_geom_distances():
    env = make_env(EnvConfig(task=task_config("dynamic_obstacles")))
    env.reset(seed=0)
    p, task = env.physics, env.task
    geo = ArmGeometry(p)
    r = float(p.model.geom_size[p.obstacle_geoms[0], 0])
    checker = ValidityChecker(p, 0.03, n_spheres=3, n_capsules=3, max_radius=r + 0.01)
    rng = np.random.default_rng(0)
    qs = np.clip(task.start_q + rng.normal(0.0, 0.4, (60, 6)), p.joint_low, p.joint_high)
    s = np.linspace(0.0, 1.0, 400)[:, None]
    for kind in ("spheres", "capsules"):
        if kind == "spheres":
            checker.set_obstacles(centres=task.obstacle_positions(0.7), radii=r)
        else:
            checker.set_obstacles(seg_a=task.seg_a, seg_b=task.seg_b, seg_radii=r)
        compared = 0
        for q in qs:
            hit, clear = checker.probe(q)
            if hit:
                continue
            C, R = geo.poses(q)
            pts = task.obstacle_positions(0.7) if kind == "spheres" else np.concatenate(
                [a + s * (b - a) for a, b in zip(task.seg_a, task.seg_b)])
            exact = (geo.distance(pts[None], C[0][:, None], R[0][:, None]) - r).min()
            if 0.0 < exact < checker.obstacle_margin - 1e-3:
                assert clear == pytest.approx(exact, abs=1e-3 if kind == "capsules" else 1e-6), kind
                compared += 1
            elif exact <= 0.0:
                assert clear <= 1e-6, kind
        assert compared > 0, kind


def test_rrt_connect_path_is_valid_and_deterministic():
    env = make_env(EnvConfig(task=task_config("path_planning")))
    env.reset(seed=3)
    p, task = env.physics, env.task
    checker = ValidityChecker(p, 0.02, n_spheres=len(p.obstacle_geoms))
    centres, _ = task.obstacles
    checker.set_spheres(centres, p.model.geom_size[p.obstacle_geoms[: len(centres)], 0])
    a = plan_rrt_connect(checker, task.start_q, task.goal_q, seed=11)
    b = plan_rrt_connect(checker, task.start_q, task.goal_q, seed=11)
    assert a is not None and np.array_equal(a, b)
    assert np.array_equal(a[0], task.start_q) and np.array_equal(a[-1], task.goal_q)
    assert checker.path_valid(a)
    timed = clearance_retime(checker, a, 0.048, 0.03)
    assert np.abs(np.diff(timed, axis=0)).max() <= 0.048 + 1e-9
    assert np.array_equal(timed[-1], a[-1])


def test_space_time_search_waits_for_a_blocked_stretch():
    env = make_env(EnvConfig(task=task_config("dynamic_obstacles")))
    env.reset(seed=0)
    st = SpaceTimePlanner(ArmGeometry(env.physics), SegmentObstacles(
        env.task.seg_a, env.task.seg_b, 0.06, env.task.obstacle_positions), env.dt, horizon=40, max_step=0.048)
    M, K = 30, 40 + st.hold_steps + 2
    ok = np.ones((K, M), dtype=bool)
    ok[:12, 10:15] = False  # indices 10..14 blocked until step 12
    idx = st.search(ok)
    assert idx is not None and idx[0] == 0 and idx[-1] == M - 1
    assert np.abs(np.diff(idx)).max() <= st.sub
    for k, (i, j) in enumerate(zip(idx[:-1], idx[1:])):  # every index entered during a step is accepted then
        lo, hi = (i + 1, j) if j > i else (j, i - 1) if j < i else (j, j)
        assert ok[k + 1, lo: hi + 1].all()
    # the earliest arrival: index 10 can be entered at step 12 at the soonest, then full speed to the end
    assert len(idx) - 1 == 11 + int(np.ceil((M - 1 - 9) / st.sub))
    ok[:, 20] = False  # a wall that never opens
    assert st.search(ok) is None


def test_detours_are_ordered_by_tcp_length_and_join_start_to_goal():
    env = make_env(EnvConfig(task=task_config("path_planning")))
    env.reset(seed=2)
    ik = IKSolver(env.physics)
    start, goal = env.task.start_q, env.task.goal_q
    paths = list(detour_paths(ik, start, goal, offsets=(0.1, 0.2), n_dirs=4))
    assert len(paths) > 8
    lengths = []
    for path in paths:
        assert np.array_equal(path[0], start) and np.array_equal(path[-1], goal)
        assert path.shape[1] == 6 and 3 <= len(path) <= 4
        assert np.all(path >= env.physics.joint_low - 1e-9) and np.all(path <= env.physics.joint_high + 1e-9)
        tcp = [ik.fk(q)[0] for q in path]
        lengths.append(sum(np.linalg.norm(b - a) for a, b in zip(tcp[:-1], tcp[1:])))
    # ordered by the polyline through the via *targets*; IK lands within 2 cm of each
    assert np.all(np.diff(lengths) > -4 * 0.02 - 1e-9)
    assert lengths[0] < lengths[-1]


def test_up_first_detours_go_over_before_beside_and_under():
    p_start, p_goal = np.array([0.4, -0.3, 0.2]), np.array([0.5, 0.3, 0.3])
    u = (p_goal - p_start) / np.linalg.norm(p_goal - p_start)
    up = np.array([0.0, 0.0, 1.0]) - u[2] * u
    up /= np.linalg.norm(up)

    def tier_and_length(pts, fr):  # angle of the first via from "up", in steps of 45 degrees
        off = pts[0] - (p_start + fr[0] * (p_goal - p_start))
        poly = [p_start, *pts, p_goal]
        return (round(np.degrees(np.arccos(np.clip(off @ up / np.linalg.norm(off), -1, 1))) / 45),
                sum(np.linalg.norm(b - a) for a, b in zip(poly[:-1], poly[1:])))

    plain = [tier_and_length(*c) for c in detour_points(p_start, p_goal, (0.1, 0.2), 8)]
    ordered = [tier_and_length(*c) for c in detour_points(p_start, p_goal, (0.1, 0.2), 8, up_first=True)]
    assert len(ordered) == len(plain) == 2 * 8 * 5
    assert [t for t, _ in ordered] == sorted(t for t, _ in plain)  # same candidates, by tier: 0 (up) ... 4 (under)
    assert ordered[0][0] == 0 and ordered[-1][0] == 4
    for tier in range(5):  # within a tier, the shortest first
        assert np.all(np.diff([n for t, n in ordered if t == tier]) > -1e-12)
    assert np.all(np.diff([n for _, n in plain]) > -1e-12)  # without up_first: by length alone
    assert len({t for t, _ in plain[:8]}) > 1


def test_pursuit_runs_lookahead_along_the_path_from_the_nearest_point():
    poly = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])  # an L, 2 m long
    point, seg = Pursuit(poly, 0.1).point(np.array([0.3, 0.2, 0.0]))  # nearest (0.3, 0, 0): 0.1 m on
    np.testing.assert_allclose(point, [0.4, 0.0, 0.0])
    assert seg == 0
    point, seg = Pursuit(poly, 0.2).point(np.array([0.95, -0.1, 0.0]))  # round the corner onto segment 1
    np.testing.assert_allclose(point, [1.0, 0.15, 0.0])
    assert seg == 1
    point, seg = Pursuit(poly, 0.1).point(np.array([1.2, 0.95, 0.0]))  # past the end: the end itself
    np.testing.assert_allclose(point, [1.0, 1.0, 0.0])
    assert seg == 1
    # no progress index: the same position gives the same point whatever came before
    path = Pursuit(poly, 0.3)
    a = path.point(np.array([0.5, 0.1, 0.0]))[0]
    path.point(np.array([1.0, 0.9, 0.0]))
    np.testing.assert_array_equal(a, path.point(np.array([0.5, 0.1, 0.0]))[0])


def _replays_exactly(env, expert, seeds, methods):
    """For each seed whose plan is made by one of `methods`: every planned step is one bin per joint, and acting
    by feedback reproduces the checked plan command for command. Returns the seeds checked."""
    deltas = env.codec.deltas
    checked = []
    for seed in seeds:
        env.reset(seed=seed)
        expert.reset()
        if expert.method not in methods:
            continue
        steps = np.diff(expert.plan, axis=0)
        assert np.all(np.min(np.abs(steps[..., None] - deltas), axis=-1) < 1e-12), seed
        assert np.abs(steps).max() <= expert.cruise + 1e-12, seed
        commands = [env.command.copy()]
        while True:
            _, _, terminated, truncated, info = env.step(expert.act())
            commands.append(env.command.copy())
            if terminated or truncated:
                break
        assert info["is_success"], seed
        n = min(len(commands), len(expert.plan))
        assert np.array_equal(np.array(commands[:n]), expert.plan[:n]), seed  # feedback == the checked plan
        checked.append(seed)
    return checked


def test_cartesian_plans_step_in_bins_pass_their_vias_and_are_replayed_exactly():
    env = make_env(EnvConfig(task=task_config("path_planning")))
    expert = make_expert(env)
    assert len(_replays_exactly(env, expert, range(6), ("cartesian",))) >= 4  # the preferred kind of plan
    ik = IKSolver(env.physics)
    for seed in range(6):
        env.reset(seed=seed)
        expert.reset()
        if expert.method != "cartesian":
            continue
        tcp = np.array([ik.fk(q)[0] for q in expert.plan])
        k = 0
        for via in expert.targets[:-1]:  # each via is passed, in order, within 2 cm (plus one step)
            near = np.flatnonzero(np.linalg.norm(tcp[k:] - via, axis=1) < 0.02 + pp.CART_STEP)
            assert len(near), (seed, via)
            k += int(near[0])
        assert np.linalg.norm(tcp[-1] - env.task.goal) <= pp.STOP_SHORT * env.task.cfg.goal_tolerance + 1e-9
        # pure pursuit: each planned step is a function of the command and the path alone (no progress index)
        for k in range(len(expert.plan) - 1):
            step = expert._cart_step(expert.plan[k], expert.targets, expert.pursuit)[1]
            np.testing.assert_allclose(expert.plan[k] + step, expert.plan[k + 1], atol=1e-12)


def test_point_to_point_plans_step_one_bin_per_joint_and_are_replayed_exactly(monkeypatch):
    monkeypatch.setattr(pp, "CART_MARGINS", ())  # the joint-space fallback for every episode
    env = make_env(EnvConfig(task=task_config("path_planning")))
    assert len(_replays_exactly(env, make_expert(env), range(6), ("direct", "detour"))) >= 3


def test_path_planning_expert_recovers_from_perturbed_commands():
    cfg = EnvConfig(task=task_config("path_planning"))
    eps = [run_expert_episode(cfg, seed, expert_noise=0.2) for seed in range(4)]
    assert sum(e.success for e in eps) >= 3


def test_path_planning_plan_depends_only_on_what_the_policy_observes():
    # the task's own goal configuration is hidden from the policy (it sees the goal position): the expert's
    # demonstration must not change with it, or the policy is asked to imitate something it cannot see
    env = make_env(EnvConfig(task=task_config("path_planning")))
    expert = make_expert(env)
    compared = 0
    for seed in range(10):
        env.reset(seed=seed)
        expert.reset()
        if expert.method not in ("cartesian", "direct", "detour"):  # RRT's fallback may use the hidden goal
            continue
        plan = expert.plan.copy()
        env.task.goal_q = env.task.goal_q + np.array([0.0, 0.0, 0.0, 0.3, -0.3, 0.5])
        expert.reset()
        assert np.array_equal(plan, expert.plan), seed
        compared += 1
    assert compared >= 5


def test_path_planning_start_and_goal_clear_the_obstacles():
    env = make_env(EnvConfig(task=task_config("path_planning")))
    p = env.physics
    for seed in range(20):
        env.reset(seed=seed)
        d = mujoco.MjData(p.model)
        d.mocap_pos[:] = p.data.mocap_pos
        assert not p.config_collides(env.task.start_q, d), seed
        assert not p.config_collides(env.task.goal_q, d), seed


def test_dynamic_start_and_goal_clear_the_obstacles_at_all_times():
    env = make_env(EnvConfig(task=task_config("dynamic_obstacles")))
    p = env.physics
    geo = ArmGeometry(p)
    r = float(p.model.geom_size[p.obstacle_geoms[0], 0])
    for seed in range(5):
        env.reset(seed=seed)
        task = env.task
        for q in (task.start_q, task.goal_q):
            C, R = geo.poses(q)
            for t in np.arange(0.0, 15.0, 0.01):
                d = geo.distance(task.obstacle_positions(t)[None], C[0][:, None], R[0][:, None]) - r
                assert d.min() > 0.0, (seed, t)


def test_replanning_keeps_a_valid_plan_and_replans_from_where_a_driver_left_the_arm():
    cfg = EnvConfig(task=task_config("path_planning"))
    # the expert driving itself: replanning never triggers and the episode is the plain one
    env = make_env(cfg)
    for seed in (0, 1):
        plain = run_expert_episode(cfg, seed)
        expert = make_expert(env)
        expert.replan = True
        env.reset(seed=seed)
        expert.reset()
        actions = []
        while True:
            actions.append(expert.act())
            _, _, terminated, truncated, info = env.step(actions[-1])
            if terminated or truncated:
                break
        assert np.array_equal(np.array(actions), plain.action) and expert.replans == 0
    # pushed off its plan (joint 2 up for 10 steps, then joint 1 for 10), the replanning expert still arrives
    arrived = []
    for seed in range(4):
        env.reset(seed=seed)
        expert = make_expert(env)
        expert.replan = True
        expert.reset()
        for k in range(20):
            a = env.codec.hold()
            a[1 if k < 10 else 0] = 8
            _, _, terminated, _, info = env.step(a)
            if terminated:
                break
        else:
            while True:
                _, _, terminated, truncated, info = env.step(expert.act())
                assert not info["contacts"]["obstacle"], (seed, env.step_count)
                if terminated or truncated:
                    break
            arrived.append(info["is_success"])
    assert len(arrived) >= 2 and all(arrived), arrived


def test_path_planning_observes_where_the_tcp_started():
    env = make_env(EnvConfig(task=task_config("path_planning")))
    env.reset(seed=4)
    idx = [env.sensor_names.index(f"start_pos.{c}") for c in "xyz"]
    start = env.physics.data.site_xpos[env.physics.tcp].copy()
    np.testing.assert_allclose(env.clean_observation()[idx], start, atol=1e-9)
    for _ in range(5):
        obs, *_ = env.step(env.codec.encode(np.full(6, 0.03), False))
    assert np.linalg.norm(env.physics.data.site_xpos[env.physics.tcp] - start) > 0.01
    np.testing.assert_allclose(obs[idx], start, atol=1e-6)  # exact task information, constant in the episode


def test_cartesian_plans_end_at_the_goal_even_past_sharp_vias():
    # the Cartesian controller's plan ends where its TCP is near the goal, never where the pure-pursuit point is
    # near the TCP: past a sharp via (scene 29's 0.5 m detours) that point can sit beside the TCP far from the goal,
    # and a plan ending there left the rest of the way unchecked (the replay then collided)
    env = make_env(EnvConfig(task=task_config("path_planning")))
    expert = make_expert(env)
    env.reset(seed=29)
    expert.reset()
    start, goal = env.command.copy(), env.task.goal
    tol = pp.STOP_SHORT * env.task.cfg.goal_tolerance
    p_start = expert.ik.fk(start)[0]
    ends = []
    for vias, _ in detour_points(p_start, goal, (0.5,), 16, up_first=True):
        cmds = expert._cartesian(start, np.vstack([vias, goal[None]]), 200)
        if cmds is not None:
            ends.append(float(np.linalg.norm(expert.ik.fk(cmds[-1])[0] - goal)))
    assert len(ends) >= 10 and max(ends) <= tol + 1e-9, ends


def test_invalid_at_all_is_exactly_invalid_at_every_margin():
    # the early stop of Cartesian candidates relies on doomed(q) == "valid at none of the margins", each with its
    # own relax_near anchor; margins either side of the anchor's clearance, and one just below it (there an anchor
    # at the larger margin asks less near it than the smaller margin does: the smallest margin alone is not enough)
    env = make_env(EnvConfig(task=task_config("path_planning")))
    expert = make_expert(env)
    env.reset(seed=0)
    checker = expert.checker
    checker.set_spheres(*expert._obstacles())
    rng = np.random.default_rng(0)
    p = env.physics
    qs = np.clip(env.task.start_q + rng.normal(0.0, 0.6, (400, 6)), p.joint_low, p.joint_high)
    near = next(q for q in qs if not checker.probe(q)[0] and 0.01 < checker.probe(q)[1] < 0.05)
    c0 = checker.probe(near)[1]
    margins = (c0 + 0.02, c0 - 0.0005)
    doomed = checker.invalid_at_all(margins, near)
    tried = np.concatenate([near + rng.normal(0.0, s, (150, 6)) for s in (0.0005, 0.002, 0.03, 0.3)])
    seen = set()
    for q in tried:
        valid = []
        for m in margins:
            checker.set_spheres(*expert._obstacles())
            checker.margin = m
            checker.relax_near(near)
            valid.append(checker.valid(q))
        assert doomed(q) == (not any(valid)), (q, valid)
        seen.add(tuple(valid))
    assert {(False, False), (True, False), (True, True)} <= seen, seen


def test_stopping_doomed_cartesian_candidates_changes_no_plan(monkeypatch):
    # the same plan, bit for bit, with and without the early stop, for Cartesian scenes planned at each margin
    # (0: the widest, 5: the middle, 1: the narrowest, where later candidates are simulated only while a wider
    # margin could take them) and two joint-space ones (every Cartesian candidate rejected), and the stop does cut
    # the simulated steps
    env = make_env(EnvConfig(task=task_config("path_planning")))
    expert = make_expert(env)
    steps = {}
    cart_step = expert._cart_step

    def counted(*a, **k):
        steps[key] = steps.get(key, 0) + 1
        return cart_step(*a, **k)

    monkeypatch.setattr(expert, "_cart_step", counted)
    plans = {}
    for stop in (False, True):
        monkeypatch.setattr(expert, "stop_doomed", stop)
        for seed in (0, 5, 1, 1000002, 1000016):
            key = stop, seed
            env.reset(seed=seed)
            expert.reset()
            plans[key] = expert.method, expert.margin, expert.plan.tobytes()
    for seed in (0, 5, 1, 1000002, 1000016):
        assert plans[True, seed] == plans[False, seed], seed
    assert [plans[True, s][:2] for s in (0, 5, 1)] == [("cartesian", m) for m in pp.CART_MARGINS]
    assert {plans[True, s][0] for s in (1000002, 1000016)} <= {"detour", "rrt"}
    for seed in (5, 1, 1000002, 1000016):
        assert steps[True, seed] < 0.6 * steps[False, seed], (seed, steps)


def test_reset_keeping_joint_space_plans_only_classifies_cartesian_scenes_and_plans_the_rest(monkeypatch):
    # a build keeping joint-space scenes asks only whether a scene is Cartesian: scene 5 (planned at the middle
    # margin) is told apart with fewer simulated steps and nothing to act on; a joint-space scene (1000002) and any
    # scene with nothing filtered get exactly reset()'s plan
    env = make_env(EnvConfig(task=task_config("path_planning")))
    expert = make_expert(env)
    steps = [0]
    cart_step = expert._cart_step

    def counted(*a, **k):
        steps[0] += 1
        return cart_step(*a, **k)

    monkeypatch.setattr(expert, "_cart_step", counted)
    joint = ("direct", "detour", "rrt")

    def plan(seed, keep=None):
        env.reset(seed=seed)
        steps[0] = 0
        if keep is None:
            expert.reset()
        kind = expert.method if keep is None else expert.reset_keeping(keep)
        return kind, expert.margin, expert.plan.tobytes(), steps[0]

    full, only = plan(5), plan(5, joint)
    assert only[0] == full[0] == "cartesian" and only[3] < full[3], (full[3], only[3])
    assert expert.classified_only
    with pytest.raises(RuntimeError, match="only classified"):
        expert.act()
    assert plan(5, ())[:3] == full[:3] and not expert.classified_only
    assert plan(1000002, joint)[:3] == plan(1000002)[:3]
    assert plan(1000002)[0] in joint
    for seed in (5, 1000002):  # plan_kind (closed_loop --by_plan): the kind alone, Cartesian scenes classified
        env.reset(seed=seed)
        assert expert.plan_kind() == plan(seed)[0]


def test_the_moving_obstacle_expert_names_the_kind_of_plan_it_executes():
    env = make_env(EnvConfig(task=task_config("dynamic_obstacles")))
    expert = make_expert(env)
    kinds = set()
    for seed in range(12):
        env.reset(seed=seed)
        kind = expert.reset_keeping(("line",))
        assert kind == expert.method in expert.PLANS
        assert (kind == "line") == expert.candidate.startswith("line")  # a direct joint-space line, timed
        assert kind == "none" or expert.candidate.startswith(kind)
        kinds.add(kind)
    assert {"line", "sweeps"} <= kinds  # both kinds among the first seeds (as a build with plans=[line] relies on)
