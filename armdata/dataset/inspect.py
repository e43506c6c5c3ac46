"""`armdata inspect DATASET [--out=DIR]`: raw vs cleaned sensors, as box plots (the paper's Figure 1) and text.

Writes `<out>/boxplots.png` (one row per sensor group, e.g. `tcp_pos` or `joint_vel`: raw readings on the left,
the cleaned and normalised `observation.state` channels on the right; whiskers at 1.5 IQR, the same rule as
formulas 3-4) and `<out>/summary.txt` (missing ratios, IQR outliers, sigma-clipped values and dropped channels, as
the build's cleaning report recorded them), and prints the summary. Default out: out/inspect/<dataset name>/.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from armdata.cleaning import CleaningReport
from armdata.constants import ARMDATA_META, OBS_ENV_STATE, OBS_STATE, RAW_SENSORS
from armdata.dataset.layout import check_format


@dataclass
class InspectArgs:
    dataset: str = ""  # dataset root directory
    out: str | None = None  # output directory (default out/inspect/<dataset name>)
    max_frames: int = 200_000  # plot at most this many frames (evenly subsampled)


def _load(root: Path, max_frames: int) -> tuple[np.ndarray, np.ndarray, list[str], list[str], dict]:
    meta = check_format(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    files = sorted((root / "data").glob("*/*.parquet"))
    parts = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in info["features"]]
    tables = [pq.read_table(f, columns=[RAW_SENSORS, *parts]) for f in files]
    raw = np.concatenate([np.stack(t.column(RAW_SENSORS).to_numpy(zero_copy_only=False)) for t in tables])
    state = np.concatenate([np.concatenate([np.stack(t.column(k).to_numpy(zero_copy_only=False)) for k in parts],
                                           axis=1) for t in tables])
    if len(raw) > max_frames:
        keep = np.linspace(0, len(raw) - 1, max_frames).astype(np.int64)
        raw, state = raw[keep], state[keep]
    names_in = info["features"][RAW_SENSORS]["names"]
    names_out = [n for k in parts for n in info["features"][k]["names"]]
    return raw, state, names_in, names_out, meta


def _groups(names: list[str]) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        groups.setdefault(n.split(".")[0], []).append(i)
    return groups


def plot_boxplots(raw: np.ndarray, state: np.ndarray, names_in: list[str], names_out: list[str], path: Path,
                  title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _groups(names_in)
    fig, axes = plt.subplots(len(groups), 2, figsize=(13, 1.9 * len(groups) + 0.8), squeeze=False)
    out_index = {n: j for j, n in enumerate(names_out)}
    for row, (group, idx) in enumerate(groups.items()):
        labels = [names_in[i].split(".", 1)[1] if "." in names_in[i] else names_in[i] for i in idx]
        before = [raw[:, i][~np.isnan(raw[:, i])] for i in idx]
        after = [state[:, out_index[names_in[i]]] if names_in[i] in out_index else np.array([]) for i in idx]
        for col, (data, what) in enumerate(((before, "raw"), (after, "cleaned + normalised"))):
            ax = axes[row, col]
            ax.boxplot(data, tick_labels=labels, whis=1.5, showfliers=True,
                       flierprops={"markersize": 2, "alpha": 0.4})
            ax.set_title(f"{group}: {what}", fontsize=9, loc="left")
            ax.tick_params(labelsize=7)
            if col == 1:
                ax.set_ylim(-0.05, 1.05)
                for k, i in enumerate(idx):
                    if names_in[i] not in out_index:
                        ax.text(k + 1, 0.5, "dropped", ha="center", va="center", fontsize=7, color="red",
                                rotation=90)
            ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))  # leave room for the title
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary_text(root: Path, raw: np.ndarray, state: np.ndarray, meta: dict) -> str:
    report = CleaningReport.from_dict(meta["cleaning"]["report"])
    cfg = meta["cleaning"]["config"]
    lines = [f"dataset {root} ({meta.get('task')}, recipe hash {meta.get('recipe_hash')})",
             f"cleaning: {', '.join(f'{k}={v}' for k, v in cfg.items())}",
             report.summary(),
             f"raw frames with any missing reading: {np.isnan(raw).any(axis=1).mean():.1%}; "
             f"observation.state range [{state.min():.3g}, {state.max():.3g}], NaN: {int(np.isnan(state).sum())}"]
    return "\n".join(lines) + "\n"


def inspect_dataset(root: str | Path, out: str | Path | None = None, max_frames: int = 200_000) -> Path:
    root = Path(root)
    out = Path(out) if out else Path("out") / "inspect" / root.name
    out.mkdir(parents=True, exist_ok=True)
    raw, state, names_in, names_out, meta = _load(root, max_frames)
    plot_boxplots(raw, state, names_in, names_out, out / "boxplots.png",
                  f"{root.name}: sensors before / after cleaning ({len(raw)} frames)")
    text = summary_text(root, raw, state, meta)
    (out / "summary.txt").write_text(text)
    return out


def main(argv: list[str]) -> int:
    from armdata.dataset.recipe import parse_config
    from armdata.errors import ConfigError

    if not argv or argv[0] in ("-h", "--help"):
        print("usage: armdata inspect DATASET [--out=DIR] [--max_frames=N]\n\n" + __doc__.split("\n\n", 1)[1])
        return 0 if argv else 2
    try:
        args = parse_config(InspectArgs, None, [f"--dataset={argv[0]}", *argv[1:]], source="the command line")
    except ConfigError as e:
        print(f"armdata inspect: error: {e}", file=sys.stderr)
        return 2
    root = Path(args.dataset)
    if not (root / ARMDATA_META).is_file():
        print(f"armdata inspect: error: dataset={str(root)!r} is invalid: allowed a dataset built by armdata "
              f"(no {ARMDATA_META} there)", file=sys.stderr)
        return 2
    try:
        out = inspect_dataset(root, args.out, args.max_frames)
    except (ConfigError, KeyError, ValueError) as e:
        print(f"armdata inspect: error: {e}", file=sys.stderr)
        return 2
    print((out / "summary.txt").read_text(), end="")
    print(f"wrote {out / 'boxplots.png'} and {out / 'summary.txt'}")
    return 0
