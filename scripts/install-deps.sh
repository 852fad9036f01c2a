#!/usr/bin/env bash
# Installs Debian packages, only those missing: the ones given as arguments, or
# by default those the host build needs. Idempotent: prints nothing when all are
# there; safe beside another apt user (waits up to 10 minutes for the dpkg
# lock); runs apt-get through sudo when not root. Also used by
# firmware/scripts/install-toolchain.sh.
set -euo pipefail
packages=("$@")
if [ ${#packages[@]} -eq 0 ]; then
  packages=(
    cmake             # llama.cpp (llama-cpp-sys-2)
    libclang-dev      # bindgen for llama-cpp-sys-2
    fonts-dejavu-core # the font plotters draws with
    systemd           # systemd-analyze: tests/tests/deploy.rs scores the units offline
    socat             # a null-modem pty pair: tests/tests/replay.rs tests --port
  )
fi
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing: ${missing[*]}" >&2
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
export DEBIAN_FRONTEND=noninteractive
log=$(mktemp)
trap 'rm -f "$log"' EXIT
apt_install() { $sudo apt-get install -y -qq --no-install-recommends -o DPkg::Lock::Timeout=600 "$@" >>"$log" 2>&1; }
if ! apt_install "${missing[@]}"; then
  # A fresh machine may have no (or stale) package lists.
  $sudo apt-get update -qq -o DPkg::Lock::Timeout=600 >>"$log" 2>&1 || true
  apt_install "${missing[@]}" || { cat "$log" >&2; exit 1; }
fi
