#!/usr/bin/env bash
# Installs the system packages alignsim needs on Debian, and nothing else. Idempotent: packages
# already present are left alone and apt is not touched at all when nothing is missing.
# Rust itself is assumed (rustup); later capabilities add their packages to PACKAGES.
set -euo pipefail

PACKAGES=(
  build-essential # cc for crates with C parts
  pkg-config
  mesa-vulkan-drivers # lavapipe: software Vulkan for headless rendering (brings libvulkan1)
  python3-numpy # the NumPy interop tests load our .npy files with numpy.load
)

missing=()
for package in "${PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$package")
  fi
done

if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}" >&2
  sudo_cmd=()
  if [ "$(id -u)" -ne 0 ]; then
    sudo_cmd=(sudo)
  fi
  "${sudo_cmd[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
  echo "setup: system packages present" >&2
fi

command -v cargo >/dev/null || {
  echo "setup: cargo not found; install Rust (https://rustup.rs) first" >&2
  exit 1
}
