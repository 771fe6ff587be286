#!/usr/bin/env bash
# The GPU check: for when a real GPU is at hand. Builds the wgpu backend, runs the wgpu parity
# tests (xtask/tests/wgpu.rs: burn's wgpu against burn-flex, and the smoke preset on wgpu), then
# `bench --backend wgpu` at the quick and paper sizes (the PyTorch twin on CUDA where torch sees
# one; without it the twin is skipped and said so), and writes one JSON with the card, the date,
# the commit, the tests' outcome and the benchmark's ratios.
#
# Usage: bash bench/gpu-check.sh [OUT_DIR]      (default: gpu-check/)
# Budget: about 10 minutes on one GPU after the build (the build itself: about 20 minutes).
# Environment: ROUNDS and ITERS for the benchmark (default 3 and 2); SIZES (default quick,paper).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-gpu-check}"
mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"
ROUNDS="${ROUNDS:-3}"
ITERS="${ITERS:-2}"
SIZES="${SIZES:-quick,paper}"

commit="$(git rev-parse HEAD 2>/dev/null || echo unknown)"
git diff --quiet HEAD 2>/dev/null || commit="$commit (with uncommitted changes)"
card="unknown"
if command -v nvidia-smi >/dev/null; then
    card="$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | head -1)"
elif command -v vulkaninfo >/dev/null; then
    card="$(vulkaninfo --summary 2>/dev/null | sed -n 's/.*deviceName *= *//p' | head -1)"
fi
echo "== GPU check on: $card"

echo "== build (release, wgpu)"
start=$(date +%s)
cargo build --release --package xtask --features wgpu
cargo test --release --package xtask --features wgpu --test wgpu --no-run
build_s=$(( $(date +%s) - start ))

echo "== wgpu parity tests"
start=$(date +%s)
tests_status="passed"
if ! cargo test --release --package xtask --features wgpu --test wgpu -- --nocapture \
    >"$OUT/wgpu-tests.log" 2>&1; then
    tests_status="failed"
fi
tests_s=$(( $(date +%s) - start ))
tail -5 "$OUT/wgpu-tests.log"

echo "== bench --backend wgpu --sizes $SIZES"
start=$(date +%s)
bench_status="ran"
if ! cargo xtask-gpu bench --backend wgpu --sizes "$SIZES" --rounds "$ROUNDS" --iters "$ITERS" \
    --out "$OUT/bench.json" 2>&1 | tee "$OUT/bench.log"; then
    bench_status="failed"
fi
bench_s=$(( $(date +%s) - start ))

python3 - "$OUT" "$card" "$tests_status" "$tests_s" "$bench_status" "$bench_s" "$build_s" "$commit" <<'EOF'
import datetime, json, pathlib, sys

out, card, tests, tests_s, bench, bench_s, build_s, commit = sys.argv[1:]
out = pathlib.Path(out)
bench_json = out / "bench.json"
sizes = {}
if bench_json.is_file():
    data = json.loads(bench_json.read_text())
    for name, size in data.get("sizes", {}).items():
        sizes[name] = {
            "ratios": size.get("ratios"),
            "twin": size.get("twin", {}).get("status"),
            "ms_rust_train_step": size.get("ms", {}).get("rust_train_step"),
        }
log = (out / "wgpu-tests.log").read_text(errors="replace") if (out / "wgpu-tests.log").is_file() else ""
summary = [l for l in log.splitlines() if l.startswith("test result:")]
result = {
    "card": card,
    "date": datetime.date.today().isoformat(),
    "commit": commit,
    "build_s": int(build_s),
    "parity_tests": {"status": tests, "seconds": int(tests_s), "summary": summary},
    "bench": {"status": bench, "seconds": int(bench_s), "sizes": sizes},
}
(out / "gpu-check.json").write_text(json.dumps(result, indent=2) + "\n")
print(json.dumps(result, indent=2))
EOF
echo "== wrote $OUT/gpu-check.json"
[ "$tests_status" = "passed" ] && [ "$bench_status" = "ran" ]
