"""`armdata ensemble`: join trained policy folders of one model into one ensemble policy folder.

    armdata ensemble --policy=out/pp_a --policy=out/pp_b --policy=out/pp_c --output=out/pp_ens

The members must be the same model with the same processors (the same recipe, trained apart: another training seed
or schedule), so that one preprocessor feeds them all. The folder written is an ordinary hub-style policy folder:
config.json with `ensemble` = the number of members, one model.safetensors with every network (the first's as
model.*, the others' as members.<i>.model.*), the first member's processor files, and in training/ the first's
dataset_meta.json with every member's training seeds (so that `closed_loop` holds them all out), ensemble.json
naming the members, and each member's training report under member_<i>/. It acts like
`python -m policies.txl.closed_loop --policy=A --policy=B ...` (`closed_loop.EnsembleController`) with the first
member's acting fields (decode, shield, chunk_decay, ...), and lerobot's `from_pretrained` loads it like any folder.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from pathlib import Path

from policies.txl.folder import PolicyFolderError

REPORT_FILES = ("history.json", "loss_curve.png", "lr_table.md", "pretrain_config.json")


def join_folders(dirs: list[str | Path], output: str | Path, force: bool = False) -> Path:
    """Write the ensemble folder of policy folders `dirs` at `output` (into a sibling temp folder, then renamed, so
    a failure leaves nothing half-written). PolicyFolderError names a folder that does not fit."""
    from lerobot.configs.policies import PreTrainedConfig

    from armdata.eval.seeds import training_seeds
    from policies.txl.configuration_txl import ACTING_FIELDS, TXLConfig
    from policies.txl.folder import load_policy_folder, save_policy_folder
    from policies.txl.modeling_txl import TXLPolicy

    dirs, out = [Path(d) for d in dirs], Path(output)
    if len(dirs) < 2:
        raise PolicyFolderError(f"an ensemble needs at least 2 policy folders, got {len(dirs)}")
    if out.resolve() in {d.resolve() for d in dirs}:
        raise PolicyFolderError(f"output={str(out)!r} is one of the members: write the ensemble elsewhere")
    if out.exists() and not force:
        raise PolicyFolderError(f"output={str(out)!r} exists: choose another folder, or pass --force to replace it")
    loaded = [load_policy_folder(d) for d in dirs]
    first_cfg = loaded[0][0].config
    # the model and its inputs must match; acting fields may differ (the first's act), the base class's are hub
    # bookkeeping (device, repo_id, ...)
    skip = set(ACTING_FIELDS) | {"ensemble"} | {f.name for f in dataclasses.fields(PreTrainedConfig)}
    model_fields = [f.name for f in dataclasses.fields(TXLConfig) if f.name not in skip]
    for d, (policy, _, _) in zip(dirs, loaded):
        cfg = policy.config
        if cfg.ensemble != 1:
            raise PolicyFolderError(f"{d} is itself an ensemble of {cfg.ensemble}: join one-network folders")
        diff = [f"{k}: {getattr(cfg, k)!r} against {getattr(first_cfg, k)!r}" for k in model_fields
                if getattr(cfg, k) != getattr(first_cfg, k)]
        for k in ("input_features", "output_features"):
            mine = {n: tuple(v.shape) for n, v in getattr(cfg, k).items()}
            ref = {n: tuple(v.shape) for n, v in getattr(first_cfg, k).items()}
            if mine != ref:
                diff.append(f"{k}: {mine} against {ref}")
        if diff:
            raise PolicyFolderError(f"{d} does not fit an ensemble with {dirs[0]} (another model): "
                                    + "; ".join(diff[:6]) + (f"; and {len(diff) - 6} more" if len(diff) > 6 else ""))
        theirs, ours = processor_files(d), processor_files(dirs[0])
        if theirs != ours:
            raise PolicyFolderError(f"{d} does not fit an ensemble with {dirs[0]}: processor files "
                                    f"{theirs} against {ours}")
        for name in ours:
            if (d / name).read_bytes() != (dirs[0] / name).read_bytes():
                raise PolicyFolderError(f"{d} does not fit an ensemble with {dirs[0]}: its {name} differs (other "
                                        "cleaning statistics or command bins: one preprocessor must feed every member)")

    config = dataclasses.replace(first_cfg, ensemble=len(dirs))
    ensemble = TXLPolicy(config)
    state = dict(loaded[0][0].state_dict())
    for i, (policy, _, _) in enumerate(loaded[1:]):
        state.update({f"members.{i}.{k}": v for k, v in policy.state_dict().items()})
    ensemble.load_state_dict(state, strict=True)

    tmp = out.parent / f".{out.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        save_policy_folder(tmp, ensemble, loaded[0][1], loaded[0][2])
        report = tmp / "training"
        report.mkdir()
        meta_file = dirs[0] / "training" / "dataset_meta.json"
        if meta_file.is_file():
            meta = json.loads(meta_file.read_text())
            meta["seeds"] = sorted(training_seeds(dirs))
            (report / meta_file.name).write_text(json.dumps(meta, indent=1))
        members = []
        for i, d in enumerate(dirs):
            (report / f"member_{i}").mkdir()
            for name in REPORT_FILES:
                if (d / "training" / name).is_file():
                    shutil.copy2(d / "training" / name, report / f"member_{i}" / name)
            members.append({"folder": str(d), "report": f"member_{i}", "best_val_loss": best_val_loss(d)})
        (report / "ensemble.json").write_text(json.dumps({"members": members}, indent=1))
        if out.exists():
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.rename(out)
    finally:  # (after the rename there is nothing left to remove)
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def processor_files(folder: Path) -> list[str]:
    """The processor files of a folder: the two JSON pipelines and any state files they name."""
    return [p.name for p in sorted(Path(folder).iterdir())
            if p.is_file() and p.name.startswith(("policy_preprocessor", "policy_postprocessor"))]


def best_val_loss(folder: Path) -> float | None:
    history = Path(folder) / "training" / "history.json"
    if not history.is_file():
        return None
    vals = [r["val_loss"] for r in json.loads(history.read_text()) if r.get("val_loss") is not None]
    return min(vals) if vals else None


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="armdata ensemble", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, action="append", help="a member's policy folder; repeat it (>= 2)")
    ap.add_argument("--output", required=True, help="the ensemble policy folder to write")
    ap.add_argument("--force", action="store_true", help="replace --output if it exists")
    args = ap.parse_args(argv)
    try:
        out = join_folders(args.policy, args.output, force=args.force)
    except PolicyFolderError as e:
        print(f"armdata ensemble: {e}", file=sys.stderr)
        return 2
    print(f"ensemble of {len(args.policy)}: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
