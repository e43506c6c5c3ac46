#!/usr/bin/env bash
# Creates .venv on first use with a Python >= 3.12 and installs the project into it (editable, with its dev and
# lerobot extras) and the LeRobot plugins under plugins/ (lerobot_env_armdata, lerobot_policy_txl: lerobot imports
# installed distributions of those names itself, so lerobot-eval / lerobot-train know --env.type=armdata and
# --policy.type=txl).
# Source it (`source scripts/env.sh`) to use `armdata` in a shell; ./run.sh does. Safe to re-run: it only
# reinstalls when pyproject.toml or a plugin's changed. It leaves the caller's shell options alone.
_armdata_env() {
    local ROOT VENV PY STAMP
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"

find_python() {
    local cands=()
    [ -n "${PYTHON:-}" ] && cands+=("$PYTHON")
    cands+=(python3.12 python3.13 python3.14 python3)
    if command -v pyenv >/dev/null 2>&1; then
        for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.(1[2-9])' | sort -rV); do
            cands+=("$(pyenv root)/versions/$v/bin/python")
        done
    fi
    for c in "${cands[@]}"; do
        local exe
        exe=$(command -v "$c" 2>/dev/null) || continue
        # pyenv shims answer only when a matching version is selected: try with each installed 3.12+
        if "$exe" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; then
            echo "$exe"; return 0
        fi
        if command -v pyenv >/dev/null 2>&1; then
            for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.(1[2-9])'); do
                if PYENV_VERSION=$v "$exe" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; then
                    PYENV_VERSION=$v "$exe" -c 'import sys; print(sys.executable)'; return 0
                fi
            done
        fi
    done
    return 1
}

if [ ! -x "$VENV/bin/python" ]; then
    PY=$(find_python) || { echo "error: need Python >= 3.12 (set \$PYTHON, or install python3.12)" >&2; return 1; }
    echo "[env] creating $VENV with $PY ($("$PY" --version))" >&2
    "$PY" -m venv "$VENV" || return 1
    "$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
fi
STAMP="$VENV/.installed-$(cat "$ROOT/pyproject.toml" "$ROOT"/plugins/*/pyproject.toml | sha1sum | cut -c1-12)"
if [ ! -f "$STAMP" ]; then
    echo "[env] installing the project and its dependencies (first run: a few minutes, ~6 GB)" >&2
    if ! "$VENV/bin/python" -m pip install -q -e "$ROOT[dev,lerobot]" -e "$ROOT/plugins/lerobot_env_armdata" \
            -e "$ROOT/plugins/lerobot_policy_txl" >"$VENV/pip-install.log" 2>&1; then
        tail -40 "$VENV/pip-install.log" >&2
        echo "error: installing the project failed (full log: $VENV/pip-install.log)" >&2
        return 1
    fi
    rm -f "$VENV"/.installed-*; touch "$STAMP"
fi
case ":$PATH:" in *":$VENV/bin:"*) ;; *) export PATH="$VENV/bin:$PATH" ;; esac
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
}
_armdata_env || { [ "${BASH_SOURCE[0]}" != "$0" ] && return 1 || exit 1; }
