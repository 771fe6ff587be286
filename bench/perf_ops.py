"""Per-operation profile of a training step from `perf script` output.

A measuring instrument, like `twin.py`: standard library only, never needed by the tests.

    cargo build --release -p actgaze-bench --example profile
    RAYON_NUM_THREADS=1 perf record -e cpu-clock -F 299 --call-graph dwarf,32768 -o perf.data -- \
        target/release/examples/profile stage1 configs/quick.toml 12
    perf script -i perf.data -F tid,time,ip,sym | python3 bench/perf_ops.py

Each sample is put in a phase (forward, backward, optimizer, gradient clip, other) by the
frames of its call stack: backward when burn's autodiff server is executing graph steps,
forward when the model's loss is on the stack, and so on. Samples of a rayon worker carry no
caller frames; they take the phase of the main thread's sample just before them (with one rayon
thread the main thread is blocked while the worker runs its job). Within a phase a sample is
charged to the burn operation on its stack (the autodiff op a forward called, the `Backward`
step of a backward) and to its innermost kernel (gemm, expf, erff, memmove, memset, page
clearing, ...). The tables print the share of all samples.
"""

import collections
import re
import sys

BACKWARD_STEP = re.compile(r"Autodiff<B,C>>::(\w+)::(\w+) as burn_autodiff::ops::backward")
AUTODIFF_OP = re.compile(r"for burn_autodiff::backend::Autodiff<B,C>>::(\w+)$")
FLEX_OP = re.compile(r"for burn_flex::backend::Flex>::(\w+)$")
MODEL = re.compile(r"^(actgaze_\w+::[\w:]+?)(::\{\{closure\}\})?$")


def kernel(frames):
    """The innermost frame, named by the kind of work it does."""
    top = frames[0]
    if top.startswith("[k]"):
        if any("page_fault" in f for f in frames):
            return "page faults (new allocations)"
        return "kernel (scheduler, syscalls)"
    # The innermost frames are often inlined helpers (`execute`, `asuint`, `write`); the first
    # few frames together name the kernel.
    name = "\n".join(f[4:] for f in frames[:6])
    for key, label in [
        ("gemm", "gemm"),
        ("expf", "expf (libm, scalar)"),
        ("asuint", "expf (libm, scalar)"),
        ("erf", "erff (libm, scalar)"),
        ("memmove", "memmove"),
        ("memcpy", "memmove"),
        ("copy_nonoverlapping", "memmove"),
        ("pack_generic", "gemm"),
        ("memset", "memset"),
        ("_mi_", "allocator"),
        ("mi_", "allocator"),
        ("copy_2d_tiled", "strided copy"),
        ("macerator", "SIMD elementwise"),
        ("simd::", "SIMD elementwise"),
        ("zip", "elementwise (zip)"),
        ("unary_op", "elementwise (unary)"),
        ("binary_op", "elementwise (binary)"),
        ("scalar_op", "elementwise (scalar)"),
        ("reduce", "reduction"),
        ("sum", "reduction"),
        ("rayon", "rayon scheduling"),
    ]:
        if key in name:
            return label
    return "other"


def classify(frames):
    """(phase, op) of one sample from its frames, innermost first."""
    names = [f[4:] for f in frames]
    joined = "\n".join(names)
    if "execute_steps" in joined:
        phase = "backward"
        op = next((m.group(1) for m in map(BACKWARD_STEP.search, names) if m), None)
        if op is None:
            op = "graph bookkeeping"
    elif any(n.startswith("burn_optim::optim::adamw") or "as burn_optim::optim::base::Optimizer" in n for n in names):
        phase, op = "optimizer (AdamW)", None
    elif any(n.startswith(("actgaze_train::grads::", "actgaze_train::pcgrad::")) for n in names):
        phase, op = "gradient clip, sums, PCGrad", None
    elif any(n.startswith(("actgaze_policy::", "actgaze_vision::", "actgaze_gaze::")) for n in names):
        phase = "forward"
        op = None
    else:
        phase, op = "other", None
    if op is None:
        op = next((m.group(1) for m in map(AUTODIFF_OP.search, names) if m), None)
    if op is None:
        op = next((m.group(1) for m in map(FLEX_OP.search, names) if m), None)
    if op is None:
        op = "(no burn op on the stack)"
    model = next(
        (m.group(1) for m in map(MODEL.match, names) if m and "bench" not in m.group(1)), "-"
    )
    return phase, op, model


def parse(lines):
    """Yields (tid, time, frames) per sample; frames are '[k] name' or '[u] name'."""
    head, frames = None, []
    for line in lines:
        line = line.rstrip("\n")
        if not line.strip():
            if head is not None:
                yield head[0], head[1], frames
            head, frames = None, []
            continue
        if not line.startswith(("\t", " ")) or head is None and not line.startswith("\t"):
            parts = line.split()
            if head is None and parts:
                tid = parts[0]
                time = float(parts[1].rstrip(":")) if len(parts) > 1 else 0.0
                head = (tid, time)
                continue
        parts = line.strip().split(None, 1)
        if len(parts) != 2:
            continue
        ip, sym = parts
        sym = sym.replace(" (inlined)", "")
        kind = "[k]" if ip.startswith("ffffffff8") else "[u]"
        if sym == "[unknown]":
            continue
        frames.append(f"{kind} {sym}")
    if head is not None:
        yield head[0], head[1], frames


def main():
    samples = [s for s in parse(sys.stdin) if s[2]]
    if not samples:
        sys.exit("no samples with call stacks on stdin (record with --call-graph dwarf)")
    counts = collections.Counter(tid for tid, _, _ in samples)
    main_tid = counts.most_common(1)[0][0]
    # Main thread first, in time order, so workers can take the phase of the sample before.
    samples.sort(key=lambda s: s[1])
    last_phase = "other"
    rows = []
    for tid, _, frames in samples:
        phase, op, model = classify(frames)
        if tid == main_tid:
            last_phase = phase
        elif phase in ("other", "forward") and "actgaze_" not in "".join(frames):
            phase = last_phase
        rows.append((phase, op, model, kernel(frames)))
    total = len(rows)

    def pct(n):
        return f"{100.0 * n / total:5.1f}%"

    print(f"{total} samples ({counts[main_tid]} on the main thread)\n")
    by_phase = collections.Counter(r[0] for r in rows)
    print("phase                               share")
    for phase, n in by_phase.most_common():
        print(f"{phase:<34} {pct(n)}")
    print("\nkernel (innermost frame)            share")
    for k, n in collections.Counter(r[3] for r in rows).most_common(14):
        print(f"{k:<34} {pct(n)}")
    for phase in ("forward", "backward"):
        sub = [r for r in rows if r[0] == phase]
        if not sub:
            continue
        print(f"\n{phase}: by burn op (top kernels inside)")
        for op, n in collections.Counter(r[1] for r in sub).most_common(14):
            ks = collections.Counter(r[3] for r in sub if r[1] == op).most_common(3)
            inside = ", ".join(f"{k} {100.0 * m / n:.0f}%" for k, m in ks)
            print(f"  {op:<32} {pct(n)}   {inside}")
    sub = [r for r in rows if r[0] == "forward"]
    if sub:
        print("\nforward: by model function (innermost actgaze frame)")
        for model, n in collections.Counter(r[2] for r in sub).most_common(10):
            print(f"  {model:<60} {pct(n)}")


if __name__ == "__main__":
    main()
