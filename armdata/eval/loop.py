"""The closed loop: one controller drives its task's environment from raw sensor readings, episode by episode.

    res = evaluate(controller, env_config, held_out_seeds(20, exclude=training_seeds(folder)))
    res = evaluate(ExpertController, env_config, seeds)     # a factory: called with the env
    res = evaluate(ExpertController, env_config, seeds, workers=2)   # episodes split over 2 processes

Every kind of controller runs through `evaluate` (`armdata.eval.controller.Controller`); success is the env's
`is_success`. Each episode records its length, end reason, summed and largest reward and the wall time of every
decision (`EpisodeResult.step_ms`: from the raw observation handed over to the command returned, the controller's
preprocessing and its cameras' rendering included); with `record=True` also every frame (`EpisodeResult.rollout`,
an `armdata.rollout.Episode` the rerun logger takes) and what the controller scored (`Controller.output`).
Diagnostics for imitation, with the task's scripted expert beside the controller: `agreement` (per joint, how
often the controller's command equals the expert's answer in the states the *controller* reached),
`expert_steps=K` (the expert acts for the first K steps, the controller sees every observation, then takes over),
`by_plan` (the expert tells how it would plan each scene and never acts).

`workers=N > 1` runs the episodes in N fresh ('spawn') processes, each building its env and its controller once;
the results come back in seed order and equal a one-process run's (each episode starts from `env.reset(seed)`
and `controller.reset()`), decision times aside.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from armdata.eval.controller import Controller, render_frames

# the fields of an episode in `closed_loop.json` (`ClosedLoopResult.record`), in this order
RECORD_FIELDS = ("seed", "success", "steps", "reason", "agreement", "plan")


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    reason: str  # the env's end reason of a failed episode ("" on success and at the time limit)
    agreement: list[float] | None = None  # per joint: controller command == expert's answer, over the steps
    plan: str = ""  # with by_plan: how the task's expert planned this scene (its `method`)
    sum_reward: float = 0.0  # the env's rewards summed over the episode
    max_reward: float = 0.0  # the largest reward of one step
    step_ms: list[float] = field(default_factory=list)  # wall time of each decision (ms)
    reset_ms: float = 0.0  # wall time of the controller's reset at the episode start (the expert plans there)
    rollout: object | None = None  # with record=True: the episode's frames, an `armdata.rollout.Episode`
    output: tuple[str, list[np.ndarray]] | None = None  # with record=True: (kind, per action dim (T, K_d))
    task_info: dict = field(default_factory=dict)  # the task's `outcome()` at the last step (info["task"])

    @property
    def failure(self) -> str:
        """Why it failed ("" if it succeeded): the env's reason, or "timeout" when it ran out of time."""
        return "" if self.success else (self.reason or "timeout")


@dataclass
class ClosedLoopResult:
    task: str
    episodes: list[EpisodeResult] = field(default_factory=list)
    seconds: float = 0.0
    decision_ms: float = 0.0  # median wall time of one controller call (rendering its frames included)
    workers: int = 1  # processes the episodes ran in
    threads: int | None = None  # torch threads each controller ran on (None: not set by the loop)

    @property
    def success_rate(self) -> float:
        return float(np.mean([e.success for e in self.episodes])) if self.episodes else float("nan")

    @property
    def step_ms(self) -> np.ndarray:
        """(total steps,) every decision's wall time (ms), episode after episode."""
        return np.asarray([t for e in self.episodes for t in e.step_ms], dtype=np.float64)

    @property
    def failures(self) -> dict[str, int]:
        """Failed episodes per cause (`EpisodeResult.failure`), in the order the causes first occur."""
        counts: dict[str, int] = {}
        for e in self.episodes:
            if not e.success:
                counts[e.failure] = counts.get(e.failure, 0) + 1
        return counts

    @property
    def heading(self) -> dict[str, int] | None:
        """For tasks that report a cued target and the one a reach heads for (DelayedReach's `outcome`): episodes
        that headed for the cued target, for another one, or never left home; None for other tasks. This tells a
        wrong choice (memory) from a clumsy reach (control)."""
        infos = [e.task_info for e in self.episodes if "cued" in e.task_info and "heading" in e.task_info]
        if not infos:
            return None
        out = {"cued": 0, "other": 0, "none": 0}
        for i in infos:
            out["none" if i["heading"] is None else "cued" if i["heading"] == i["cued"] else "other"] += 1
        return out

    def summary(self) -> str:
        n, k = len(self.episodes), sum(e.success for e in self.episodes)
        fails = ", ".join(f"{r}: {c}" for r, c in sorted(self.failures.items(), key=lambda x: -x[1]))
        out = (f"{self.task}: {k}/{n} successful ({100 * k / max(n, 1):.1f} %), mean length "
               f"{np.mean([e.steps for e in self.episodes]):.0f} steps, decision {self.decision_ms:.2f} ms median, "
               f"{self.seconds:.0f} s" + (f"; failures: {fails}" if fails else ""))
        plans: dict[str, list[int]] = {}
        for e in self.episodes:
            if e.plan:
                plans.setdefault(e.plan, [0, 0])
                plans[e.plan][0] += e.success
                plans[e.plan][1] += 1
        if plans:
            out += "\nsuccess by the expert's plan: " + ", ".join(
                f"{m} {k}/{n} ({100 * k / n:.0f} %)" for m, (k, n) in sorted(plans.items(), key=lambda x: -x[1][1]))
        head = self.heading
        if head is not None:
            out += (f"\nheaded for the cued target in {head['cued']}/{sum(head.values())} episodes "
                    f"({head['other']} for another target, {head['none']} never left home)")
        agree = self.agreement
        if agree is not None:
            out += "\non-policy agreement with the expert, per joint: " + " ".join(f"{a:.2f}" for a in agree)
        return out

    @property
    def agreement(self) -> list[float] | None:
        """Per-joint agreement over all steps of all episodes (None when not measured)."""
        per = [(e.agreement, e.steps) for e in self.episodes if e.agreement is not None]
        if not per:
            return None
        return np.average([a for a, _ in per], axis=0, weights=[n for _, n in per]).tolist()

    def record(self, **how) -> dict:
        """The result as `closed_loop.json` holds it, with `how` it was run (the command line's `policies`, `seed`,
        `policy_overrides`, `env_overrides`, `expert_steps`) so that a recorded figure can be rerun exactly."""
        return {"task": self.task, "success_rate": self.success_rate, "decision_ms": self.decision_ms,
                "seconds": self.seconds, **how, "agreement": self.agreement,
                "episodes": [{k: getattr(e, k) for k in RECORD_FIELDS} for e in self.episodes]}


def policy_env_config(policy_dir: str | Path, overrides: list[str] | None = None):
    """The EnvConfig of a policy folder's training dataset (its recipe's `env` block, kept in
    <folder>/training/dataset_meta.json; the defaults without one), with `--field=value` overrides."""
    import tempfile

    import draccus

    from armdata.config import EnvConfig, rederived_env_block

    meta_file = Path(policy_dir) / "training" / "dataset_meta.json"
    env = {}
    if meta_file.is_file():
        env = json.loads(meta_file.read_text()).get("armdata", {}).get("recipe", {}).get("env", {}) or {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "env.json"
        path.write_text(json.dumps(rederived_env_block(env, list(overrides or []))))
        with draccus.config_type("json"):
            return draccus.parse(EnvConfig, config_path=str(path), args=list(overrides or []))


@dataclass(frozen=True)
class _Options:
    """How each episode runs (picklable: it travels to the worker processes)."""

    agreement: bool = False
    expert_steps: int = 0
    by_plan: bool = False
    record: bool = False
    threads: int | None = None


def evaluate(controller: Controller | Callable[..., Controller], env_config, seeds: list[int], *,
             progress: bool = False, agreement: bool = False, expert_steps: int = 0, by_plan: bool = False,
             workers: int = 1, threads: int | None = None, record: bool = False) -> ClosedLoopResult:
    """Run `controller` in `env_config`'s environment, one episode per seed; episodes come back in seed order.

    `controller`: a `Controller`, or a factory called once with the environment (a class such as
    `ExpertController`, or a function `env -> Controller`).
    `agreement`: also ask the task's expert what it would command in every state reached (per-joint agreement);
    `expert_steps`: the expert acts for the first K steps, the controller after (it sees every observation);
    `by_plan`: record how the expert planned each scene (`EpisodeResult.plan`; experts without a `method`: "").
    `workers`: processes to split the episodes over (> 1 needs a factory that pickles: a module-level class or
    function, or an instance of one such as `FolderController`); `threads`: torch threads each controller runs on
    (None: as they are); `record`: keep every episode's frames and the controller's outputs (for rerun)."""
    if not (isinstance(expert_steps, int) and expert_steps >= 0):
        raise ValueError(f"expert_steps={expert_steps!r} is invalid: an integer >= 0")
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers={workers!r} is invalid: an integer >= 1")
    if threads is not None and not (isinstance(threads, int) and threads >= 1):
        raise ValueError(f"threads={threads!r} is invalid: an integer >= 1, or None")
    opts = _Options(agreement, expert_steps, by_plan, record, threads)
    task = env_config.task.name
    if workers > 1 and len(seeds) > 1:
        if _is_instance(controller):
            raise ValueError(f"workers={workers} needs a controller factory each worker process calls (a class or "
                             f"a module-level function of the env), not the instance {controller!r}")
        return _evaluate_in_workers(controller, env_config, seeds, opts, workers, progress, task)
    t_start = time.perf_counter()
    with _Session(controller, env_config, opts) as session, _Progress(len(seeds), task, progress) as bar:
        episodes = []
        for seed in seeds:
            episodes.append(session.episode(seed))
            bar.update(episodes[-1])
    return _result(task, episodes, time.perf_counter() - t_start, 1, session.threads)


def _is_instance(controller) -> bool:
    return isinstance(controller, Controller) and not isinstance(controller, type)


class _Session:
    """One process's env, controller (and the expert for diagnostics), made once and reused episode after episode;
    the controller's channels are checked before the first episode."""

    def __init__(self, controller, env_config, opts: _Options):
        from armdata.envs import make_env

        self.opts = opts
        self.env = make_env(env_config)
        try:
            self.ctrl = controller if _is_instance(controller) else controller(self.env)
            self.expert = None
            if opts.agreement or opts.expert_steps or opts.by_plan:
                from armdata.experts import make_expert

                self.expert = make_expert(self.env)
            self.ctrl.check_channels(self.env.unwrapped.sensor_names)
        except BaseException:
            self.env.close()
            raise
        self.threads = None  # torch threads the controller runs on; None: it does not use torch
        self._prev_threads = None
        if opts.threads is not None and "torch" in sys.modules:  # (a controller that uses torch has loaded it)
            import torch

            self._prev_threads = torch.get_num_threads()
            torch.set_num_threads(opts.threads)
            self.threads = torch.get_num_threads()
        if opts.record and hasattr(self.ctrl, "keep_output"):
            self.ctrl.keep_output = True  # the controller keeps what it scored at each call (`output()`)

    def close(self) -> None:
        if self._prev_threads is not None:
            import torch

            torch.set_num_threads(self._prev_threads)
        if self.opts.record and hasattr(self.ctrl, "keep_output"):
            self.ctrl.keep_output = False
        self.env.close()

    def __enter__(self) -> _Session:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def episode(self, seed: int) -> EpisodeResult:
        """One episode from `env.reset(seed)`: the controller drives (the expert for the first `expert_steps`)."""
        env, ctrl, expert, opts = self.env, self.ctrl, self.expert, self.opts
        obs, info = env.reset(seed=seed)
        t0 = time.perf_counter()
        ctrl.reset()
        reset_ms = (time.perf_counter() - t0) * 1e3
        if expert is not None and (opts.agreement or opts.expert_steps):
            expert.reset()
        elif expert is not None:  # by_plan alone: only the kind of plan, the expert never acts
            expert.plan_kind()
        plan = str(getattr(expert, "method", "")) if opts.by_plan else ""
        frames = _Frames(env, ctrl) if opts.record else None
        steps, terminated, truncated = 0, False, False
        same, times, rewards = [], [], []
        while not (terminated or truncated):
            t0 = time.perf_counter()
            seen = render_frames(env, ctrl)
            action = ctrl(obs, seen)  # (rendering counts: it is part of the decision)
            times.append((time.perf_counter() - t0) * 1e3)
            if frames is not None:
                frames.before_step(obs, seen)
            if expert is not None and (opts.agreement or steps < opts.expert_steps):
                answer = expert.act()  # (feedback experts read the env's current command: ask every step)
                same.append(action[:-1] == answer[:-1])
                if steps < opts.expert_steps:
                    action = answer
            obs, reward, terminated, truncated, info = env.step(action)
            rewards.append(float(reward))
            if frames is not None:
                frames.after_step(action, reward, info)
            steps += 1
        success = bool(info.get("is_success"))
        res = EpisodeResult(seed, success, steps, "" if success else str(info.get("reason", "")),
                            np.mean(same, axis=0).tolist() if opts.agreement else None, plan,
                            sum_reward=float(np.sum(rewards)), max_reward=float(np.max(rewards)), step_ms=times,
                            reset_ms=reset_ms, task_info=dict(info.get("task") or {}))
        if frames is not None:
            res.rollout, res.output = frames.episode(seed, success, res.reason)
        return res


class _Frames:
    """One episode's frames (`armdata.rollout.EpisodeRecorder`), with the controller's per-step outputs when it
    keeps them."""

    def __init__(self, env, ctrl):
        from armdata.rollout import EpisodeRecorder

        self.recorder, self.ctrl = EpisodeRecorder(env), ctrl
        self.outputs: list[list[np.ndarray]] = []
        self.kind = ""

    def before_step(self, obs, seen) -> None:
        self.recorder.observe(np.asarray(obs, np.float32), seen)
        out = self.ctrl.output() if getattr(self.ctrl, "keep_output", False) else None
        if out is not None:
            self.kind = out[0]
            self.outputs.append([np.asarray(a, np.float32) for a in out[1]])

    def after_step(self, action, reward, info) -> None:
        self.recorder.act(np.asarray(action, np.int64), reward, info)

    def episode(self, seed: int, success: bool, reason: str):
        ep, o = self.recorder.episode(seed, success, reason), self.outputs
        output = None
        if len(o) == len(self.recorder):  # per action dim: (T, K_d)
            output = (self.kind, [np.stack([step[d] for step in o]) for d in range(len(o[0]))])
        return ep, output


class _Progress:
    """A tqdm bar over episodes showing the success so far (nothing when disabled)."""

    def __init__(self, total: int, task: str, enabled: bool):
        self.bar, self.done, self.ok = None, 0, 0
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=f"closed loop {task}", unit="ep", file=sys.stderr, dynamic_ncols=True)

    def update(self, ep: EpisodeResult) -> None:
        self.done += 1
        self.ok += bool(ep.success)
        if self.bar is not None:
            self.bar.set_postfix(success=f"{self.ok}/{self.done} ({self.ok / self.done:.0%})", refresh=False)
            self.bar.update(1)

    def __enter__(self) -> _Progress:
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()


def _result(task: str, episodes: list[EpisodeResult], seconds: float, workers: int,
            threads: int | None) -> ClosedLoopResult:
    res = ClosedLoopResult(task=task, episodes=episodes, seconds=seconds, workers=workers, threads=threads)
    times = res.step_ms
    res.decision_ms = float(np.median(times)) if times.size else 0.0
    return res


# --- worker processes ---------------------------------------------------------------------------------------------
_SESSIONS: dict[str, _Session] = {}  # per worker process: run id -> its session (env + controller, made once)


def _worker_episode(run: str, controller, env_config, opts: _Options, seed: int) -> tuple[EpisodeResult, int | None]:
    """One episode in a worker process, with the session this run made there on its first episode; and the torch
    threads its controller runs on."""
    if run not in _SESSIONS:
        _SESSIONS[run] = _Session(controller, env_config, opts)
    return _SESSIONS[run].episode(seed), _SESSIONS[run].threads


def _evaluate_in_workers(controller, env_config, seeds: list[int], opts: _Options, workers: int, progress: bool,
                         task: str) -> ClosedLoopResult:
    import concurrent.futures as cf
    import multiprocessing

    from armdata.workers import init_worker

    run = uuid.uuid4().hex
    t_start = time.perf_counter()
    pool = cf.ProcessPoolExecutor(max_workers=min(workers, len(seeds)), initializer=init_worker,
                                  mp_context=multiprocessing.get_context("spawn"))  # MuJoCo + EGL: no fork
    results: dict[int, EpisodeResult] = {}
    threads = None
    try:
        with _Progress(len(seeds), task, progress) as bar:
            futures = {pool.submit(_worker_episode, run, controller, env_config, opts, s): i
                       for i, s in enumerate(seeds)}
            for f in cf.as_completed(futures):
                results[futures[f]], threads = f.result()
                bar.update(results[futures[f]])
    except BaseException:
        for p in list((pool._processes or {}).values()):  # stop the episodes in flight (Ctrl-C, an error)
            with contextlib.suppress(Exception):
                p.kill()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return _result(task, [results[i] for i in range(len(seeds))], time.perf_counter() - t_start, workers, threads)
