#!/usr/bin/env bash
# LeRobot as the peer of actgaze's LeRobot v3.0 reader and writer (issue 15), both ways:
#   (a) LeRobot loads datasets actgaze wrote (`cargo xtask-lerobot demos --format lerobot`), one
#       in one file of each kind and one split over several (`--episodes-per-file 2`), with
#       `LeRobotDataset(repo_id, root=DIR)` and decodes every frame of every camera;
#   (b) actgaze reads a dataset LeRobot's own writer produced, two tasks over its episodes and
#       96x72 cameras (`cargo xtask-lerobot dataset`, checked to list both instructions and to
#       pad the frames), and the same episodes split by LeRobot over several files and chunks
#       (checked to read as the one-file dataset does), then trains the smoke preset on the
#       one-file dataset (`cargo xtask-lerobot train --dataset`), unless --no-train;
#   (c) actgaze reads a dataset LeRobot wrote with use_videos=False (camera features of dtype
#       `image`, PNG bytes in the data files) as it reads the video one, and trains the smoke
#       preset on it, unless --no-train.
#
# Usage: bench/lerobot_peer.sh [--no-train] [WORKDIR]
# Environment: LEROBOT_VENV (default $HOME/.cache/actgaze/venv-lerobot, outside the repository: torch from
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
venv=${LEROBOT_VENV:-$HOME/.cache/actgaze/venv-lerobot}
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
echo "== (a) split: 5 episodes, 2 a data, video and episodes file"
rm -rf "$work/ours-split"
cargo xtask-lerobot demos --format lerobot --task straw --episodes 5 --episodes-per-file 2 --config configs/smoke.toml --out "$work/ours-split"
# Its first 4 episodes are those of $work/ours (the same seeds): LeRobot finds each frame in its
# own file at its own timestamp, as in the unsplit export.
"$venv/bin/python" bench/lerobot_peer.py read --root "$work/ours-split" --against "$work/ours" 2>"$work/read-split.log" | tee "$work/read-split.json"

echo "== (b) LeRobot writes, actgaze reads"
rm -rf "$work/theirs"
"$venv/bin/python" bench/lerobot_peer.py write --root "$work/theirs" --episodes 8 --frames 40 2>"$work/write.log" | tee "$work/write.json"
cameras=(--camera head=observation.images.cam_high
         --camera wrist_left=observation.images.cam_left_wrist
         --camera wrist_right=observation.images.cam_right_wrist)
cargo xtask-lerobot dataset --dataset "$work/theirs" --config configs/smoke.toml "${cameras[@]}" | tee "$work/dataset.txt"
# Our reader sees both of LeRobot's instructions and pads the 96x72 frames (resize = "pad").
for want in '2 instructions' 'onto the green target' 'onto the blue target' 'padded'; do
    grep -q "$want" "$work/dataset.txt" || { echo "FAIL: our reader's description lacks \"$want\"" >&2; exit 1; }
done
echo "== (b) split: the same episodes, LeRobot's file size limits made tiny"
rm -rf "$work/theirs-split"
"$venv/bin/python" bench/lerobot_peer.py write --root "$work/theirs-split" --episodes 8 --frames 40 --split 2>"$work/write-split.log" | tee "$work/write-split.json"
cargo xtask-lerobot dataset --dataset "$work/theirs-split" --config configs/smoke.toml "${cameras[@]}" | tee "$work/dataset-split.txt"
# Read whole, it holds what the one-file dataset holds: episodes, instructions, sizes, widths, norm.
if ! diff <(sed -n '1s|^[^:]*: ||;1,4p' "$work/dataset.txt") <(sed -n '1s|^[^:]*: ||;1,4p' "$work/dataset-split.txt"); then
    echo "FAIL: our reader reads LeRobot's split dataset otherwise than the one-file one" >&2
    exit 1
fi

echo "== (c) LeRobot writes image features (use_videos=False: PNG bytes in the data files), actgaze reads"
rm -rf "$work/theirs-images"
"$venv/bin/python" bench/lerobot_peer.py write --root "$work/theirs-images" --episodes 8 --frames 40 --images 2>"$work/write-images.log" | tee "$work/write-images.json"
grep -q '"camera_dtypes": \["image"\]' "$work/write-images.json" || { echo "FAIL: LeRobot did not write image features" >&2; exit 1; }
cargo xtask-lerobot dataset --dataset "$work/theirs-images" --config configs/smoke.toml "${cameras[@]}" | tee "$work/dataset-images.txt"
# The same episodes as the video dataset: the same episodes, instructions, sizes and widths.
if ! diff <(sed -n '1s|^[^:]*: ||;1,4p' "$work/dataset.txt") <(sed -n '1s|^[^:]*: ||;1,4p' "$work/dataset-images.txt"); then
    echo "FAIL: our reader reads LeRobot's image dataset otherwise than its video one" >&2
    exit 1
fi

if [ "$train" = 1 ]; then
    echo "== training the smoke preset on LeRobot's dataset, video and image features"
    rm -rf "$work/run" "$work/run-images"
    cargo xtask-lerobot train --config configs/smoke.toml --dataset "$work/theirs" "${cameras[@]}" --out "$work/run"
    cargo xtask-lerobot train --config configs/smoke.toml --dataset "$work/theirs-images" "${cameras[@]}" --out "$work/run-images"
    test -f "$work/run-images/report-dataset.json" || { echo "FAIL: no report of the image-feature run" >&2; exit 1; }
fi
echo "== done: $work"
