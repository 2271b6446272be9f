#!/usr/bin/env bash
# One idempotent set-up for a fresh Debian machine: software Vulkan (only when missing or too old) and the
# project virtualenv. Both Quickstart commands call it; a second run only checks stamps and returns in seconds.
#   SIMPLER_TORCH=auto|cpu|cuda  which torch build (auto: CUDA when an NVIDIA driver is present, else CPU)
#   --dry-run                    print the commands that change the machine instead of running them
set -euo pipefail

dry_run=0
case "${1:-}" in
  "") ;;
  --dry-run) dry_run=1 ;;
  *) echo "usage: scripts/setup.sh [--dry-run]" >&2; exit 2 ;;
esac

root=$(cd "$(dirname "$0")/.." && pwd)
venv=${SIMPLER_VENV:-$root/.venv}
python=${PYTHON:-python3.11}
command -v "$python" >/dev/null || python=python3

log() { printf '[setup] %s\n' "$*" >&2; }
# Every command that changes the machine goes through run: printed (shell-quoted, one line) under --dry-run.
run() {
  if [ "$dry_run" = 1 ]; then printf '+'; printf ' %q' "$@"; printf '\n'; else "$@"; fi
}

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
    run enable_backports bookworm
    run apt-get update -qq
    run apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    log "installing Mesa lavapipe"
    run apt-get update -qq
    run apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
  [ "$dry_run" = 1 ] || mesa_is_recent || { log "Mesa $(mesa_version) is still older than 23"; return 1; }
}

# --- torch build ------------------------------------------------------------------------------------------------
# requirements.lock pins the version only (torch==2.13.0 matches the CPU and the CUDA build); this picks the build.
# PyPI's Linux wheel of torch 2.13.0 is the CUDA 13.0 build, which needs an NVIDIA driver of branch 580 or newer.
TORCH_VERSION=$(sed -n 's/^torch==\([^+]*\)$/\1/p' "$root/requirements.lock")
PYTORCH_CPU_INDEX=${PYTORCH_CPU_INDEX:-https://download.pytorch.org/whl/cpu}  # PyTorch's own CPU wheel index
CUDA_MIN_DRIVER=580

has_nvidia_driver() { [ -e /proc/driver/nvidia/version ] || nvidia-smi -L >/dev/null 2>&1; }
driver_major() { nvidia-smi --query-gpu=driver_version --format=csv,noheader 2>/dev/null | head -n1 | cut -d. -f1; }

torch_build() {
  local choice=${SIMPLER_TORCH:-auto}
  case $choice in
    auto) if has_nvidia_driver; then echo cuda; else echo cpu; fi ;;
    cpu | cuda) echo "$choice" ;;
    *) log "SIMPLER_TORCH = '$choice': must be auto, cpu or cuda"; exit 2 ;;
  esac
}

# Whether this machine's pip already serves the +cpu build (a local wheel folder or index): a resolution-only dry
# run that downloads nothing. Plain PyPI does not serve it (PyPI's local-version rule).
serves_cpu_build() {  # serves_cpu_build PYTHON
  "$1" -m pip install --dry-run --no-deps --ignore-installed -q "torch==$TORCH_VERSION+cpu" >/dev/null 2>&1
}

install_torch() {  # install_torch BUILD PROBE_PYTHON: into the venv; PROBE_PYTHON's pip answers serves_cpu_build
  local build=$1 probe=$2 pip=("$venv/bin/python" -m pip)
  if [ "$build" = cuda ]; then
    local driver; driver=$(driver_major || true)
    if [ -n "$driver" ] && [ "$driver" -lt "$CUDA_MIN_DRIVER" ] 2>/dev/null; then
      log "warning: NVIDIA driver $driver < $CUDA_MIN_DRIVER: torch $TORCH_VERSION from PyPI is built for CUDA 13.0 and will not see the GPU; update the driver"
    fi
    # === (exact string) rather than ==: a local +cpu wheel that pip can see would satisfy ==, never ===
    run "${pip[@]}" install -q "torch===$TORCH_VERSION"
  elif serves_cpu_build "$probe"; then
    run "${pip[@]}" install -q "torch==$TORCH_VERSION+cpu"
  else
    run "${pip[@]}" install -q "torch==$TORCH_VERSION+cpu" --extra-index-url "$PYTORCH_CPU_INDEX"
  fi
}

# --- Virtualenv ------------------------------------------------------------------------------------------------
setup_venv() {
  local stamp=$venv/.installed want build probe
  build=$(torch_build)
  want=$( (cat "$root/pyproject.toml" "$root/requirements.lock"; echo "torch build: $build") | sha256sum | cut -d' ' -f1)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    [ "$dry_run" = 1 ] && log "$venv is up to date (torch build: $build): nothing to install"
    return 0
  fi
  log "installing the project and its pinned dependencies into $venv (torch build: $build)"
  [ -x "$venv/bin/python" ] || { log "creating $venv"; run "$python" -m venv "$venv"; }
  run "$venv/bin/python" -m pip install -q --upgrade pip
  # a dry run before the venv exists asks the machine's pip, which has the same configuration
  if [ -x "$venv/bin/python" ]; then probe=$venv/bin/python; else probe=$python; fi
  # torch first, of the chosen build: an unpinned torch pulls whatever build the index serves.
  install_torch "$build" "$probe"
  # setuptools notes "Editable installation." on every editable install, whatever pyproject.toml says; the packaging
  # itself warns about nothing (tests/test_packaging.py), so that note is the one line silenced. The lock's
  # torch==VERSION accepts the build just installed, so this install keeps it.
  PYTHONWARNINGS="ignore:Editable installation" \
    run "$venv/bin/python" -m pip install -q -c "$root/requirements.lock" -e "$root[dev,ray,openpi]"
  [ "$dry_run" = 1 ] && return 0
  "$venv/bin/python" -c 'import sys, torch; sys.exit((torch.version.cuda is None) != (sys.argv[1] == "cpu"))' \
    "$build" || log "warning: the installed torch is not the $build build ($("$venv/bin/python" -c \
    'import torch; print(torch.__version__)')); set SIMPLER_TORCH=$build and check the pip index"
  echo "$want" >"$stamp"
}

setup_vulkan
setup_venv
