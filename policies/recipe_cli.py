"""The first half of a recipe command (`armdata pretrain`, `armdata finetune`): `PROG RECIPE [--field=value ...]`."""

from __future__ import annotations

import sys
from pathlib import Path


def recipe_argv(prog: str, config_cls: type, doc: str, argv: list[str] | None,
                example: str) -> tuple[str, list[str]] | int:
    """(recipe path, its overrides); or the exit code once `--help` is printed (0) or the first argument is not a
    recipe file (2, naming it and `example`)."""
    import draccus

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(doc)
        print("Fields (recipe keys / --field=value):")
        try:
            draccus.parse(config_cls, args=["--help"])
        except SystemExit:
            pass
        return 0
    recipe, rest = argv[0], argv[1:]
    if recipe.startswith("--") or not Path(recipe).is_file():
        print(f"{prog}: the first argument must be a recipe file (e.g. {example}), got {recipe!r}"
              + ("" if recipe.startswith("--") else " (no such file)"), file=sys.stderr)
        return 2
    return recipe, rest
