#!/usr/bin/env bash
# System packages the workspace uses at run time (Debian/Ubuntu), installed by both README
# commands (the test command calls this script; CI runs the test command). Idempotent, and it asks
# apt only when something is missing.
#  - libopenblas0-pthread: opened at run time by the f32 linear layers when present (faster sgemm).
#  - ffmpeg: `atvla-dataset` decodes LeRobot's MP4 (AV1) videos with the `ffmpeg` binary
#    (Debian's build links libdav1d), to raw RGB24 frames.
set -euo pipefail
PKGS=(libopenblas0-pthread ffmpeg)
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if ! command -v apt-get >/dev/null 2>&1; then
  echo "setup-system.sh: no apt-get; install ${missing[*]} with your package manager" >&2
  exit 1
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
echo "setup-system.sh: installing ${missing[*]}"
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
