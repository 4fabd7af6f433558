#!/usr/bin/env bash
# System packages the workspace uses at run time (Debian/Ubuntu). Idempotent: installing an
# installed package is a no-op for apt-get.
#  - libopenblas0-pthread: opened at run time by the f32 linear layers when present.
#  - ffmpeg: `atvla-dataset` decodes LeRobot's MP4 (AV1) videos with the `ffmpeg` binary
#    (Debian's build links libdav1d), to raw RGB24 frames.
set -euo pipefail
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update
$SUDO apt-get install -y libopenblas0-pthread ffmpeg
