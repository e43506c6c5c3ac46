"""`armdata view DATASET`: show episodes in rerun, or `--save` them to an .rrd file (headless).

    armdata view datasets/grasp --episode 3                  # opens the rerun viewer
    armdata view datasets/grasp --episode 3 --episode 7      # two episodes, one tab each
    armdata view datasets/grasp --episodes 0:5 --save grasp.rrd   # no viewer; open later with `rerun grasp.rrd`
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from armdata.errors import ConfigError

USAGE_EPILOG = """Several episodes go into one recording, each under its own entity subtree /episode_<i>/ and in its
own blueprint tab; all start at 0 on the frame_index and sim_time timelines."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="armdata view", description="Show dataset episodes in rerun: the arm in 3D, "
                                "camera video, sensors, commands and rewards on one timeline.",
                                epilog=USAGE_EPILOG)
    p.add_argument("dataset", help="dataset root directory (written by `armdata build`)")
    p.add_argument("--episode", type=int, action="append", default=[], metavar="N",
                   help="episode index; repeat for several (default: 0)")
    p.add_argument("--episodes", default=None, metavar="A:B",
                   help="a range of episodes, A included, B excluded (Python slice; '3:' = 3 to the end)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--save", default=None, metavar="FILE.rrd", help="write the recording to FILE.rrd; no viewer")
    out.add_argument("--connect", default=None, metavar="URL",
                     help="stream to a running viewer instead of spawning one, e.g. rerun+http://127.0.0.1:9876/proxy")
    return p


def parse_range(text: str, n: int) -> list[int]:
    """'A:B' -> [A, B) within n episodes; 'A:' and ':B' as in Python; raises ConfigError naming the valid range."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        lo = int(parts[0]) if parts[0].strip() else 0
        hi = int(parts[1]) if parts[1].strip() else n
    except ValueError:
        raise ConfigError(f"--episodes={text!r} is invalid: allowed A:B (A included, B excluded), e.g. 0:5") from None
    if not (0 <= lo < hi <= n):
        raise ConfigError(f"--episodes={text!r} is invalid: the dataset has {n} episodes; allowed A:B with "
                          f"0 <= A < B <= {n}")
    return list(range(lo, hi))


def select_episodes(episode: list[int], episodes: str | None, n: int) -> list[int]:
    chosen = list(episode)
    if episodes is not None:
        chosen += parse_range(episodes, n)
    if not chosen:
        chosen = [0]
    bad = [i for i in chosen if not 0 <= i < n]
    if bad:
        raise ConfigError(f"--episode={bad[0]} is invalid: the dataset has {n} episodes; allowed 0..{n - 1}")
    return list(dict.fromkeys(chosen))  # in the order given, without repeats


def main(argv: list[str]) -> int:
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2), already printed by argparse
        return int(e.code or 0)
    try:
        from armdata.viz.logger import Recording
    except ImportError as e:
        print(f"armdata view: error: {e}", file=sys.stderr)
        return 1
    from armdata.viz.dataset import ArmDataset
    from armdata.viz.scene import ArmScene

    try:
        ds = ArmDataset(args.dataset)
        indices = select_episodes(args.episode, args.episodes, len(ds))
        if args.save is not None and Path(args.save).is_dir():
            raise ConfigError(f"--save={args.save!r} is invalid: it is a directory; allowed a file path, e.g. ep.rrd")
        spawn = args.save is None and args.connect is None
        if spawn and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                               or os.environ.get("WAYLAND_DISPLAY")):
            raise ConfigError("no display to open the viewer on (neither DISPLAY nor WAYLAND_DISPLAY is set); "
                              "write a file with --save FILE.rrd and open it with `rerun FILE.rrd` where there is "
                              "a display, or stream to a running viewer with --connect URL")
    except ConfigError as e:
        print(f"armdata view: error: {e}", file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    scene = ArmScene(ds.env_config)
    app_id = f"armdata_{ds.name}".replace("/", "_")
    rec_id = f"{ds.name}-episodes-{'-'.join(map(str, indices))}"[:120]
    frames = 0
    with Recording(scene, save=args.save, spawn=spawn, connect=args.connect, app_id=app_id,
                   recording_id=rec_id) as rec:
        for i in indices:
            ep = ds.episode(i)
            rec.log_episode(ep, f"episode_{i}")
            frames += ep.length
    dt = time.perf_counter() - t0
    if args.save is not None:
        size = Path(args.save).stat().st_size
        print(f"wrote {args.save}: {len(indices)} episode(s), {frames} frames, {size / 1024:.0f} KiB in {dt:.2f} s "
              f"(open it with `rerun {args.save}`)", file=sys.stderr)
    return 0
