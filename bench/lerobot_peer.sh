#!/usr/bin/env bash
# LeRobot as the peer of actgaze's LeRobot v3.0 reader and writer (issue 15), both ways:
#   (a) LeRobot loads a dataset actgaze wrote (`cargo xtask-lerobot demos --format lerobot`) with
#       `LeRobotDataset(repo_id, root=DIR)` and decodes every frame of every camera;
#   (b) actgaze reads a dataset LeRobot's own writer produced (`cargo xtask-lerobot dataset`), then
#       trains the smoke preset on it (`cargo xtask-lerobot train --dataset`), unless --no-train.
#
# Usage: bench/lerobot_peer.sh [--no-train] [WORKDIR]
# Environment: LEROBOT_VENV (default /work/venv-lerobot, outside the repository: torch from
# PyPI is several GB), LEROBOT_VERSION (default 0.4.4). The venv is made with
# `pip install --no-cache-dir lerobot==$LEROBOT_VERSION` on first use; LeRobot's video decoding
# (torchcodec) needs the system's FFmpeg libraries (Debian: `apt-get install ffmpeg`).
set -euo pipefail
cd "$(dirname "$0")/.."

train=1
if [ "${1:-}" = "--no-train" ]; then
    train=0
    shift
fi
work=${1:-$(mktemp -d -t actgaze-lerobot-peer-XXXXXX)}
venv=${LEROBOT_VENV:-/work/venv-lerobot}
version=${LEROBOT_VERSION:-0.4.4}
mkdir -p "$work"

if ! "$venv/bin/python" -c "import lerobot" 2>/dev/null; then
    echo "== making $venv with lerobot==$version (needs several GB of disk)"
    python3 -m venv "$venv"
    "$venv/bin/pip" install --no-cache-dir "lerobot==$version"
fi
echo "== peer: lerobot $("$venv/bin/python" -c 'from importlib.metadata import version; print(version("lerobot"))')"

echo "== (a) actgaze writes, LeRobot reads"
rm -rf "$work/ours"
cargo xtask-lerobot demos --format lerobot --task straw --episodes 4 --config configs/smoke.toml --out "$work/ours"
"$venv/bin/python" bench/lerobot_peer.py read --root "$work/ours" 2>"$work/read.log" | tee "$work/read.json"

echo "== (b) LeRobot writes, actgaze reads"
rm -rf "$work/theirs"
"$venv/bin/python" bench/lerobot_peer.py write --root "$work/theirs" --episodes 8 --frames 40 2>"$work/write.log" | tee "$work/write.json"
cameras=(--camera head=observation.images.cam_high
         --camera wrist_left=observation.images.cam_left_wrist
         --camera wrist_right=observation.images.cam_right_wrist)
cargo xtask-lerobot dataset --dataset "$work/theirs" --config configs/smoke.toml "${cameras[@]}"

if [ "$train" = 1 ]; then
    echo "== training the smoke preset on LeRobot's dataset"
    rm -rf "$work/run"
    cargo xtask-lerobot train --config configs/smoke.toml --dataset "$work/theirs" "${cameras[@]}" --out "$work/run"
fi
echo "== done: $work"
