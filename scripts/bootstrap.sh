#!/usr/bin/env bash
# Set up the project's virtual environment; safe to run again (it does only what is missing).
#
# 1. Python >= 3.11 with the venv module (and ensurepip). When missing on Debian/Ubuntu and
#    running as root, installs it with apt-get (python3 python3-venv, or python3.11
#    python3.11-venv where python3 is older, e.g. Ubuntu 22.04); otherwise fails and says what
#    to install. PYTHON=/path/to/python3.x chooses the interpreter.
# 2. .venv (created when missing or broken).
# 3. pip install -e '.[dev]' into .venv, only when pyproject.toml (or the interpreter) changed
#    since the last successful install: the stamp file .venv/.bootstrap-stamp remembers.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

VENV=.venv
STAMP="$VENV/.bootstrap-stamp"

log() { printf 'bootstrap: %s\n' "$*" >&2; }
die() {
    printf 'bootstrap: error: %s\n' "$*" >&2
    exit 1
}

# python_ok PY: PY runs and is >= 3.11
python_ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' >/dev/null 2>&1; }
# venv_ok PY: PY can create a virtual environment with pip (Debian splits ensurepip off)
venv_ok() { "$1" -c 'import venv, ensurepip' >/dev/null 2>&1; }

find_python() {
    local c
    for c in ${PYTHON:-} python3 python3.13 python3.12 python3.11; do
        if command -v "$c" >/dev/null 2>&1 && python_ok "$c" && venv_ok "$c"; then
            command -v "$c"
            return 0
        fi
    done
    return 1
}

install_python() {
    if [[ $(id -u) -ne 0 ]]; then
        return 1
    fi
    if ! command -v apt-get >/dev/null 2>&1; then
        return 1
    fi
    local pkgs
    if command -v python3 >/dev/null 2>&1 && ! python_ok python3; then
        pkgs=(python3.11 python3.11-venv)  # e.g. Ubuntu 22.04: python3 is 3.10
    elif command -v python3 >/dev/null 2>&1; then
        local v
        v=$(python3 -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
        pkgs=(python3-venv "python$v-venv")
    else
        pkgs=(python3 python3-venv)
    fi
    log "installing ${pkgs[*]} with apt-get"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >/dev/null
    apt-get install -y -qq "${pkgs[@]}" >/dev/null
}

venv_python_ok() { [[ -x "$VENV/bin/python" ]] && python_ok "$VENV/bin/python"; }

if ! venv_python_ok; then
    PY=$(find_python) || {
        install_python || die "Python >= 3.11 with the venv module is needed and was not found.
  Debian 12:       sudo apt-get install python3 python3-venv
  Ubuntu 22.04:    sudo apt-get install python3.11 python3.11-venv
  or set PYTHON=/path/to/python3.11 (or newer) and run this again."
        PY=$(find_python) || die "Python >= 3.11 with venv is still not available after apt-get"
    }
    if [[ -e "$VENV" ]]; then
        log "$VENV is broken or uses Python < 3.11: recreating it with $PY"
        "$PY" -m venv --clear "$VENV"
    else
        log "creating $VENV with $PY ($("$PY" -c 'import sys; print(sys.version.split()[0])'))"
        "$PY" -m venv "$VENV"
    fi
    rm -f "$STAMP"
fi

want=$(
    {
        sha256sum pyproject.toml
        "$VENV/bin/python" -c 'import sys; print(sys.version)'
    } | sha256sum | cut -d' ' -f1
)
if [[ -f "$STAMP" && "$(cat "$STAMP")" == "$want" && -x "$VENV/bin/flipper" ]]; then
    exit 0
fi

log "installing the project and its dev tools into $VENV (pip install -e '.[dev]')"
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -e '.[dev]' ||
    die "pip install -e '.[dev]' failed (see above)"
[[ -x "$VENV/bin/flipper" ]] || die "the console script $VENV/bin/flipper was not installed"
printf '%s\n' "$want" >"$STAMP"
log "ready: $VENV"
