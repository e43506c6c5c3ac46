"""Acting: simulator instances in worker processes, each lane stepping its env with the Q-policy.

    pool = ActorPool(spec, workers=2)             # spawn'ed processes, each with spec.lanes envs
    pool.send_collect(weights, explore, steps)    # every lane takes `steps` steps with these weights ...
    ...learn...                                   # ... while the learner updates (the processes run apart)
    rounds = pool.receive()                       # -> one `Round` per worker: transitions and finished episodes

Per step, in each worker (`Worker`): every lane's raw sensors are cleaned with the folder's statistics; the trunk
steps all its lanes at once, one row of memory per lane, reset as that lane's episode ends (`prior.PretrainedPrior`:
features, the pretrained prior and command), so a worker's lanes cost little more than one; the Q-head scores every
lane at once; the command is the greedy one with exploration around it (`Exploration`), through the collision shield
with policy.shield (`DQNPolicy.shielded`: replay holds the command sent); the env steps; `NStep`
turns the rewards into n-step transitions, bootstrapping through a time limit and not through a termination.
In a demonstration episode the task's scripted expert acts instead (the trunk still sees every observation).

Episode seeds are training seeds: below the held-out range (armdata.eval.seeds.HELD_OUT_SEED) and outside the
pretrained folder's recorded training seeds (`TrainingSeeds`), lane g's j-th episode taking the (j * L + g)-th.
"""

from __future__ import annotations

import bisect
import multiprocessing
import traceback
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from armdata.eval.seeds import HELD_OUT_SEED

EXPLORE_MODES = ("nudge", "uniform")
# what a lane's commands come from: the Q-policy (with exploration), the pretrained policy's own command (the
# self-imitation rollouts), or the scripted expert (demonstrations)
ACT_MODES = ("q", "pretrained", "expert")


@dataclass(frozen=True)
class ActorSpec:
    """Everything a worker process needs (picklable)."""

    policy_dir: str  # a Q-policy folder (policies.dqn.folder): trunk, prior, processors, initial Q-head
    env: object  # armdata.config.EnvConfig
    gamma: float
    n_step: int
    lanes: int  # envs per worker
    seed: int  # the run's seed: exploration streams and episode seeds
    exclude_seeds: tuple[int, ...] = ()  # the pretrained folder's training seeds (never trained on again)
    first_episode: int = 0  # each lane's first online episode index (a resumed run goes on from its checkpoint)
    threads: int = 1
    # send each finished episode whole (`sequences.Trace`: cleaned states, commands, rewards) instead of n-step
    # transitions on features: the sequence replay of a trunk that learns (init=scratch)
    episodes: bool = False


@dataclass(frozen=True)
class Exploration:
    """Around the greedy command: "nudge" moves each joint's bin by one (either way) with chance `eps` and flips the
    gripper with chance `eps_gripper`; "uniform" replaces the whole command by a uniform one with chance `eps`
    (the from-scratch baselines; never from a pretrained start)."""

    mode: str = "nudge"
    eps: float = 0.0
    eps_gripper: float = 0.0

    def __call__(self, greedy: np.ndarray, nvec: list[int], rng: np.random.Generator) -> np.ndarray:
        """greedy (B, A) int64 -> the commands sent (B, A)."""
        out = greedy.copy()
        if self.eps <= 0 and self.eps_gripper <= 0:
            return out
        B, n_joints = out.shape[0], len(nvec) - 1
        if self.mode == "uniform":
            swap = rng.random(B) < self.eps
            out[swap] = np.stack([rng.integers(0, k, swap.sum()) for k in nvec], -1)
            return out
        K = np.asarray(nvec[:n_joints])
        nudge = rng.random((B, n_joints)) < self.eps
        step = rng.choice([-1, 1], (B, n_joints))
        step = np.where(out[:, :n_joints] + step < 0, 1, np.where(out[:, :n_joints] + step >= K, -1, step))
        out[:, :n_joints] += np.where(nudge, step, 0)
        flip = rng.random(B) < self.eps_gripper
        out[flip, -1] = nvec[-1] - 1 - out[flip, -1]
        return out


class TrainingSeeds:
    """The i-th training seed: `start + i` skipping the excluded seeds, always below HELD_OUT_SEED."""

    def __init__(self, start: int, exclude: tuple[int, ...] | list[int] = ()):
        self.start = int(start) % HELD_OUT_SEED
        self.excluded = sorted({int(s) for s in exclude if 0 <= int(s) < HELD_OUT_SEED})

    def __getitem__(self, i: int) -> int:
        # the smallest fixpoint of s = start + i + (excluded seeds in [start, s]), reached from below
        lo = bisect.bisect_left(self.excluded, self.start)
        s = self.start + i
        while True:
            t = self.start + i + bisect.bisect_right(self.excluded, s) - lo
            if t == s:
                break
            s = t
        if s >= HELD_OUT_SEED:
            raise ValueError(f"training seed {s} would reach the held-out range (>= {HELD_OUT_SEED}): too many "
                             "episodes for one run")
        return s


def run_seeds(seed: int, exclude=()) -> tuple[TrainingSeeds, TrainingSeeds]:
    """(online episode seeds, demonstration seeds) of a run: two disjoint stretches of the training range."""
    return (TrainingSeeds((seed * 100_003) % 400_000, exclude),
            TrainingSeeds(900_000 + (seed * 1_009) % 40_000, exclude))


class NStep:
    """One lane's n-step transitions (formula 18 over n steps), emitted as soon as each is complete.

    `observe(x, prior)` is called with each new state's features before its command; `act(command, reward)`
    after the env's step; `end(terminated, x, prior)` at the episode's end with the final state's features
    (only used when it was truncated: a terminal state has no value to bootstrap from)."""

    def __init__(self, n: int, gamma: float):
        self.n, self.gamma = n, gamma
        self.pending: deque = deque()  # (x, prior, command, reward) of the steps not yet emitted
        self.rows: list[tuple] = []  # emitted (x, prior, command, ret, disc, x_next, prior_next)

    def observe(self, x: np.ndarray, prior: np.ndarray | None) -> None:
        if len(self.pending) == self.n:  # the oldest pending step's n-step window is complete
            self._emit(self.pending.popleft(), list(self.pending), x, prior, bootstrap=True)

    def act(self, x, prior, command: np.ndarray, reward: float) -> None:
        self.pending.append((x, prior, command, reward))

    def end(self, terminated: bool, x: np.ndarray | None, prior: np.ndarray | None) -> None:
        while self.pending:
            first = self.pending.popleft()
            self._emit(first, list(self.pending), x, prior, bootstrap=not terminated)

    def _emit(self, first, rest, x_next, prior_next, bootstrap: bool) -> None:
        x, prior, command, reward = first
        g, ret = 1.0, reward
        for *_, r in rest:
            g *= self.gamma
            ret += g * r
        g *= self.gamma  # gamma^m, m = 1 + len(rest) steps summed
        if not bootstrap or x_next is None:
            x_next, prior_next, disc = np.zeros_like(x), (None if prior is None else np.zeros_like(prior)), 0.0
        else:
            disc = g
        self.rows.append((x, prior, command, ret, disc, x_next, prior_next))

    def take(self) -> list[tuple]:
        rows, self.rows = self.rows, []
        return rows


@dataclass
class EpisodeStats:
    seed: int
    demo: bool
    success: bool
    reason: str
    steps: int
    ret: float  # undiscounted sum of rewards
    mc: float  # mean over the episode's steps of the discounted Monte Carlo return G_t
    q: float  # mean over the same steps of Q of the greedy command (mean over branches) while acting
    truncated: bool
    states: np.ndarray | None = None  # with keep_episodes (self-imitation): (T, D) cleaned states
    actions: np.ndarray | None = None  # (T, A) commands sent


@dataclass
class Round:
    """What one worker sends back after `collect`: transitions (each field (N, ...)), finished episodes, the env
    steps taken (demonstration steps counted apart) and the per-joint agreement of the greedy command with the
    pretrained one (equal joint-steps, joint-steps)."""

    rows: list[tuple] = field(default_factory=list)
    demo_rows: list[tuple] = field(default_factory=list)
    traces: list = field(default_factory=list)  # with ActorSpec.episodes: finished online episodes (sequences.Trace)
    demo_traces: list = field(default_factory=list)  # ... and successful demonstrations
    episodes: list[EpisodeStats] = field(default_factory=list)
    steps: int = 0
    demo_steps: int = 0
    agree: tuple[int, int] = (0, 0)
    seconds: float = 0.0
    lane_episodes: int = 0  # the most online episodes any lane of the worker has started


class Lane:
    """One env, its cleaning and n-step bookkeeping; one episode after another on its training seeds. (The trunk's
    memory of its episode is its row of the worker's `PretrainedPrior`.)"""

    def __init__(self, spec: ActorSpec, stats, index: int, n_lanes: int):
        from armdata.cleaning import OnlineCleaner
        from armdata.envs import make_env

        self.env = make_env(spec.env)
        self.cleaner = OnlineCleaner(stats)
        self.trace = spec.episodes
        # n-step rows for the replay of transitions; None when whole episodes are sent (a trace sums its own)
        self.nstep = None if self.trace else NStep(spec.n_step, spec.gamma)
        self.gamma = spec.gamma
        self.index, self.n_lanes = index, n_lanes
        self.online_seeds, self.demo_seeds = run_seeds(spec.seed, spec.exclude_seeds)
        self.episode = spec.first_episode  # this lane's online episodes started (counting a resumed run's)
        self.demo_episode = 0
        self.expert = None
        self.obs = None  # the current observation; None: start an episode
        self.mode = "q"
        self.fresh = False  # started an episode the trunk's memory has not been reset for yet

    # --- episodes ------------------------------------------------------------------------------------------------
    def start(self, mode: str, keep: bool = False) -> None:
        if mode == "expert":
            seed = self.demo_seeds[self.demo_episode * self.n_lanes + self.index]
            self.demo_episode += 1
        else:
            seed = self.online_seeds[self.episode * self.n_lanes + self.index]
            self.episode += 1
        self.obs, _ = self.env.reset(seed=seed)
        self.seed, self.mode, self.keep = seed, mode, keep
        self.cleaner.reset()
        self.fresh = True
        if mode == "expert":
            from armdata.experts import make_expert

            if self.expert is None:
                self.expert = make_expert(self.env)
            self.expert.reset()
        self.rewards, self.qs, self.states, self.actions = [], [], [], []
        self.demo_rows: list[tuple] = []

    def clean(self) -> np.ndarray:
        """The current observation cleaned with the folder's statistics: the state (D,) the trunk steps on."""
        self.state = self.cleaner(np.asarray(self.obs, dtype=np.float32))
        return self.state

    def step(self, x, prior, command: np.ndarray, q: float, out: Round, final) -> None:
        """Send `command` for the current observation (whose features are x, prior); collect what follows.
        `final()`: the features of the observation after it, when a time limit ends the episode there."""
        if self.keep or self.trace:
            self.states.append(self.state)
            self.actions.append(command.copy())
        self.obs, reward, terminated, truncated, info = self.env.step(command)
        if self.nstep is not None:
            self.nstep.act(x, prior, command, float(reward))
        self.rewards.append(float(reward))
        self.qs.append(q)
        if self.mode == "expert":
            out.demo_steps += 1
        else:
            out.steps += 1
        done = terminated or truncated
        if not done:
            return
        rows = []
        if self.trace:
            self.states.append(self.clean())  # the last observation's, after the last command
        else:
            xf = pf = None
            if truncated and not terminated:  # a time limit: the state after it still has a value to bootstrap from
                xf, pf = final()
            self.nstep.end(terminated, xf, pf)
            rows = self.nstep.take()
        self.finish(bool(info.get("is_success")), str(info.get("reason", "")), truncated and not terminated, out,
                    rows)
        self.obs = None

    def finish(self, success: bool, reason: str, truncated: bool, out: Round, rows: list[tuple]) -> None:
        from policies.dqn.discount import discounted_returns

        mc = discounted_returns(self.rewards, self.gamma)
        demo = self.mode == "expert"
        keep = self.keep and success
        out.episodes.append(EpisodeStats(
            seed=self.seed, demo=demo, success=success, reason=reason, steps=len(self.rewards),
            ret=float(np.sum(self.rewards)), mc=float(mc.mean()), q=float(np.mean(self.qs)), truncated=truncated,
            states=np.stack(self.states[:len(self.actions)]) if keep else None,
            actions=np.stack(self.actions) if keep else None))
        if self.trace:
            from policies.dqn.sequences import Trace

            tr = Trace(states=np.stack(self.states).astype(np.float32), actions=np.stack(self.actions).astype(np.int64),
                       rewards=np.asarray(self.rewards, np.float32), truncated=truncated, demo=demo)
            if not demo:
                out.traces.append(tr)
            elif success:
                out.demo_traces.append(tr)
            return
        if demo:
            self.demo_rows += rows
            if success:  # DQfD keeps demonstrations; a failed expert episode is not one
                out.demo_rows += self.demo_rows
            self.demo_rows = []
        else:
            out.rows += rows


class Worker:
    """A worker process's lanes, the trunk stepping all of them at once, and the Q-head (`worker_main` drives it;
    it also runs in-process for tests)."""

    def __init__(self, spec: ActorSpec, index: int, n_workers: int):
        import torch

        from policies.dqn.folder import load_folder
        from policies.dqn.prior import PretrainedPrior

        torch.set_num_threads(spec.threads)
        self.policy, pre, _ = load_folder(spec.policy_dir)
        self.cfg = self.policy.config
        stats = cleaning_stats(pre)
        self.nvec = list(self.cfg.action_nvec)
        self.lanes = [Lane(spec, stats, index * spec.lanes + i, n_workers * spec.lanes) for i in range(spec.lanes)]
        # one row per lane, each with the memory of its own episode (reset as its episodes end)
        self.prior = (PretrainedPrior(self.policy.model, self.cfg.q_prior) if self.policy.model is not None
                      else None)
        self.rng = np.random.default_rng([spec.seed, index, spec.first_episode, 0xAC7])

    def features(self) -> list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
        """Per lane, its current observation's (features (F,), prior (C,) or None, pretrained command (A,) or
        None), also handed to the lane's n-step bookkeeping: the trunk steps every lane at once, its memory
        advanced by them. A lane without an episode (its quota done) steps on zeros and gets None."""
        states = [lane.clean() if lane.obs is not None else None for lane in self.lanes]
        zero = np.zeros_like(next(x for x in states if x is not None))
        self.batch = np.stack([zero if x is None else x for x in states])  # (B, D): what the trunk and shield read
        if self.prior is None:
            feats = [(x, None, None) if x is not None else None for x in states]
        else:
            feats = self._trunk(states)
        for lane, f in zip(self.lanes, feats):
            if f is not None and lane.nstep is not None:
                lane.nstep.observe(f[0], f[1])
        return feats

    def _trunk(self, states: list[np.ndarray | None]) -> list:
        """The lanes' cleaned states (None: no episode; `self.batch` with zeros there) -> their (h, prior,
        proposal) from one trunk step."""
        import torch

        fresh = [lane.fresh for lane in self.lanes]
        if any(fresh):
            self.prior.reset_lanes(torch.tensor(fresh))
            self.policy.reset_lanes(torch.tensor(fresh))
            for lane in self.lanes:
                lane.fresh = False
        h, prior, proposal = self.prior(torch.from_numpy(self.batch), self.cfg)
        return [(h[i].numpy(), None if prior is None else prior[i].numpy(),
                 None if proposal is None else proposal[i].numpy()) if x is not None else None
                for i, x in enumerate(states)]

    def final(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Lane i's features and prior of the observation it has just reached, memory untouched (`peek`)."""
        import torch

        x = self.lanes[i].clean()
        if self.prior is None:
            return x, None
        states = np.zeros((len(self.lanes), x.size), dtype=np.float32)
        states[i] = x
        h, prior, _ = self.prior.peek(torch.from_numpy(states), self.cfg)
        return h[i].numpy(), None if prior is None else prior[i].numpy()

    def step(self, feats: list, commands: np.ndarray, values: np.ndarray, out: Round) -> None:
        """Every lane with an episode sends its command (the trunk's decoder is told what was sent)."""
        import torch

        if self.prior is not None:
            self.prior.carry(torch.from_numpy(commands))
        for i, (lane, f) in enumerate(zip(self.lanes, feats)):
            if f is not None:
                lane.step(f[0], f[1], commands[i], float(values[i]), out, lambda i=i: self.final(i))

    def collect(self, weights: dict | None, explore: Exploration, steps: int, mode: str = "q",
                keep_episodes: bool = False) -> Round:
        """Every lane takes `steps` env steps (episodes continue across calls; `mode` applies to episodes started
        in this call)."""
        import time

        import torch

        from policies.dqn.losses import chosen_q

        t0 = time.perf_counter()
        if weights is not None:
            self.load(weights)
        out = Round()
        eq = total = 0
        for _ in range(steps):
            for lane in self.lanes:
                if lane.obs is None:
                    lane.start(mode, keep_episodes)
            feats = self.features()
            with torch.no_grad():
                x = torch.from_numpy(np.stack([f[0] for f in feats]))
                prior = None if feats[0][1] is None else torch.from_numpy(np.stack([f[1] for f in feats]))
                q = self.policy.q(x, prior)
                pretrained = None if feats[0][2] is None else torch.from_numpy(np.stack([f[2] for f in feats]))
                greedy = self.policy.act(q, pretrained).numpy()
                values = chosen_q(q, torch.from_numpy(greedy), self.nvec).mean(-1).numpy()
            commands = explore(greedy, self.nvec, self.rng)
            if self.cfg.shield:
                commands = self.shielded(q, commands)
            for i, (lane, (_, _, proposal)) in enumerate(zip(self.lanes, feats)):
                if lane.mode == "expert":
                    commands[i] = np.asarray(lane.expert.act(), dtype=np.int64)
                elif lane.mode == "pretrained":
                    commands[i] = proposal.astype(np.int64)
                elif proposal is not None:
                    eq += int((greedy[i, :-1] == proposal[:-1]).sum())
                    total += len(self.nvec) - 1
            self.step(feats, commands, values, out)
        for lane in self.lanes:  # the transitions completed so far of episodes still running (not demonstrations,
            if lane.mode != "expert" and lane.nstep is not None:  # which are kept only once they succeeded; not
                out.rows += lane.nstep.take()  # traces, sent whole when they end)
        out.agree = (eq, total)
        out.seconds = time.perf_counter() - t0
        out.lane_episodes = max(lane.episode for lane in self.lanes)
        return out

    def load(self, weights: dict) -> None:
        """The learner's weights: {"q": the Q-head's state dict, and with a trunk that learns "model": the trunk's}.
        The lanes' memory is kept across new trunk weights (`PretrainedPrior.reload`)."""
        self.policy.q.load_state_dict(weights["q"])
        if "model" in weights:
            self.policy.model.load_state_dict(weights["model"])
            self.prior.reload()

    def shielded(self, q, commands: np.ndarray) -> np.ndarray:
        """Every lane's command (B, A) through the collision shield, against the observations `features` cleaned
        (a lane without an episode is checked on zeros, and its command is never sent)."""
        import torch

        with torch.no_grad():
            return self.policy.shielded(torch.from_numpy(self.batch), q, torch.from_numpy(commands),
                                        self.prior.scores).numpy()

    def demos(self, episodes_per_lane: int) -> Round:
        """`episodes_per_lane` expert episodes on every lane (after the episodes in progress are dropped), the lanes
        side by side."""
        out = Round()
        left = [episodes_per_lane] * len(self.lanes)
        for i, lane in enumerate(self.lanes):
            lane.obs = None
            if lane.nstep is not None:
                lane.nstep.pending.clear()
            if left[i]:
                lane.start("expert")
        while any(lane.obs is not None for lane in self.lanes):
            feats = self.features()
            commands = np.zeros((len(self.lanes), len(self.nvec)), dtype=np.int64)
            for i, (lane, f) in enumerate(zip(self.lanes, feats)):
                if f is not None:
                    commands[i] = np.asarray(lane.expert.act(), dtype=np.int64)
            self.step(feats, commands, np.full(len(self.lanes), np.nan), out)
            for i, lane in enumerate(self.lanes):
                if feats[i] is not None and lane.obs is None:
                    left[i] -= 1
                    if left[i]:
                        lane.start("expert")
        return out

    def close(self) -> None:
        for lane in self.lanes:
            lane.env.close()


def cleaning_stats(pre):
    """The cleaning statistics in a folder's preprocessor (its `txl_clean_sensors` step)."""
    from policies.txl.processor_txl import CleanSensorsProcessorStep

    steps = [s for s in pre.steps if isinstance(s, CleanSensorsProcessorStep) and s.stats is not None]
    if not steps:
        raise ValueError("the policy folder's preprocessor has no cleaning statistics (txl_clean_sensors): it "
                         "cannot turn raw sensor readings into states")
    return steps[0].stats


def worker_main(conn, spec: ActorSpec, index: int, n_workers: int) -> None:
    """A worker process: build the lanes, then answer ("collect", ...), ("demos", n) and ("close",) messages."""
    from armdata.workers import init_worker

    init_worker()
    try:
        worker = Worker(spec, index, n_workers)
        conn.send(("ready", None))
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", traceback.format_exc()))
        return
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "close":
                break
            try:
                result = worker.collect(*msg[1:]) if msg[0] == "collect" else worker.demos(*msg[1:])
                conn.send(("ok", result))
            except BaseException:  # noqa: BLE001
                conn.send(("error", traceback.format_exc()))
                return
    finally:
        worker.close()


class ActorError(RuntimeError):
    """A worker process failed; the message holds its traceback."""


class ActorPool:
    """`workers` spawn'ed processes (MuJoCo and EGL: no fork), each with `spec.lanes` envs."""

    def __init__(self, spec: ActorSpec, workers: int):
        ctx = multiprocessing.get_context("spawn")
        self.conns, self.procs = [], []
        for i in range(workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=worker_main, args=(child, spec, i, workers), daemon=True)
            p.start()
            self.conns.append(parent)
            self.procs.append(p)
        for c in self.conns:
            self._reply(c)

    def _reply(self, conn):
        try:
            kind, value = conn.recv()
        except EOFError:
            raise ActorError("a worker process died (killed, or out of memory)") from None
        if kind == "error":
            raise ActorError(f"a worker process failed:\n{value}")
        return value

    def send_collect(self, weights: dict | None, explore: Exploration, steps: int, mode: str = "q",
                     keep_episodes: bool = False) -> None:
        for c in self.conns:
            c.send(("collect", weights, explore, steps, mode, keep_episodes))

    def send_demos(self, episodes_per_lane: int) -> None:
        for c in self.conns:
            c.send(("demos", episodes_per_lane))

    def receive(self) -> list[Round]:
        return [self._reply(c) for c in self.conns]

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(("close",))
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()

    def __enter__(self) -> ActorPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def stack_rows(rows: list[tuple], with_prior: bool) -> dict[str, np.ndarray]:
    """`NStep` rows -> `replay.Replay.add`'s fields."""
    x, prior, command, ret, disc, x_next, prior_next = zip(*rows)
    out = {"x": np.stack(x), "action": np.stack(command).astype(np.int64), "ret": np.asarray(ret, np.float32),
           "disc": np.asarray(disc, np.float32), "x_next": np.stack(x_next)}
    if with_prior:
        out["prior"], out["prior_next"] = np.stack(prior), np.stack(prior_next)
    return out
