#!/usr/bin/env bash
# System packages the test suite needs beyond Python: iproute2 (`ip netns` for the radio-link
# test) and EGL/OpenGL for MuJoCo's offscreen renderer (MUJOCO_GL=egl, Mesa on the CPU).
# Installs what is missing with apt-get when run as root; otherwise says what to install and
# fails, so a missing package is never a skipped test. Idempotent and quick when all is there.
set -euo pipefail

log() { printf 'system_deps: %s\n' "$*" >&2; }

missing=()
command -v ip >/dev/null 2>&1 || missing+=(iproute2)
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libEGL.so.1' || missing+=(libegl1)
have_lib 'libEGL_mesa.so.0' || missing+=(libegl-mesa0)
have_lib 'libOpenGL.so.0' || missing+=(libopengl0)
[[ -e /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so || -e /usr/lib/aarch64-linux-gnu/dri/swrast_dri.so ]] ||
    have_lib 'swrast_dri' || missing+=(libgl1-mesa-dri)

if [[ ${#missing[@]} -eq 0 ]]; then
    exit 0
fi
if [[ $(id -u) -ne 0 ]] || ! command -v apt-get >/dev/null 2>&1; then
    log "missing: ${missing[*]}; install them (Debian/Ubuntu: sudo apt-get install ${missing[*]})"
    exit 1
fi
log "installing ${missing[*]} with apt-get"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null
apt-get install -y -qq "${missing[@]}" >/dev/null
