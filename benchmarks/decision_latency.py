"""What one Transformer-XL decision costs: `select_action` with cached memory vs recomputing the whole context.

    python benchmarks/decision_latency.py [--steps 990] [--threads 1] [--mem-len 256]
    python benchmarks/decision_latency.py --policy pretrained/delayed_reach     # table 1 for a shipped folder

Default policy size (TXLConfig defaults), random weights (the cost does not depend on their values), one CPU thread,
state width of the DelayedReach environment. Prints four tables:

1. Per context length (steps seen in the episode, up to DelayedReach's longest episode, 990): median and p99 ms
   of one `select_action` (one step, cached keys/values) next to recomputing the full context each step with the
   same weights (one causal forward over all steps so far, the last step's logits), and the ratio of medians.
   Targets (issue 5): median <= 1 ms, p99 <= 3 ms, >= 20x faster than full recompute at 900 steps.
2. The levers, each added to the previous one, at the end of a 990-step episode:
   a. full recompute of the context;
   b. Transformer-XL memory of hidden states: keys/values of the whole memory re-projected every step (the
      reference implementation's evaluation loop, here `TransformerXL.forward` on 1-step segments);
   c. keys/values cached per layer, the new step appended with torch.cat (and the oldest dropped), relative
      position keys precomputed;
   d. a preallocated, double-written ring buffer instead of torch.cat (no copy of the cache per step);
   e. fused projections: one matmul gives q+u, q+v, k, v (u, v and 1/sqrt(dh) folded in), scores by baddbmm,
      residual adds folded into addmm (`TXLStepper`, what `select_action` uses).
3. Camera input (`policy.cameras`, `--camera-px` square frames): one `select_action` with the frame's CNN features
   next to the state-only policy, both at the end of the episode, and what rendering that frame with MuJoCo
   (`render_camera`, offscreen EGL) costs on top.
4. Set encoder (`policy.set_inputs=[obstacle]`, `--set-episodes`; `--only-sets` runs this table alone): one
   `select_action` on PathPlanning's state with and without it, and with it and the arm geometry
   (`policy.kinematics`: forward kinematics of the joint targets, per-obstacle link clearances), and with its goal
   features too (`policy.kin_goal`: the goal's offset from the TCP and its Jacobian-transpose step), and with the
   goal features and chunks of 8 commands (`policy.chunk=8`: an 8x wider head, acting on the temporal
   ensemble of the last 8 steps' predictions), and with those chunks decoded by the expected change
   (`policy.decode=expected`), and with those and the scene's mirror image scored too (`policy.mirror`: two lanes
   per decision), and with those and a mixture of 4 such heads (`policy.mixture=4`, the shipped PathPlanning folder),
   and with the goal features and the collision shield (`policy.shield`): when the
   greedy command keeps the margin (one capsule check) and when it does not (all 3^6 candidates checked), with the
   recipe's acting settings (its decoding included).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from armdata.constants import ACTION, OBS_IMAGES, OBS_STATE
from policies.txl import TXLConfig, TXLPolicy
from policies.txl.network import TransformerXL, TXLMemory
from policies.txl.stepper import TXLStepper


def _state_dim() -> int:
    try:
        from armdata.config import EnvConfig, task_config
        from armdata.envs import make_env

        return len(make_env(EnvConfig(task=task_config("delayed_reach"))).sensor_names)
    except Exception:  # the simulator is not needed for the timing itself
        return 40


def recipe_shield() -> dict:
    """The shield's settings in recipes/pretrain_path_planning.yaml (its acting fields but `shield`)."""
    from pathlib import Path

    import yaml

    from policies.txl.configuration_txl import ACTING_FIELDS

    recipe = Path(__file__).resolve().parents[1] / "recipes/pretrain_path_planning.yaml"
    policy = yaml.safe_load(recipe.read_text())["policy"]
    return {k: policy[k] for k in ACTING_FIELDS if k in policy and k != "shield"}


def make_policy(state_dim: int, mem_len: int, camera_px: int = 0, sets: list[str] | None = None,
                names: list[str] | None = None, kinematics: bool = False, goal: str = "",
                shield: dict | None = None, chunk: int = 1,
                decode: str = "argmax", mirror: bool = False, mixture: int = 1) -> TXLPolicy:
    """The default-size policy on random weights (seed 0); `sets` (with the state's channel `names`) adds the set
    encoder over those channel groups, `kinematics` the arm geometry of the joint targets (unit state ranges: the
    cost does not depend on them), `goal` its goal features for that channel prefix (policy.kin_goal), `shield` the
    collision shield's fields over the recipe's (policy.shield; None = off),
    `chunk` the commands predicted per step (policy.chunk, acting on their temporal ensemble), `decode` how the
    probabilities become bins (policy.decode), `mirror` the scene's mirror image scored too (policy.mirror),
    `mixture` the factorised heads mixed per step (policy.mixture)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from armdata.actions import ActionConfig, CommandCodec
    from policies.txl.configuration_txl import (
        KIN_JOINTS,
        set_fields_from_names,
        set_index_from_names,
    )

    torch.manual_seed(0)
    feats = {OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))}
    if camera_px:
        feats[f"{OBS_IMAGES}.front"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, camera_px, camera_px))
    sets, names = sets or [], names or []
    index = set_index_from_names(sets, names)
    kin = dict(kinematics=True, kin_arm="spherical_wrist", state_range=[[0.0, 1.0]] * state_dim,
               kin_joint_index=[names.index(n) for n in KIN_JOINTS], kin_goal=goal,
               kin_goal_index=[names.index(f"{goal}.{c}") for c in "xyz"] if goal else []) if kinematics else {}
    deltas = [float(x) for x in CommandCodec(ActionConfig()).deltas]
    if shield is not None:
        kin.update({**recipe_shield(), **shield, "shield": True, "command_deltas": deltas})
    if decode != "argmax":
        kin.update(decode=decode, command_deltas=deltas)
    if kin.pop("mirror", False):  # the recipe's acting fields (with the shield) include its mirror view
        mirror = True
    if mirror:  # the sensor-frame channels (a dataset's cleaning drops them) count as kept: the cost is the same
        from armdata.sim.dh import TABLES, mirror_signs
        from policies.txl.configuration_txl import mirror_signs_from_names

        joints = mirror_signs(TABLES["spherical_wrist"])
        kin.update(mirror=True, command_deltas=deltas, mirror_joint_signs=list(joints),
                   mirror_signs=[(mirror_signs_from_names([n], joints)[0] or [1])[0] for n in names])
    cfg = TXLConfig(mem_len=mem_len, action_nvec=[11] * 6 + [2], chunk=chunk, mixture=mixture,
                    cameras=["front"] if camera_px else [],
                    set_inputs=sets, set_index=index, set_fields=set_fields_from_names(index, names), **kin,
                    input_features=feats, output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,))})
    return TXLPolicy(cfg).eval()


def time_decisions(policy: TXLPolicy, batches: list[dict]) -> list[float]:
    """Seconds of each `select_action` over one episode of observation batches, from a reset."""
    policy.reset()
    ts = []
    for batch in batches:
        t0 = time.perf_counter()
        policy.select_action(batch)
        ts.append(time.perf_counter() - t0)
    return ts


def camera_table(state_only: TXLPolicy, xs: torch.Tensor, px: int, tail: int) -> None:
    """Table 3: the last `tail` decisions of an episode with and without a px x px camera frame, and rendering."""
    D, T = xs.size(-1), xs.size(1)
    cam = make_policy(D, state_only.config.mem_len, px)
    frames = torch.rand(T, 1, 3, px, px, generator=torch.Generator().manual_seed(2))
    episodes = {"state only": (state_only, [{OBS_STATE: xs[:, t]} for t in range(T)]),
                "state + camera": (cam, [{OBS_STATE: xs[:, t], f"{OBS_IMAGES}.front": frames[t]} for t in range(T)])}
    times: dict[str, list[float]] = {}
    for _ in range(2):  # interleaved episodes, the first a warm-up
        for name, (policy, batches) in episodes.items():
            times[name] = time_decisions(policy, batches)[T - tail:]
    render = []
    try:
        from armdata.config import EnvConfig, task_config
        from armdata.envs import make_env

        env = make_env(EnvConfig(task=task_config("delayed_reach")))
        env.reset(seed=0)
        for _ in range(tail + 10):
            t0 = time.perf_counter()
            env.render_camera("front", px, px)
            render.append(time.perf_counter() - t0)
        render = render[10:]
        env.close()
    except Exception as e:  # noqa: BLE001 - no offscreen GL here: the policy rows still stand
        print(f"(rendering not measured: {type(e).__name__}: {e}; set MUJOCO_GL=egl)")
    n_cnn = sum(p.numel() for p in cam.model.encoder.parameters())
    print(f"\nTable 3 - camera input ({px} x {px} px front camera, CNN of {n_cnn / 1e3:.0f}k parameters -> "
          f"{cam.config.image_dim} features); ms per decision over the last {tail} steps")
    print(f"{'variant':<40} | {'median':>7} {'p99':>7} | {'vs state only':>13}")
    print("-" * 74)
    base = _stats(times["state only"])[0]
    rows = [("select_action, state only", times["state only"]), ("select_action, state + camera",
                                                                  times["state + camera"])]
    if render:
        rows.append((f"render_camera({px} px), MuJoCo offscreen", render))
    for name, ts in rows:
        med, p99 = _stats(ts)
        print(f"{name:<40} | {med:>7.3f} {p99:>7.3f} | {med / base:>12.2f}x")


def set_table(episodes: int, steps: int = 150) -> None:
    """Table 4: PathPlanning's state with and without the set encoder over its obstacle slots (policy.set_inputs),
    interleaved 150-step episodes (PathPlanning's longest)."""
    from armdata.config import EnvConfig, task_config
    from armdata.envs import make_env

    names = make_env(EnvConfig(task=task_config("path_planning"))).sensor_names
    variants = (("flat state", [], False, ""),
                ("state + set encoder", ["obstacle"], False, ""),
                ("+ arm geometry", ["obstacle"], True, ""),
                ("+ goal features", ["obstacle"], True, "goal_pos"),
                ("goal features, chunks of 8", ["obstacle"], True, "goal_pos"),
                ("goal features, chunks of 8, expected", ["obstacle"], True, "goal_pos"),
                ("the same + mirror image", ["obstacle"], True, "goal_pos"),
                ("the same + mixture of 4 heads", ["obstacle"], True, "goal_pos"),
                # the shield checks the greedy command (the state's obstacles are empty: it always passes), or, with
                # a 1 m margin nothing keeps, searches all 3^6 candidates every step
                ("goal features + shield, pass", ["obstacle"], True, "goal_pos"),
                ("goal features + shield, search", ["obstacle"], True, "goal_pos"))
    # pass: the margin alone decides (unstick off), so every decision is one check; search: the recipe's shield
    shields = {"goal features + shield, pass": {"shield_unstick": False},
               "goal features + shield, search": {"shield_margin": 0.99}}
    chunks = {"goal features, chunks of 8": 8, "goal features, chunks of 8, expected": 8,  # temporal ensemble of 8
              "the same + mirror image": 8, "the same + mixture of 4 heads": 8}
    decodes = {"goal features, chunks of 8, expected": "expected",  # the bins nearest the expected changes
               "the same + mirror image": "expected", "the same + mixture of 4 heads": "expected"}
    policies = {label: make_policy(len(names), TXLConfig.mem_len, sets=sets, names=names, kinematics=kin, goal=goal,
                                   shield=shields.get(label), chunk=chunks.get(label, 1),
                                   decode=decodes.get(label, "argmax"), mirror=label.startswith("the same +"),
                                   mixture=4 if label.endswith("mixture of 4 heads") else 1)
                for label, sets, kin, goal in variants}
    xs = torch.rand(1, steps, len(names), generator=torch.Generator().manual_seed(3))
    batches = [{OBS_STATE: xs[:, t]} for t in range(steps)]
    radius = [i for i, n in enumerate(names) if n.startswith("obstacle") and n.endswith(".r")]
    empty = xs.clone()
    empty[..., radius] = 0.0  # no obstacles: the greedy command always passes the shield's check
    passing = [{OBS_STATE: empty[:, t]} for t in range(steps)]
    times: dict[str, list[float]] = {k: [] for k in policies}
    for ep in range(episodes + 1):  # interleaved, the first a warm-up
        for label, policy in policies.items():
            ts = time_decisions(policy, passing if label.endswith("pass") else batches)
            if ep:
                times[label] += ts
    n_set = len(policies["state + set encoder"].config.set_index)
    print(f"\nTable 4 - set encoder and arm geometry (PathPlanning state of {len(names)} channels, {n_set} obstacle "
          f"slots of 4, set_dim {TXLConfig.set_dim}); ms per decision over {episodes} episodes of {steps} steps")
    print(f"{'variant':<52} | {'median':>7} {'p99':>7} | {'vs flat':>8}")
    print("-" * 81)
    base = _stats(times["flat state"])[0]
    for label, ts in times.items():
        med, p99 = _stats(ts)
        print(f"select_action, {label:<37} | {med:>7.3f} {p99:>7.3f} | {med / base:>7.2f}x")


def _stats(ts) -> tuple[float, float]:
    a = np.asarray(ts) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


# --- levers b-d (benchmark-only implementations; e is TXLStepper) ------------------------------------------------


class HiddenStateMemoryStep:
    """b: TransformerXL.forward on a 1-step segment with a memory of hidden states (K/V re-projected each step)."""

    def __init__(self, model: TransformerXL):
        self.model, self.mem = model, TXLMemory.empty(model.config, 1)

    def step(self, x):
        out, self.mem = self.model(x[:, None], self.mem)
        return out[:, 0]


class CatCacheStep:
    """c: cached keys/values per layer grown with torch.cat (trimmed to mem_len + 1), positional keys precomputed."""

    def __init__(self, model: TransformerXL):
        self.m = model
        cfg = model.config
        self.W = cfg.mem_len + 1
        self.H, self.dh = cfg.n_heads, cfg.d_head
        self.k = [torch.zeros(self.H, 0, self.dh) for _ in model.layers]
        self.v = [torch.zeros(self.H, 0, self.dh) for _ in model.layers]
        dist = torch.arange(self.W - 1, -1, -1, dtype=torch.float32)
        r = model.pos_emb(dist)
        self.rk = [layer.attn.r_net(r).view(self.W, self.H, self.dh).transpose(0, 1) for layer in model.layers]

    def step(self, x):
        m, H, dh = self.m, self.H, self.dh
        h = m.inp(x)  # (1, d)
        for i, layer in enumerate(m.layers):
            at = layer.attn
            q = at.q_net(h).view(H, 1, dh)
            k, v = at.kv_net(h).view(2, H, 1, dh).unbind(0)
            self.k[i] = torch.cat([self.k[i], k], 1)[:, -self.W:]
            self.v[i] = torch.cat([self.v[i], v], 1)[:, -self.W:]
            n = self.k[i].size(1)
            ac = (q + m.u[:, None]) @ self.k[i].transpose(1, 2)
            bd = (q + m.v[:, None]) @ self.rk[i][:, -n:].transpose(1, 2)
            p = torch.softmax((ac + bd) * at.scale, -1)
            a = at.o_net((p @ self.v[i]).reshape(1, H * dh))
            h = layer.norm1(h + a)
            h = layer.norm2(h + layer.ff(h))
        return m.head(h)


class RingBufferStep(CatCacheStep):
    """d: as c, but the keys/values go into a preallocated double-written ring buffer (no copy of the cache)."""

    def __init__(self, model: TransformerXL):
        super().__init__(model)
        W, H, dh = self.W, self.H, self.dh
        self.kb = [torch.zeros(H, 2 * W, dh) for _ in model.layers]
        self.vb = [torch.zeros(H, 2 * W, dh) for _ in model.layers]
        self.ramp = torch.cat([torch.full((W,), float("-inf")), torch.zeros(W)])
        self.t = 0

    def step(self, x):
        m, H, dh, W = self.m, self.H, self.dh, self.W
        s, n = self.t % W, self.t + 1
        h = m.inp(x)
        for i, layer in enumerate(m.layers):
            at = layer.attn
            q = at.q_net(h).view(H, 1, dh)
            k, v = at.kv_net(h).view(2, H, 1, dh).unbind(0)
            for buf, new in ((self.kb[i], k), (self.vb[i], v)):
                buf[:, s] = new[:, 0]
                buf[:, s + W] = new[:, 0]
            kw, vw = self.kb[i][:, s + 1:s + 1 + W], self.vb[i][:, s + 1:s + 1 + W]
            score = ((q + m.u[:, None]) @ kw.transpose(1, 2) + (q + m.v[:, None]) @ self.rk[i].transpose(1, 2))
            if n < W:
                score = score + self.ramp[n:n + W]
            p = torch.softmax(score * at.scale, -1)
            a = at.o_net((p @ vw).reshape(1, H * dh))
            h = layer.norm1(h + a)
            h = layer.norm2(h + layer.ff(h))
        self.t += 1
        return m.head(h)


class FullRecompute:
    """a: one causal forward over every step so far, each step."""

    def __init__(self, model: TransformerXL, xs: torch.Tensor):
        self.model, self.xs, self.t = model, xs, 0

    def step(self, x):
        self.t += 1
        return self.model(self.xs[:, :self.t])[0][:, -1]


def time_episode(stepper, xs: torch.Tensor, timed_from: int = 0) -> list[float]:
    """Per-step wall time of `stepper.step` over an episode xs (1, T, D)."""
    ts = []
    for t in range(xs.size(1)):
        t0 = time.perf_counter()
        stepper.step(xs[:, t])
        dt = time.perf_counter() - t0
        if t >= timed_from:
            ts.append(dt)
    return ts


def recompute_cost(model: TransformerXL, xs: torch.Tensor, L: int, reps: int) -> list[float]:
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        model(xs[:, :L])
        ts.append(time.perf_counter() - t0)
    return ts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=990, help="episode length (DelayedReach, 90 s delay: 990)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--mem-len", type=int, default=TXLConfig.mem_len)
    ap.add_argument("--episodes", type=int, default=3, help="timed episodes of select_action (after one warm-up)")
    ap.add_argument("--reps", type=int, default=20, help="repetitions of each full recompute")
    ap.add_argument("--camera-px", type=int, default=96, help="camera frame size of table 3 (0: skip it)")
    ap.add_argument("--set-episodes", type=int, default=20, help="PathPlanning episodes of table 4 (0: skip it)")
    ap.add_argument("--only-sets", action="store_true", help="run table 4 alone")
    ap.add_argument("--policy", default="", help="a policy folder (e.g. pretrained/delayed_reach): table 1 with its "
                    "weights and acting settings (random states of its width), the other tables skipped")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.only_sets:
        set_table(args.set_episodes)
        return 0
    if args.policy:
        from pathlib import Path

        from policies.txl.folder import load_policy_folder

        policy = load_policy_folder(Path(args.policy))[0].eval()
        D = policy.config.state_dim
    else:
        D = _state_dim()
        policy = make_policy(D, args.mem_len)
    cfg = policy.config
    T = args.steps
    gen = torch.Generator().manual_seed(1)
    xs = torch.rand(1, T, D, generator=gen)
    n_params = sum(p.numel() for p in policy.parameters())
    print(f"policy: {cfg.n_layers} layers x d_model {cfg.d_model}, {cfg.n_heads} heads x {cfg.d_head}, FFN "
          f"{cfg.d_inner}, mem_len {cfg.mem_len} (receptive field {cfg.receptive_field} steps), {n_params / 1e3:.0f}k "
          f"parameters, state width {D}; torch {torch.__version__}, {torch.get_num_threads()} thread(s)")

    with torch.inference_mode():
        # --- table 1: select_action vs full recompute per context length ---------------------------------------
        batches = [{OBS_STATE: xs[:, t]} for t in range(T)]
        per_step = []  # (episodes, T) seconds
        for ep in range(args.episodes + 1):
            ts = time_decisions(policy, batches)
            if ep > 0:  # the first episode warms up allocator and caches
                per_step.append(ts)
        per_step = np.asarray(per_step)
        lengths = [L for L in (10, 50, 100, 250, 500, 750, 900, 990) if L <= T]
        print("\nTable 1 - one decision at context length L (steps seen), ms")
        print(f"{'L':>5} | {'select_action median':>20} {'p99':>7} | {'full recompute median':>21} {'p99':>8} | "
              f"{'ratio':>6}")
        print("-" * 82)
        rows = {}
        for L in lengths:
            lo = max(0, L - 50)  # decisions at context lengths in (L-50, L]
            med, p99 = _stats(per_step[:, lo:L].ravel())
            rmed, rp99 = _stats(recompute_cost(policy.model, xs, L, args.reps))
            rows[L] = (med, p99, rmed, rp99)
            print(f"{L:>5} | {med:>20.3f} {p99:>7.3f} | {rmed:>21.2f} {rp99:>8.2f} | {rmed / med:>5.0f}x")
        allmed, allp99 = _stats(per_step.ravel())
        print(f"all {T}-step episodes: select_action median {allmed:.3f} ms, p99 {allp99:.3f} ms over "
              f"{per_step.size} decisions")
        if 900 in rows:
            med, p99, rmed, _ = rows[900]
            print(f"targets: median <= 1 ms: {'met' if allmed <= 1 else 'MISSED'} ({allmed:.3f}); p99 <= 3 ms: "
                  f"{'met' if allp99 <= 3 else 'MISSED'} ({allp99:.3f}); >= 20x at 900 steps: "
                  f"{'met' if rmed / med >= 20 else 'MISSED'} ({rmed / med:.0f}x)")

        if args.policy:
            return 0

        # --- table 2: the levers, at the end of the episode -------------------------------------------------------
        tail = min(200, T)
        levers = [
            ("a. full recompute of the context", lambda: FullRecompute(policy.model, xs)),
            ("b. hidden-state memory, K/V re-projected", lambda: HiddenStateMemoryStep(policy.model)),
            ("c. + K/V cache (torch.cat), R keys precomputed", lambda: CatCacheStep(policy.model)),
            ("d. + preallocated ring buffer", lambda: RingBufferStep(policy.model)),
            ("e. + fused projections, baddbmm, addmm (default)", lambda: TXLStepper(policy.model, 1)),
        ]
        print(f"\nTable 2 - levers, each added to the one above; ms per decision over the last {tail} steps of a "
              f"{T}-step episode")
        print(f"{'variant':<48} | {'median':>7} {'p99':>7} | {'vs a':>6} | {'vs previous':>11}")
        print("-" * 90)
        full_ref = policy.model(xs[:, :min(T, cfg.mem_len + 1)])[0][:, -1]
        times: dict[str, list[float]] = {name: [] for name, _ in levers}
        for name, make in levers[1:]:  # every variant computes the same function: check it where the window fills
            stepper = make()
            for t in range(min(T, cfg.mem_len + 1)):
                out = stepper.step(xs[:, t])
            err = (out - full_ref).abs().max().item()
            if not math.isfinite(err) or err > 1e-4:
                raise RuntimeError(f"{name}: logits differ from the full forward by {err}")
        for _ in range(args.episodes):  # interleaved, so that a busy spell of the machine hits every variant
            times[levers[0][0]] += recompute_cost(policy.model, xs, T, max(2, args.reps // args.episodes))
            for name, make in levers[1:]:
                times[name] += time_episode(make(), xs, T - tail)
        prev = base = None
        for name, _ in levers:
            med, p99 = _stats(times[name])
            base = base or med
            print(f"{name:<48} | {med:>7.3f} {p99:>7.3f} | {base / med:>5.0f}x | "
                  + (f"{prev / med:>10.2f}x" if prev else f"{'':>11}"))
            prev = med
    if args.camera_px:  # (outside inference mode: the camera policy's weights are built here)
        camera_table(policy, xs, args.camera_px, tail)
    if args.set_episodes:  # (outside inference mode, as the camera table)
        set_table(args.set_episodes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
