#!/usr/bin/env bash
# The two commands a newcomer needs (see README):
#   ./run.sh        the main job on a small default: build the datasets from recipes, then pretrain on them
#   ./run.sh test   lint + the test suite
# Both create .venv on first use (a Python >= 3.12 is found automatically; set $PYTHON to choose one).
set -euo pipefail
cd "$(dirname "$0")"
source scripts/env.sh
case "${1:-main}" in
    test)
        shift || true
        ruff check armdata policies tests benchmarks plugins
        python -m pytest -q "$@"
        ;;
    main)
        shift || true
        exec bash scripts/main_job.sh "$@"
        ;;
    *)
        echo "usage: ./run.sh [main|test] [args...]" >&2
        exit 2
        ;;
esac
