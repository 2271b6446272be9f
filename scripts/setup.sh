#!/usr/bin/env bash
# One idempotent set-up for a fresh Debian machine: software Vulkan (only when missing or too old) and the
# project virtualenv. Both Quickstart commands call it; a second run only checks stamps and returns in seconds.
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
venv=${SIMPLER_VENV:-$root/.venv}
python=${PYTHON:-python3.11}
command -v "$python" >/dev/null || python=python3

log() { printf '[setup] %s\n' "$*" >&2; }

# --- Software Vulkan -----------------------------------------------------------------------------------------
# SAPIEN renders through Vulkan. On machines without a GPU it needs Mesa's lavapipe, and bookworm's own
# Mesa 22.3 fails in SAPIEN ("failed to find a rendering device"); Mesa >= 23 works (bookworm-backports has 25).
mesa_version() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true; }
mesa_is_recent() {
  local v; v=$(mesa_version)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 23
}
has_gpu_vulkan() { ls /usr/share/vulkan/icd.d/nvidia_icd.json /etc/vulkan/icd.d/nvidia_icd.json >/dev/null 2>&1; }

enable_backports() {
  # Add the backports suite to the machine's own Debian entry, so whichever mirror it already uses serves it.
  local codename=$1 src=/etc/apt/sources.list.d/debian.sources
  if [ -f "$src" ] && grep -qE "^Suites:.*\b$codename\b" "$src"; then
    grep -qE "^Suites:.*\b$codename-backports\b" "$src" ||
      sed -i -E "0,/^Suites:(.*\b$codename\b.*)$/s//Suites:\1 $codename-backports/" "$src"
  elif [ -f /etc/apt/sources.list ] && grep -qE "^deb\s+\S+\s+$codename\s" /etc/apt/sources.list; then
    grep -qE "^deb\s+\S+\s+$codename-backports\s" /etc/apt/sources.list ||
      grep -E "^deb\s+\S+\s+$codename\s" /etc/apt/sources.list | head -n1 |
      sed -E "s/^(deb\s+\S+\s+)$codename(\s.*)$/\1$codename-backports\2/" >>/etc/apt/sources.list
  else
    log "no Debian apt entry for '$codename' found; add $codename-backports yourself"; return 1
  fi
}

setup_vulkan() {
  [ "${SIMPLER_SKIP_VULKAN:-0}" = 1 ] && return 0
  if has_gpu_vulkan || mesa_is_recent; then return 0; fi
  if [ "$(id -u)" != 0 ]; then
    log "software Vulkan (Mesa >= 23 lavapipe) is missing; as root run:"
    log "  apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1   (bookworm)"
    log "  apt-get install mesa-vulkan-drivers libvulkan1                           (newer Debian)"
    return 0
  fi
  local codename; codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
  export DEBIAN_FRONTEND=noninteractive
  if [ "$codename" = bookworm ]; then
    log "installing Mesa lavapipe from bookworm-backports (bookworm's Mesa 22.3 cannot render for SAPIEN)"
    enable_backports bookworm
    apt-get update -qq
    apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    log "installing Mesa lavapipe"
    apt-get update -qq
    apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
  mesa_is_recent || { log "Mesa $(mesa_version) is still older than 23"; return 1; }
}

# --- Virtualenv ------------------------------------------------------------------------------------------------
setup_venv() {
  local stamp=$venv/.installed want
  want=$(cat "$root/pyproject.toml" "$root/requirements.lock" | sha256sum | cut -d' ' -f1)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then return 0; fi
  [ -x "$venv/bin/python" ] || { log "creating $venv"; "$python" -m venv "$venv"; }
  log "installing the project and its pinned dependencies into $venv"
  "$venv/bin/python" -m pip install -q --upgrade pip
  # torch first and pinned: an unpinned torch pulls a multi-GB CUDA build.
  "$venv/bin/python" -m pip install -q -c "$root/requirements.lock" torch
  # setuptools notes "Editable installation." on every editable install, whatever pyproject.toml says; the packaging
  # itself warns about nothing (tests/test_packaging.py), so that note is the one line silenced.
  PYTHONWARNINGS="ignore:Editable installation" \
    "$venv/bin/python" -m pip install -q -c "$root/requirements.lock" -e "$root[dev,ray,openpi]"
  echo "$want" >"$stamp"
}

setup_vulkan
setup_venv
