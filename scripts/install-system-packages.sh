#!/usr/bin/env bash
# System libraries the Python wheels need: open3d and pyrealsense2 load libusb-1.0 at import;
# the multi-host test uses iproute2 (`ip netns`). Installs only what is missing.
set -euo pipefail
need=()
dpkg -s libusb-1.0-0 >/dev/null 2>&1 || need+=(libusb-1.0-0)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
[ ${#need[@]} -eq 0 ] && exit 0
sudo=""
[ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && sudo="sudo"
echo "installing system packages: ${need[*]}"
$sudo apt-get install -y -q "${need[@]}" >/dev/null 2>&1 || { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q "${need[@]}"; }
