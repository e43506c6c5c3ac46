"""`armdata` command line: thin dispatch to each subcommand's `main(argv) -> int`.

Subcommand modules are imported lazily, so `armdata validate` does not pay for torch and `armdata --help` is instant.

This is the one module of `armdata` that may import `policies` (ruff's banned-api rule TID251 enforces it): it
wires the policy package into armdata's seams, e.g. `armdata build --dagger.policy=...` and `armdata eval FOLDER`
get `load_txl_controller` as their `controller_loader`.
"""

from __future__ import annotations

import importlib
import sys

# name -> (module, one-line help). Each module defines `main(argv: list[str]) -> int`.
COMMANDS: dict[str, tuple[str, str]] = {
    "build": ("armdata.dataset.build", "build a LeRobot v3 dataset from a recipe (scripted demonstrations)"),
    "merge": ("armdata.dataset.merge", "join the shards of `armdata build --shard=I/N` into the whole dataset"),
    "validate": ("armdata.dataset.validate", "check every invariant of a dataset on disk"),
    "migrate": ("armdata.dataset.migrate", "rewrite a dataset of the older layout (armdata/1) in the current one"),
    "inspect": ("armdata.dataset.inspect", "box plots and a summary of raw vs cleaned sensor data"),
    "view": ("armdata.viz.view", "show episodes in rerun (or --save a .rrd)"),
    "pretrain": ("policies.txl.train", "pretrain a Transformer-XL policy with cross-entropy on a dataset"),
    "finetune": ("policies.dqn.train", "fine-tune a pretrained Transformer-XL folder as a DQN, online in the simulator"),
    "ensemble": ("policies.txl.ensemble", "join trained policy folders of one model into one ensemble folder"),
    "experts": ("armdata.experts.evaluate", "measure scripted-expert success over many seeds"),
    "eval": ("armdata.eval.command", "a policy folder or a baseline on held-out seeds -> eval_info.json"),
    "train-baseline": ("armdata.baselines.qlearning", "train a learning baseline (qlearning) on seeds < 1,000,000"),
    "report": ("armdata.eval.report", "Tables 3-4 and Figure 6 from eval_info.json files (or run a --suite first)"),
}


def load_txl_controller(path: str, acting: dict):
    """`armdata.eval.ControllerLoader` for Transformer-XL folders, and for the Q-policy folders `armdata finetune`
    writes (config type "txl_dqn"), dispatched on the folder's config type (module-level: it pickles by reference
    into build workers; policies is imported on the first load, so a build without DAgger never imports it)."""
    from policies.dqn.folder import POLICY_TYPE, folder_type

    if folder_type(path) == POLICY_TYPE:  # None (no readable config): the Transformer-XL loader says what is wrong
        from policies.dqn.controller import load_controller
    else:
        from policies.txl.controller import load_controller

    return load_controller(path, acting)


# name -> keyword arguments its `main` takes besides argv: the policy side wired into armdata's seams
WIRING: dict[str, dict] = {
    "build": {"controller_loader": load_txl_controller},
    "eval": {"controller_loader": load_txl_controller},
    "report": {"controller_loader": load_txl_controller},
}


def _usage() -> str:
    lines = ["usage: armdata COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `armdata COMMAND --help` for the options of one command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"armdata: unknown command {name!r}; choose one of: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest, **WIRING.get(name, {})) or 0)


if __name__ == "__main__":
    sys.exit(main())
