#!/usr/bin/env bash
# LeRobot's own ACT as the reference of actgaze's (crate actgaze-act): LeRobot trains its ACT on
# a dataset actgaze exported, saves the checkpoint as lerobot-train does, predicts action chunks
# on fixed frames, and loads the checkpoint back to run select_action (bench/lerobot_act_peer.py).
#
#   WORKDIR/dataset                  actgaze's export (`demos --format lerobot --image-features`:
#                                    PNG frames, lossless, so both sides see the same pixels)
#   WORKDIR/run                      lerobot-train's output; the checkpoint is
#                                    WORKDIR/run/checkpoints/000020/pretrained_model
#   WORKDIR/chunks.safetensors       LeRobot's inputs, normalized inputs, intermediate activations
#                                    and action chunks on 8 frames; keys.txt: model.safetensors'
#                                    tensors, shapes and dtypes
#   WORKDIR/bn/pretrained_model      the checkpoint with random backbone batch-norm buffers
#                                    (lerobot_act_peer.py perturb), chunks-bn.safetensors its chunks
#   WORKDIR/explain                  `cargo xtask explain` of LeRobot's checkpoint: heatmap sheets
#                                    of the relevance w*q and the ACT attention, explain.json
#   WORKDIR/ours*/pretrained_model   the same checkpoints loaded by actgaze-act, their chunks
#                                    compared with LeRobot's (examples/parity.rs: relative
#                                    difference at most 1e-4, state dict re-saved bit for bit),
#                                    written back by actgaze-act and loaded by LeRobot again
#   WORKDIR/loss.safetensors         one training step of LeRobot's on 8 frames (dropout 0, the
#                                    VAE's noise fixed): batch, posterior, chunk, losses, gradients
#                                    and the weights after one AdamW step (lerobot_act_peer.py
#                                    loss); train-parity.txt: actgaze-act's step on the same batch
#                                    compared with it (examples/train_parity.rs); *-bn.*: the same
#                                    on the checkpoint with random batch norms
#   WORKDIR/*.json                   each step's JSON line
#
# Usage: bench/lerobot_act_peer.sh [--select CHECKPOINT] [WORKDIR]
#   --select CHECKPOINT: only load CHECKPOINT (a pretrained_model directory, e.g. one actgaze
#   wrote) with LeRobot and run select_action on WORKDIR/dataset's first frames; fails on any error.
# Environment: LEROBOT_VENV (default $HOME/.cache/actgaze/venv-lerobot, outside the repository: torch from
# PyPI is several GB), LEROBOT_VERSION (default 0.4.4), STEPS (training steps, default 20). The venv
# is made as bench/lerobot_peer.sh makes it. The dataset needs no FFmpeg (image features).
set -euo pipefail
cd "$(dirname "$0")/.."

select_only=
if [ "${1:-}" = "--select" ]; then
    select_only=$2
    shift 2
fi
work=${1:-$(mktemp -d -t actgaze-lerobot-act-peer-XXXXXX)}
venv=${LEROBOT_VENV:-$HOME/.cache/actgaze/venv-lerobot}
version=${LEROBOT_VERSION:-0.4.4}
steps=${STEPS:-20}
export HF_HUB_OFFLINE=1
mkdir -p "$work"

if ! "$venv/bin/python" -c "import lerobot" 2>/dev/null; then
    echo "== making $venv with lerobot==$version (needs several GB of disk)"
    python3 -m venv "$venv"
    "$venv/bin/pip" install --no-cache-dir "lerobot==$version"
fi
py="$venv/bin/python"
echo "== peer: lerobot $("$py" -c 'from importlib.metadata import version; print(version("lerobot"))')"

if [ ! -f "$work/dataset/meta/info.json" ]; then
    echo "== the dataset: actgaze exports 4 straw episodes"
    rm -rf "$work/dataset"
    cargo xtask demos --format lerobot --image-features --task straw --episodes 4 --config configs/smoke.toml --out "$work/dataset"
fi

if [ -n "$select_only" ]; then
    echo "== LeRobot loads $select_only and runs select_action"
    "$py" bench/lerobot_act_peer.py select --checkpoint "$select_only" --root "$work/dataset" 2>"$work/select-only.log" | tee "$work/select-only.json"
    exit "${PIPESTATUS[0]}"
fi

echo "== LeRobot trains its ACT ($steps steps, CPU)"
rm -rf "$work/run" "$work/run.log"
"$py" bench/lerobot_act_peer.py train --root "$work/dataset" --out "$work/run" --steps "$steps" 2>"$work/train.stderr" | tee "$work/train.json"
ckpt=$work/run/checkpoints/$(printf %06d "$steps")/pretrained_model

echo "== LeRobot predicts chunks on 8 frames"
"$py" bench/lerobot_act_peer.py predict --checkpoint "$ckpt" --root "$work/dataset" --out "$work/chunks.safetensors" --keys "$work/keys.txt" 2>"$work/predict.log" | tee "$work/predict.json"
echo "== LeRobot loads its checkpoint back and runs select_action"
"$py" bench/lerobot_act_peer.py select --checkpoint "$ckpt" --root "$work/dataset" 2>"$work/select.log" | tee "$work/select.json"
echo "== actgaze-act loads LeRobot's checkpoint, matches its chunks and writes it back"
rm -rf "$work/ours"
cargo run --quiet --release --package actgaze-act --example parity -- \
    "$ckpt" "$work/chunks.safetensors" "$work/ours/pretrained_model" | tee "$work/parity.txt"
echo "== LeRobot loads the checkpoint actgaze-act wrote and runs select_action"
"$py" bench/lerobot_act_peer.py select --checkpoint "$work/ours/pretrained_model" --root "$work/dataset" 2>"$work/select-ours.log" | tee "$work/select-ours.json"
echo "== LeRobot takes one training step on a fixed batch; actgaze-act takes the same and compares"
"$py" bench/lerobot_act_peer.py loss --checkpoint "$ckpt" --root "$work/dataset" --out "$work/loss.safetensors" 2>"$work/loss.log" | tee "$work/loss.json"
cargo run --quiet --release --package actgaze-act --example train_parity -- \
    "$ckpt" "$work/loss.safetensors" | tee "$work/train-parity.txt"
echo "== actgaze explains LeRobot's policy: relevance and the policy's own attention, per frame"
rm -rf "$work/explain"
cargo xtask explain --policy "$ckpt" --dataset "$work/dataset" --out "$work/explain"
test -s "$work/explain/explain.json" && ls "$work/explain"/frame-*.svg >/dev/null

echo "== the same with random backbone batch norms"
rm -rf "$work/bn"
"$py" bench/lerobot_act_peer.py perturb --checkpoint "$ckpt" --out "$work/bn/pretrained_model" 2>"$work/perturb.log" | tee "$work/perturb.json"
"$py" bench/lerobot_act_peer.py predict --checkpoint "$work/bn/pretrained_model" --root "$work/dataset" --out "$work/chunks-bn.safetensors" 2>"$work/predict-bn.log" | tee "$work/predict-bn.json"
"$py" bench/lerobot_act_peer.py select --checkpoint "$work/bn/pretrained_model" --root "$work/dataset" 2>"$work/select-bn.log" | tee "$work/select-bn.json"
rm -rf "$work/ours-bn"
cargo run --quiet --release --package actgaze-act --example parity -- \
    "$work/bn/pretrained_model" "$work/chunks-bn.safetensors" "$work/ours-bn/pretrained_model" | tee "$work/parity-bn.txt"
"$py" bench/lerobot_act_peer.py select --checkpoint "$work/ours-bn/pretrained_model" --root "$work/dataset" 2>"$work/select-ours-bn.log" | tee "$work/select-ours-bn.json"
"$py" bench/lerobot_act_peer.py loss --checkpoint "$work/bn/pretrained_model" --root "$work/dataset" --out "$work/loss-bn.safetensors" 2>"$work/loss-bn.log" | tee "$work/loss-bn.json"
cargo run --quiet --release --package actgaze-act --example train_parity -- \
    "$work/bn/pretrained_model" "$work/loss-bn.safetensors" | tee "$work/train-parity-bn.txt"
echo "== done: $work"
