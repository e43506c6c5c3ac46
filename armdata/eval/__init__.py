"""Closed-loop evaluation behind one seam: any controller (a policy folder, a fine-tuned Q-policy, a scripted
baseline, the expert) drives its task's environment through the same loop.

- `controller`: the `Controller` protocol (reset at an episode start; raw sensors in, int64 command out);
  `FolderController`, a policy folder loaded by a `ControllerLoader` as a (picklable) controller factory.
- `loop`: `evaluate(controller, env_config, seeds, workers=N)` -> `ClosedLoopResult` of `EpisodeResult`s.
- `seeds`: held-out seeds (`held_out_seeds`, skipping a folder's `training_seeds`, or for a baseline every
  `known_training_seeds`).
- `expert`: the task's scripted expert as a controller (`ExpertController`).
- `baselines`: the controllers `armdata eval NAME` knows by name (`BASELINES`, `register_baseline`).
- `info`: `eval_info.json`, lerobot-eval's layout plus our fields (`eval_info`, `wilson_interval`).
- `command`: the `armdata eval` command.

`armdata` never imports `policies`: a policy package implements the protocol and its command line wires it in
(`armdata eval FOLDER`, `python -m policies.txl.closed_loop`).
"""

from armdata.eval.baselines import BASELINES, Baseline, get_baseline, register_baseline
from armdata.eval.controller import Controller, ControllerLoader, FolderController, render_frames
from armdata.eval.expert import ExpertController
from armdata.eval.info import eval_info, wilson_interval, write_eval_info
from armdata.eval.loop import ClosedLoopResult, EpisodeResult, evaluate, policy_env_config
from armdata.eval.seeds import (
           HELD_OUT_SEED,
           dataset_seeds,
           held_out_seeds,
           known_training_seeds,
           training_seeds,
)

__all__ = ["BASELINES", "HELD_OUT_SEED", "Baseline", "ClosedLoopResult", "Controller", "ControllerLoader",
           "EpisodeResult", "ExpertController", "FolderController", "dataset_seeds", "eval_info", "evaluate",
           "get_baseline", "held_out_seeds", "known_training_seeds", "policy_env_config", "register_baseline",
           "render_frames", "training_seeds", "wilson_interval", "write_eval_info"]
