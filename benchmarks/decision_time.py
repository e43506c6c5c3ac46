"""End-to-end decision time (paper 4.2) of the shipped policy folders: raw sensor vector in, command out.

    python benchmarks/decision_time.py [--episodes 5] [--cases grasp path_planning ...] [--parts] [--threads 1]

Cases: every folder in pretrained/ as saved, and `path_planning` with `--policy.shield=false` (`path_planning:
noshield`), the setting of the README's "policy alone" figures. Each case runs `--episodes` closed-loop episodes on
the folder's held-out seeds (the first ones of its closed_loop.json) through `armdata.eval.evaluate`, on one torch
thread, by each of two routes, episode by episode in alternating order (seed 1 by one route then the other, seed 2
the other way round, ...), each decision timed by the eval loop (`EpisodeResult.step_ms`, as `armdata eval`
reports it):

  controller  `TXLController.__call__`, what `armdata eval` runs: the fused processors
              (`processor_txl.FusedProcessors`) and select_action, in inference mode;
  pipeline    the same decision through the generic LeRobot pipelines (`TXLController.pipeline_call`:
              preprocessor -> select_action -> postprocessor), the route before the fused processors: the baseline,
              measured in the same run.

The env is deterministic, so both routes see the same raw vectors; their commands must be equal at every step
(else exit status 1). Two network-only columns: `network in loop`, the networks' `TXLStepper.step` (input encoders
included) timed inside the controller route's decisions (cold caches: the simulator ran in between), and `network
warm`, every state of those episodes replayed through fresh one-step engines in a tight loop (the mirror lanes as
select_action stacks them), as benchmarks/decision_latency.py measures the network.

Prints one table: per case, steps, then p50 / mean / p99 ms of each route and of the network alone.

`--parts`: also the breakdown of both routes, ms per decision (mean over steps) per part: the observation dict,
the generic pipeline's own overhead, the cleaning, the network's input encoders and its layers, the mixture pick
and chunk ensemble, the mirror lanes, the expected-change decoder, the collision shield, the postprocessor, and
what is left (calls, grad-mode switches). Measured by timers around each part (each adds ~1 us), on the raw
vectors of the closed-loop episodes replayed open loop, episode by episode alternating the routes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CASES = {  # name -> (folder, acting overrides)
    "grasp": ("pretrained/grasp", {}),
    "path_planning": ("pretrained/path_planning", {}),
    "path_planning:noshield": ("pretrained/path_planning", {"shield": False}),
    "path_planning_ensemble": ("pretrained/path_planning_ensemble", {}),
}


def pipeline_call(ctrl, raw, frames=None) -> np.ndarray:
    """The generic LeRobot route (`TXLController.pipeline_call`, spelled out so that it runs on older trees too)."""
    return ctrl.post(ctrl.policy.select_action(ctrl.pre(ctrl.observation(raw, frames))))[0].numpy()


class Recorder:
    """A `Controller` around one route of a TXLController: the commands and raw vectors of each episode."""

    def __init__(self, ctrl, route: str):
        self.ctrl, self.route = ctrl, route
        self.cameras, self.image_size = ctrl.cameras, ctrl.image_size
        self.raws: list[list[np.ndarray]] = []
        self.commands: list[list[np.ndarray]] = []
        self.network_ms: list[float] = []  # per decision, the networks' steps (`NET` timer)

    def check_channels(self, names):
        self.ctrl.check_channels(names)

    def reset(self):
        self.ctrl.reset()
        self.raws.append([])
        self.commands.append([])

    def __call__(self, raw, frames=None):
        NET[0] = 0.0
        out = self.ctrl(raw, frames) if self.route == "controller" else pipeline_call(self.ctrl, raw, frames)
        self.network_ms.append(NET[0] * 1e3)
        self.raws[-1].append(np.array(raw, copy=True))
        self.commands[-1].append(out)
        return out


NET = [0.0]  # seconds in TXLStepper.step during the current decision


def time_the_network() -> None:
    from policies.txl.stepper import TXLStepper

    step = TXLStepper.step

    def timed(self, *a, **k):
        t0 = time.perf_counter()
        try:
            return step(self, *a, **k)
        finally:
            NET[0] += time.perf_counter() - t0

    TXLStepper.step = timed


def network_ms(ctrl, episodes: list[list[np.ndarray]]) -> np.ndarray:
    """Per step: every network's `TXLStepper.step` on that step's state (with the mirror lanes), nothing else."""
    from armdata.constants import OBS_STATE
    from policies.txl.stepper import TXLStepper

    pol, cfg = ctrl.policy, ctrl.policy.config
    models = [pol.model, *(m.model for m in pol.members or ())]
    lanes = 2 if cfg.mirror else 1
    steppers = [TXLStepper(m, batch_size=lanes) for m in models]
    out = []
    with torch.inference_mode():
        for raws in episodes:
            ctrl.reset()
            for s in steppers:
                s.reset()
            for raw in raws:
                x = ctrl.pre(ctrl.observation(raw))[OBS_STATE]
                if cfg.mirror:
                    x = torch.cat([x, pol.mirror_view.states(x, cfg)])
                t0 = time.perf_counter()
                for s in steppers:
                    s.step(x)
                out.append((time.perf_counter() - t0) * 1e3)
    return np.array(out)


def stats(ms) -> tuple[float, float, float]:
    ms = np.asarray(ms)
    return float(np.median(ms)), float(ms.mean()), float(np.percentile(ms, 99))


# --- --parts: timers around each part ---------------------------------------------------------------------------
PARTS: dict[str, float] = defaultdict(float)


def _timed(owner, attr: str, label):
    fn = getattr(owner, attr)

    def wrapper(self, *a, **k):
        name = label(self) if callable(label) else label
        t0 = time.perf_counter()
        try:
            return fn(self, *a, **k)
        finally:
            PARTS[name] += time.perf_counter() - t0

    wrapper.__wrapped__ = fn
    setattr(owner, attr, wrapper)


def install_timers() -> None:
    """Timers on the classes (before any controller is built: the stepper binds the model's `inputs`)."""
    from lerobot.processor import DataProcessorPipeline

    from armdata.cleaning import OnlineCleaner
    from policies.txl import acting, controller, modeling_txl, network, processor_txl, stepper

    _timed(controller.TXLController, "observation", "obs")
    _timed(DataProcessorPipeline, "__call__", lambda p: "pre" if "pre" in p.name else "post")
    _timed(OnlineCleaner, "__call__", "clean")
    if hasattr(processor_txl, "FusedProcessors"):
        _timed(processor_txl.FusedProcessors, "batch", "pre")
        _timed(processor_txl.FusedProcessors, "command", "post")
    _timed(modeling_txl.TXLPolicy, "select_action", "select_action")
    _timed(modeling_txl.TXLPolicy, "step_scores", "step_scores")
    _timed(acting.NetworkActor, "__call__", "actor")
    _timed(stepper.TXLStepper, "step", "network")
    _timed(network.TransformerXL, "inputs", "inputs")
    _timed(acting.ChunkEnsembler, "__call__", "chunks")
    _timed(acting.ExpectedDecoder, "propose", "decoder")
    _timed(acting.ExpectedDecoder, "carry", "decoder")
    _timed(acting.CollisionShield, "__call__", "shield")


ROWS = [  # (row, how it is derived from the inclusive timers)
    ("observation dict + tensor", lambda p: p["obs"]),
    ("pipeline machinery (pre)", lambda p: p["pre"] - p["clean"]),
    ("cleaning (OnlineCleaner)", lambda p: p["clean"]),
    ("network: input encoders", lambda p: p["inputs"]),
    ("network: layers + head", lambda p: p["network"] - p["inputs"]),
    ("mixture pick, call", lambda p: p["actor"] - p["network"] - p["chunks"]),
    ("chunk ensemble", lambda p: p["chunks"]),
    ("mirror lanes + mean", lambda p: p["step_scores"] - p["actor"]),
    ("decoder (expected)", lambda p: p["decoder"]),
    ("shield", lambda p: p["shield"]),
    ("select_action rest", lambda p: p["select_action"] - p["step_scores"] - p["decoder"] - p["shield"]),
    ("postprocess", lambda p: p["post"]),
    ("controller rest", lambda p: p["total"] - p["obs"] - p["pre"] - p["select_action"] - p["post"]),
    ("total", lambda p: p["total"]),
]


def parts(fast, ref, episodes: list[list[np.ndarray]]) -> dict[str, dict[str, float]]:
    """Mean ms per decision of each ROWS part, for both routes, episodes replayed open loop, routes alternating."""
    sums = {r: defaultdict(float) for r in ("controller", "pipeline")}
    steps = 0
    for i, raws in enumerate(episodes):
        routes = [("controller", fast), ("pipeline", ref)]
        for name, ctrl in (routes if i % 2 == 0 else routes[::-1]):
            ctrl.reset()
            for raw in raws:
                PARTS.clear()
                t0 = time.perf_counter()
                ctrl(raw) if name == "controller" else pipeline_call(ctrl, raw)
                PARTS["total"] += time.perf_counter() - t0
                for row, f in ROWS:
                    sums[name][row] += f(PARTS)
        steps += len(raws)
    return {r: {row: 1e3 * v / steps for row, v in s.items()} for r, s in sums.items()}


def run_case(case: str, episodes: int, want_parts: bool):
    from armdata.eval import evaluate
    from armdata.eval.loop import policy_env_config
    from policies.txl.controller import TXLController

    folder, overrides = CASES[case]
    folder = REPO / folder
    seeds = [int(e["seed"]) for e in json.loads((folder / "closed_loop.json").read_text())["episodes"][:episodes]]
    env = policy_env_config(folder)
    fast = TXLController(folder, overrides=dict(overrides))
    ref = TXLController(folder, overrides=dict(overrides))
    routes = {"controller": Recorder(fast, "controller"), "pipeline": Recorder(ref, "pipeline")}
    ms = {"controller": [], "pipeline": []}
    for i, seed in enumerate(seeds):
        for name in (list(routes) if i % 2 == 0 else list(routes)[::-1]):
            ms[name] += evaluate(routes[name], env, [seed], threads=1).episodes[0].step_ms
    a, b = routes["controller"], routes["pipeline"]
    mismatches = sum(len(x) != len(y) or not all(np.array_equal(u, v) for u, v in zip(x, y))
                     for x, y in zip(a.commands, b.commands))
    row = {"case": case, "steps": len(ms["controller"]), "mismatches": mismatches,
           "controller": stats(ms["controller"]), "pipeline": stats(ms["pipeline"]),
           "network_loop": stats(a.network_ms), "network": stats(network_ms(ref, a.raws)),
           "fused": getattr(fast, "fused", None) is not None}
    if want_parts:
        row["parts"] = parts(fast, ref, a.raws)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--parts", action="store_true", help="also the per-part breakdown of both routes")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.parts:
        install_timers()
    time_the_network()
    rows = [run_case(c, args.episodes, args.parts) for c in args.cases]
    print(f"\ndecision time, ms per decision on {torch.get_num_threads()} torch thread(s), {args.episodes} "
          "closed-loop episodes per case and route (p50 / mean / p99)")
    cols = [("controller", "controller (fused)"), ("pipeline", "pipeline (generic)"),
            ("network_loop", "network in loop"), ("network", "network warm")]
    print(f"{'case':<24}{'steps':>6}" + "".join(f"  {title:>22}" for _, title in cols) + "  same commands")
    for r in rows:
        cells = "".join("  {:6.3f} {:6.3f} {:8.3f}".format(*r[k]) if k in r and r[k] else f"  {'-':>22}"
                        for k, _ in cols)
        same = "yes" if not r["mismatches"] else f"NO: {r['mismatches']} episodes differ"
        print(f"{r['case']:<24}{r['steps']:>6}{cells}  {same}")
    if args.parts:
        print("\nper part, ms per decision (mean over steps; timers add ~1 us each): controller / pipeline")
        print(f"{'part':<28}" + "".join(f"{r['case'][:22]:>24}" for r in rows))
        for row, _ in ROWS:
            print(f"{row:<28}" + "".join(
                f"{r['parts']['controller'][row]:>11.3f} /{r['parts']['pipeline'][row]:>7.3f}    " for r in rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 1 if any(r["mismatches"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
