#!/usr/bin/env python3
"""PyTorch twin of the actgaze policy network: a measuring instrument, not part of the product.

The twin mirrors `PolicyNet` of `actgaze-policy` layer by layer (the ViT of `actgaze-vision`,
the prefix, the flow-matching action expert and its loss) with the same parameter names and
shapes (burn's layout: a linear weight is `[d_in, d_out]`), the same batch, the same loss and
the same training step (forward, backward, global-norm clip, AdamW with the config's weight
decay and burn's epsilon), so that `cargo xtask bench` can time a Rust training step against
it with the same thread count.

Commands:

    python3 bench/twin.py describe --config configs/quick.toml
        The parameter table as JSON ({"params": [[name, shape], ...], "total": N}), computed
        without importing torch; `actgaze-train/tests/twin.rs` compares it with the Rust model.
    python3 bench/twin.py step --config C [--batch B] [--threads T] [--iters N] [--warmup W]
        Times training steps and prints JSON (median ms per step, ...).
    python3 bench/twin.py serve --config C [--batch B] [--threads T]
        The persistent mode of `cargo xtask bench`: prints one JSON line when ready, then
        answers every `step N` line on stdin with one JSON line of N per-step timings; `quit`
        (or end of input) exits.

`step` and `serve` need torch: when it cannot be imported, the twin creates `bench/.venv` and
runs `pip install torch` into it (once), then re-runs itself with that interpreter. Pass
`--no-install` to fail instead. Installer output goes to stderr; stdout carries only JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import time
import tomllib
import venv
from dataclasses import dataclass
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
VENV_DIR = BENCH_DIR / ".venv"

# The grid is always 16x16 patches per view (`actgaze_core::GRID`).
GRID = 16
PATCHES_PER_VIEW = GRID * GRID
# What the simulator fixes (`actgaze_sim::{VIEWS, STATE_DIM, ACTION_DIM}`).
VIEWS = 3
STATE_DIM = 5
ACTION_DIM = 5
# The instructions of the four tasks (`actgaze_sim::tasks::instruction`); the tokenizer of the
# trainer (`actgaze_train::data::task_tokenizer`) is fitted on all of them.
INSTRUCTIONS = {
    "straw": "insert the straw into the opening of the cup lid",
    "hose": "insert the drain hose into the opening in the metal plate",
    "lego": "assemble the yellow LEGO brick onto the orange brick",
    "connector": "plug the 24-pin connector into the motherboard socket",
}
# `actgaze_policy::Tokenizer`: ids 0 (padding) and 1 (unknown) come before the words.
PAD, UNK = 0, 1
# Additive score of a padding key in the expert (`expert::MASKED_SCORE`).
MASKED_SCORE = -1.0e9
# openpi's sin-cos time embedding periods (`expert::{MIN_PERIOD, MAX_PERIOD}`).
MIN_PERIOD, MAX_PERIOD = 4e-3, 4.0
# burn's defaults: LayerNorm epsilon, AdamW betas and epsilon.
LN_EPS = 1e-5
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-5


# ---------------------------------------------------------------------------------------------
# Configuration and the parameter table (pure Python, no torch).
# ---------------------------------------------------------------------------------------------


def words(text: str) -> list[str]:
    """Maximal runs of ASCII letters and digits, lowercased (the Rust tokenizer's words)."""
    return [w.lower() for w in re.split(r"[^A-Za-z0-9]", text) if w]


def fit_vocab() -> list[str]:
    """The sorted word set of every task instruction (id of `vocab[i]` is `i + 2`)."""
    return sorted({w for text in INSTRUCTIONS.values() for w in words(text)})


@dataclass(frozen=True)
class NetConfig:
    """`PolicyNetConfig::from_experiment` of an experiment config, as plain numbers."""

    image_side: int
    views: int
    state_dim: int
    action_dim: int
    vocab_size: int
    d_model: int
    layers: int
    heads: int
    mlp_ratio: int
    chunk: int
    expert_d_model: int
    expert_layers: int
    expert_heads: int
    expert_mlp_ratio: int
    stem: str
    state_to_actions: bool
    prefix_layers: int
    language_len: int
    time_beta_a: float
    time_beta_b: float
    time_min: float

    @property
    def patch_side(self) -> int:
        return self.image_side // GRID

    @property
    def vision_len(self) -> int:
        return self.views * PATCHES_PER_VIEW

    @property
    def prefix_len(self) -> int:
        return self.vision_len + self.language_len + 1


# Defaults of `actgaze_core::config` for the fields the twin reads (a config may omit any).
DEFAULTS = {
    "sim": {"image_side": 64},
    "vision": {"d_model": 64, "layers": 2, "heads": 4, "mlp_ratio": 2, "stem": "conv"},
    "policy": {
        "chunk": 8,
        "expert_d_model": 64,
        "expert_layers": 2,
        "expert_heads": 4,
        "prefix_layers": 0,
        "max_language_tokens": 16,
        "time_beta_a": 1.5,
        "time_beta_b": 1.0,
        "time_min": 0.001,
        "state_to_actions": True,
    },
    "optim": {"batch_size": 16, "lr": 1e-3, "weight_decay": 1e-4, "grad_clip": 1.0},
}


def section(doc: dict, name: str) -> dict:
    return {**DEFAULTS[name], **doc.get(name, {})}


def load_config(path: Path) -> tuple[dict, NetConfig]:
    """Reads an experiment TOML and returns it with the network it describes."""
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    sim, vision, policy = section(doc, "sim"), section(doc, "vision"), section(doc, "policy")
    cfg = NetConfig(
        image_side=int(sim["image_side"]),
        views=VIEWS,
        state_dim=STATE_DIM,
        action_dim=ACTION_DIM,
        vocab_size=len(fit_vocab()) + 2,
        d_model=int(vision["d_model"]),
        layers=int(vision["layers"]),
        heads=int(vision["heads"]),
        mlp_ratio=int(vision["mlp_ratio"]),
        chunk=int(policy["chunk"]),
        expert_d_model=int(policy["expert_d_model"]),
        expert_layers=int(policy["expert_layers"]),
        expert_heads=int(policy["expert_heads"]),
        # `from_experiment` takes the expert's MLP ratio from `[vision]`.
        expert_mlp_ratio=int(vision["mlp_ratio"]),
        stem=str(vision["stem"]),
        state_to_actions=bool(policy["state_to_actions"]),
        prefix_layers=int(policy["prefix_layers"]),
        language_len=int(policy["max_language_tokens"]),
        time_beta_a=float(policy["time_beta_a"]),
        time_beta_b=float(policy["time_beta_b"]),
        time_min=float(policy["time_min"]),
    )
    if cfg.image_side <= 0 or cfg.image_side % GRID:
        raise SystemExit(f"sim.image_side = {cfg.image_side} is not a positive multiple of 16")
    if cfg.stem not in ("linear", "conv"):
        raise SystemExit(f"vision.stem = {cfg.stem!r} is neither \"linear\" nor \"conv\"")
    if cfg.d_model % cfg.heads or cfg.expert_d_model % cfg.expert_heads:
        raise SystemExit("heads must divide the width (vision.heads, policy.expert_heads)")
    return doc, cfg


def stage1_optim(doc: dict) -> dict:
    """The `[stage1.optim]` section with defaults."""
    return {**DEFAULTS["optim"], **doc.get("stage1", {}).get("optim", {})}


Shape = tuple[int, ...]


def linear(prefix: str, d_in: int, d_out: int) -> list[tuple[str, Shape]]:
    """burn's `Linear`: weight `[d_in, d_out]` (row layout), bias `[d_out]`."""
    return [(f"{prefix}.weight", (d_in, d_out)), (f"{prefix}.bias", (d_out,))]


def layer_norm(prefix: str, d: int) -> list[tuple[str, Shape]]:
    """burn's `LayerNorm`: gamma and beta `[d]`."""
    return [(f"{prefix}.gamma", (d,)), (f"{prefix}.beta", (d,))]


def conv(prefix: str, c_in: int, c_out: int, kernel: int) -> list[tuple[str, Shape]]:
    """burn's `Conv2d`: weight `[c_out, c_in, k, k]` (torch's layout), bias `[c_out]`."""
    return [(f"{prefix}.weight", (c_out, c_in, kernel, kernel)), (f"{prefix}.bias", (c_out,))]


# `actgaze_vision::stem`: the first layer's width, doubled per layer up to `d_model`.
STEM_FIRST_WIDTH = 16


@dataclass(frozen=True)
class StemLayer:
    """One downsampling convolution of `ConvStemConfig::layers`."""

    c_in: int
    c_out: int
    kernel: int
    stride: int
    padding: int


def stem_layers(patch_side: int, d_model: int) -> list[StemLayer]:
    """3x3 stride-2 (padding 1) layers while the remaining factor is even, then one of the
    remaining odd stride (kernel = stride, padding 0) if it is > 1."""
    out: list[StemLayer] = []
    remaining, c_in = patch_side, 3

    def push(kernel: int, stride: int, padding: int) -> None:
        nonlocal c_in
        c_out = min(STEM_FIRST_WIDTH << min(len(out), 16), d_model)
        out.append(StemLayer(c_in, c_out, kernel, stride, padding))
        c_in = c_out

    while remaining > 1 and remaining % 2 == 0:
        push(3, 2, 1)
        remaining //= 2
    if remaining > 1:
        push(remaining, remaining, 0)
    return out


def block(prefix: str, d: int, mlp_ratio: int) -> list[tuple[str, Shape]]:
    """`actgaze_vision::Block`, in field order."""
    return [
        *layer_norm(f"{prefix}.norm_attn", d),
        *linear(f"{prefix}.qkv", d, 3 * d),
        *linear(f"{prefix}.proj", d, d),
        *layer_norm(f"{prefix}.norm_mlp", d),
        *linear(f"{prefix}.mlp_in", d, mlp_ratio * d),
        *linear(f"{prefix}.mlp_out", mlp_ratio * d, d),
    ]


def param_shapes(cfg: NetConfig) -> list[tuple[str, Shape]]:
    """Every parameter of `PolicyNet` in burn's traversal order (struct field order)."""
    d, p = cfg.d_model, cfg.patch_side
    out: list[tuple[str, Shape]] = []
    # PrefixEncoder { vit, language, language_pos, state_in, state_out, layers }
    vit = "prefix.vit"
    # Vit { patch_embed: Option, stem: Option, ... }: one of the two.
    if cfg.stem == "linear":
        out += linear(f"{vit}.patch_embed", 3 * p * p, d)
    else:
        layers = stem_layers(p, d)
        for i, l in enumerate(layers):
            out += conv(f"{vit}.stem.convs.{i}", l.c_in, l.c_out, l.kernel)
        out += conv(f"{vit}.stem.proj", layers[-1].c_out if layers else 3, d, 1)
    out += [(f"{vit}.pos_embed", (PATCHES_PER_VIEW, d)), (f"{vit}.view_embed", (cfg.views, d))]
    for i in range(cfg.layers):
        out += block(f"{vit}.blocks.{i}", d, cfg.mlp_ratio)
    out += layer_norm(f"{vit}.norm", d)
    out += [("prefix.language.weight", (cfg.vocab_size, d))]
    out += [("prefix.language_pos", (cfg.language_len, d))]
    out += linear("prefix.state_in", cfg.state_dim, d)
    out += linear("prefix.state_out", d, d)
    for i in range(cfg.prefix_layers):
        out += block(f"prefix.layers.{i}", d, cfg.mlp_ratio)
    # ActionExpert { action_in, time_in, time_out, pos, state_embed: Option, layers, norm_out,
    # action_out }
    e = cfg.expert_d_model
    out += linear("expert.action_in", cfg.action_dim, e)
    out += linear("expert.time_in", 2 * e, e)
    out += linear("expert.time_out", e, e)
    out += [("expert.pos", (cfg.chunk, e))]
    if cfg.state_to_actions:
        out += linear("expert.state_embed.input", cfg.state_dim, e)
        out += linear("expert.state_embed.output", e, e)
    for i in range(cfg.expert_layers):
        layer = f"expert.layers.{i}"
        out += layer_norm(f"{layer}.prefix_norm", d)
        out += linear(f"{layer}.prefix_kv", d, 2 * e)
        out += block(layer, e, cfg.expert_mlp_ratio)
    out += layer_norm("expert.norm_out", e)
    out += linear("expert.action_out", e, cfg.action_dim)
    return out


def describe(cfg: NetConfig) -> dict:
    table = param_shapes(cfg)
    return {
        "params": [[name, list(shape)] for name, shape in table],
        "total": sum(math.prod(shape) for _, shape in table),
    }


# ---------------------------------------------------------------------------------------------
# The virtual environment with torch, on demand.
# ---------------------------------------------------------------------------------------------


def venv_python() -> Path:
    return VENV_DIR / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def in_venv() -> bool:
    return Path(sys.prefix).resolve() == VENV_DIR.resolve()


def ensure_torch(allow_install: bool, installed: bool) -> None:
    """Returns when torch imports; otherwise re-executes this script inside `bench/.venv`,
    creating it and installing torch first (`installed`: that was done, do not retry). Exits
    with a JSON error line when it cannot."""
    try:
        import torch  # noqa: F401

        return
    except ImportError as e:
        if installed:
            fail(f"torch still does not import after pip install: {e}")
    py = venv_python()
    if not in_venv():
        if not py.exists():
            if not allow_install:
                fail("torch is not importable and bench/.venv does not exist (--no-install)")
            print(f"twin: creating {VENV_DIR}", file=sys.stderr)
            venv.EnvBuilder(with_pip=True).create(VENV_DIR)
        probe = subprocess.run([str(py), "-c", "import torch"], capture_output=True)
        if probe.returncode == 0:
            os.execv(str(py), [str(py), str(Path(__file__).resolve()), *sys.argv[1:]])
    if not allow_install:
        fail("torch is not installed in bench/.venv (--no-install)")
    print("twin: pip install torch into bench/.venv (once; a large download)", file=sys.stderr)
    pip = subprocess.run(
        [str(py), "-m", "pip", "install", "-r", str(BENCH_DIR / "requirements.txt")],
        stdout=sys.stderr,
        stderr=sys.stderr,
    )
    if pip.returncode != 0:
        fail(f"pip install torch into bench/.venv failed (exit {pip.returncode})")
    os.execv(str(py), [str(py), str(Path(__file__).resolve()), "--installed", *sys.argv[1:]])


def fail(reason: str) -> None:
    print(json.dumps({"error": reason}), flush=True)
    raise SystemExit(2)


# ---------------------------------------------------------------------------------------------
# The torch model (imported only by `step` and `serve`).
# ---------------------------------------------------------------------------------------------


def build_twin(cfg: NetConfig, device: str):
    import torch
    import torch.nn.functional as F
    from torch import nn

    def init_param(name: str, shape: Shape) -> torch.Tensor:
        """burn's initializers: linear and convolution weights and biases U(-k, k) with
        k = sqrt(1 / fan_in) (KaimingUniform with gain 1/sqrt(3)); embeddings N(0, 0.02);
        LayerNorm ones/zeros."""
        leaf = name.rsplit(".", 1)[-1]
        if leaf == "gamma":
            return torch.ones(shape)
        if leaf == "beta":
            return torch.zeros(shape)
        if leaf in ("weight", "bias") and not name.startswith("prefix.language."):
            k = math.sqrt(1.0 / fan_in[name.rsplit(".", 1)[0]])
            return torch.empty(shape).uniform_(-k, k)
        return torch.empty(shape).normal_(0.0, 0.02)

    def weight_fan_in(shape: Shape) -> int:
        # Linear `[d_in, d_out]`; Conv2d `[c_out, c_in, k, k]`.
        return shape[0] if len(shape) == 2 else math.prod(shape[1:])

    table = param_shapes(cfg)
    fan_in = {n.rsplit(".", 1)[0]: weight_fan_in(s) for n, s in table if n.endswith(".weight")}
    stem_plan = stem_layers(cfg.patch_side, cfg.d_model)

    class Twin(nn.Module):
        """`PolicyNet` with parameters named by their burn paths (dots kept in a dict)."""

        def __init__(self) -> None:
            super().__init__()
            self.p = nn.ParameterDict()
            self.names = [name for name, _ in table]
            for name, shape in table:
                self.p[name.replace(".", "/")] = nn.Parameter(init_param(name, shape))
            freq = []
            half = cfg.expert_d_model // 2
            for i in range(half):
                fraction = i / (half - 1) if half > 1 else 0.0
                period = MIN_PERIOD * (MAX_PERIOD / MIN_PERIOD) ** fraction
                freq.append(2.0 * math.pi / period)
            self.register_buffer("freq", torch.tensor(freq, dtype=torch.float32).reshape(1, half))

        def w(self, name: str) -> torch.Tensor:
            return self.p[name.replace(".", "/")]

        def lin(self, name: str, x: torch.Tensor) -> torch.Tensor:
            # burn: `O = I W + b` with W `[d_in, d_out]`.
            return torch.addmm(
                self.w(f"{name}.bias"), x.reshape(-1, x.shape[-1]), self.w(f"{name}.weight")
            ).reshape(*x.shape[:-1], -1)

        def ln(self, name: str, x: torch.Tensor) -> torch.Tensor:
            d = x.shape[-1]
            return F.layer_norm(x, (d,), self.w(f"{name}.gamma"), self.w(f"{name}.beta"), LN_EPS)

        def block(self, name: str, x: torch.Tensor, heads: int, keep=None) -> torch.Tensor:
            """`Block::forward`: pre-norm fused attention (`keep` [b, n], True = attend)."""
            b, n, d = x.shape
            dk = d // heads
            qkv = self.lin(f"{name}.qkv", self.ln(f"{name}.norm_attn", x))
            qkv = qkv.reshape(b, n, 3, heads, dk).permute(2, 0, 3, 1, 4)
            mask = None if keep is None else keep.reshape(b, 1, 1, n)
            ctx = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask)
            x = x + self.lin(f"{name}.proj", ctx.transpose(1, 2).reshape(b, n, d))
            hidden = F.gelu(self.lin(f"{name}.mlp_in", self.ln(f"{name}.norm_mlp", x)))
            return x + self.lin(f"{name}.mlp_out", hidden)

        def vision(self, images: torch.Tensor) -> torch.Tensor:
            """`Vit::forward`: `[b, views, 3, s, s]` -> `[b, views * 256, d]`."""
            b, k, c, h, w = images.shape
            p, n, d = h // GRID, PATCHES_PER_VIEW, cfg.d_model
            vit = "prefix.vit"
            pixels = images * 2.0 - 1.0
            if cfg.stem == "linear":
                patches = (
                    pixels.reshape(b * k, c, GRID, p, GRID, p)
                    .permute(0, 2, 4, 1, 3, 5)
                    .reshape(b * k, n, c * p * p)
                )
                embedded = self.lin(f"{vit}.patch_embed", patches)
            else:
                # `ConvStem::forward`: convolutions with GELU between, the 1x1 projection, then
                # the 16x16 grid row-major as tokens.
                x = pixels.reshape(b * k, c, h, w)
                for i, l in enumerate(stem_plan):
                    name = f"{vit}.stem.convs.{i}"
                    x = F.gelu(
                        F.conv2d(
                            x,
                            self.w(f"{name}.weight"),
                            self.w(f"{name}.bias"),
                            stride=l.stride,
                            padding=l.padding,
                        )
                    )
                x = F.conv2d(x, self.w(f"{vit}.stem.proj.weight"), self.w(f"{vit}.stem.proj.bias"))
                embedded = x.reshape(b * k, d, n).transpose(1, 2)
            # Rust selects the view embeddings of the encoded views (all of them here).
            ids = torch.arange(k, device=images.device)
            view = self.w(f"{vit}.view_embed").index_select(0, ids).reshape(1, k, 1, d)
            x = (
                embedded.reshape(b, k, n, d)
                + self.w(f"{vit}.pos_embed").reshape(1, 1, n, d)
                + view
            ).reshape(b * k, n, d)
            for i in range(cfg.layers):
                x = self.block(f"{vit}.blocks.{i}", x, cfg.heads)
            return self.ln(f"{vit}.norm", x).reshape(b, k * n, d)

        def prefix(self, vision, state, ids, padding):
            """`PrefixEncoder::forward`: tokens `[vision | language | state]` and key padding."""
            b, nv, d = vision.shape
            lang = F.embedding(ids, self.w("prefix.language.weight")) + self.w(
                "prefix.language_pos"
            ).reshape(1, cfg.language_len, d)
            state_token = self.lin(
                "prefix.state_out", F.silu(self.lin("prefix.state_in", state))
            ).reshape(b, 1, d)
            tokens = torch.cat([vision, lang, state_token], 1)
            no_pad = lambda m: torch.zeros(b, m, dtype=torch.bool, device=vision.device)  # noqa: E731
            key_padding = torch.cat([no_pad(nv), padding, no_pad(1)], 1)
            for i in range(cfg.prefix_layers):
                tokens = self.block(f"prefix.layers.{i}", tokens, cfg.heads, ~key_padding)
            return tokens, key_padding

        def expert(self, tokens, key_padding, state, x_t, t):
            """`ActionExpert::cache` + `forward`: velocity `[b, chunk, A]`, alpha `[b, V*256]`."""
            b, np_, _ = tokens.shape
            n, e, h = cfg.chunk, cfg.expert_d_model, cfg.expert_heads
            dk = e // h
            key_bias = torch.cat(
                [key_padding.float() * MASKED_SCORE, torch.zeros(b, n, device=tokens.device)], 1
            ).reshape(b, 1, 1, np_ + n)
            angle = t.reshape(b, 1) * self.freq
            time_emb = torch.cat([angle.sin(), angle.cos()], 1).reshape(b, 1, e).expand(b, n, e)
            x = torch.cat([self.lin("expert.action_in", x_t), time_emb], 2)
            x = self.lin("expert.time_out", F.silu(self.lin("expert.time_in", x)))
            x = x + self.w("expert.pos").reshape(1, n, e)
            if cfg.state_to_actions:
                # The state embedding `e_s`, once per chunk, on every action token.
                e_s = self.lin(
                    "expert.state_embed.output", F.silu(self.lin("expert.state_embed.input", state))
                )
                x = x + e_s.reshape(b, 1, e)
            alpha = None
            for i in range(cfg.expert_layers):
                name = f"expert.layers.{i}"
                kv = self.lin(f"{name}.prefix_kv", self.ln(f"{name}.prefix_norm", tokens))
                kv = kv.reshape(b, np_, 2, h, dk).permute(2, 0, 3, 1, 4)
                qkv = self.lin(f"{name}.qkv", self.ln(f"{name}.norm_attn", x))
                qkv = qkv.reshape(b, n, 3, h, dk).permute(2, 0, 3, 1, 4)
                keys = torch.cat([kv[0], qkv[1]], 2)
                values = torch.cat([kv[1], qkv[2]], 2)
                scores = qkv[0].matmul(keys.transpose(2, 3)) * (1.0 / math.sqrt(dk)) + key_bias
                probs = torch.softmax(scores, 3)  # explicit: alpha comes from it
                layer_alpha = probs[..., : cfg.vision_len].mean(1).mean(1)
                alpha = layer_alpha if alpha is None else alpha + layer_alpha
                ctx = probs.matmul(values).transpose(1, 2).reshape(b, n, e)
                x = x + self.lin(f"{name}.proj", ctx)
                hidden = F.gelu(self.lin(f"{name}.mlp_in", self.ln(f"{name}.norm_mlp", x)))
                x = x + self.lin(f"{name}.mlp_out", hidden)
            alpha = alpha / alpha.sum(1, keepdim=True)
            velocity = self.lin("expert.action_out", self.ln("expert.norm_out", x))
            return velocity, alpha

        def loss(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
            """`PolicyNet::loss`: per-sample `mean_{h,a} (v - u)^2` and alpha."""
            vision = self.vision(batch["images"])
            tokens, key_padding = self.prefix(
                vision, batch["state"], batch["ids"], batch["padding"]
            )
            t = batch["t"]
            actions, noise = batch["actions"], batch["noise"]
            tt = t.reshape(-1, 1, 1)
            x_t = noise * tt + actions * (1.0 - tt)
            u = noise - actions
            velocity, alpha = self.expert(tokens, key_padding, batch["state"], x_t, t)
            per_sample = (velocity - u).square().reshape(velocity.shape[0], -1).mean(1)
            return per_sample, alpha

    model = Twin().to(device)
    got = [(n, tuple(model.w(n).shape)) for n in model.names]
    assert got == table, "the torch module's parameters differ from param_shapes()"
    return model


def make_batch(cfg: NetConfig, batch: int, task: str, device: str) -> dict:
    """Random inputs of the training batch's shapes; the instruction is the task's."""
    import torch

    vocab = fit_vocab()
    ids_of = {w: i + 2 for i, w in enumerate(vocab)}
    tokens = [ids_of.get(w, UNK) for w in words(INSTRUCTIONS[task])][: cfg.language_len]
    pad = cfg.language_len - len(tokens)
    ids = torch.tensor([tokens + [PAD] * pad] * batch, dtype=torch.long)
    padding = torch.tensor([[False] * len(tokens) + [True] * pad] * batch)
    beta = torch.distributions.Beta(cfg.time_beta_a, cfg.time_beta_b)
    t = beta.sample((batch,)) * (1.0 - cfg.time_min) + cfg.time_min
    s = cfg.image_side
    out = {
        "images": torch.rand(batch, cfg.views, 3, s, s),
        "state": torch.randn(batch, cfg.state_dim),
        "ids": ids,
        "padding": padding,
        "actions": torch.randn(batch, cfg.chunk, cfg.action_dim),
        "noise": torch.randn(batch, cfg.chunk, cfg.action_dim),
        "t": t.float(),
    }
    return {k: v.to(device) for k, v in out.items()}


class Trainer:
    """One Stage I step as `actgaze-train` takes it: loss (read back), backward, global-norm
    clip, AdamW (burn's betas and epsilon, the config's weight decay, the peak lr)."""

    def __init__(self, config: Path, batch: int | None, threads: int, device: str, seed: int):
        import torch

        doc, self.cfg = load_config(config)
        optim = stage1_optim(doc)
        self.batch = int(batch or optim["batch_size"])
        if threads > 0:
            torch.set_num_threads(threads)
        torch.manual_seed(seed)
        self.device = device
        self.model = build_twin(self.cfg, device)
        self.params = list(self.model.parameters())
        self.optim = torch.optim.AdamW(
            self.params,
            lr=float(optim["lr"]),
            betas=ADAM_BETAS,
            eps=ADAM_EPS,
            weight_decay=float(optim["weight_decay"]),
        )
        self.grad_clip = float(optim["grad_clip"])
        self.data = make_batch(self.cfg, self.batch, doc.get("task", "straw"), device)
        self.last_loss = float("nan")

    def sync(self) -> None:
        import torch

        if self.device.startswith("cuda"):
            torch.cuda.synchronize()

    def step(self) -> float:
        """One step; returns its wall seconds."""
        import torch

        self.sync()
        start = time.perf_counter()
        per_sample, _alpha = self.model.loss(self.data)
        loss = per_sample.mean()
        self.last_loss = loss.item()
        loss.backward()
        if self.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.params, self.grad_clip)
        self.optim.step()
        self.optim.zero_grad(set_to_none=True)
        self.sync()
        return time.perf_counter() - start

    def info(self) -> dict:
        import torch

        return {
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "device": self.device,
            "batch": self.batch,
            "params": sum(p.numel() for p in self.params),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        }


def cmd_step(args) -> None:
    ensure_torch(not args.no_install, args.installed)
    trainer = Trainer(args.config, args.batch, args.threads, args.device, args.seed)
    for _ in range(args.warmup):
        trainer.step()
    times = [trainer.step() for _ in range(args.iters)]
    ms = [t * 1e3 for t in times]
    print(
        json.dumps(
            {
                **trainer.info(),
                "config": str(args.config),
                "iters": args.iters,
                "warmup": args.warmup,
                "median_ms": statistics.median(ms),
                "min_ms": min(ms),
                "max_ms": max(ms),
                "times_ms": ms,
                "loss": trainer.last_loss,
            }
        ),
        flush=True,
    )


def cmd_serve(args) -> None:
    ensure_torch(not args.no_install, args.installed)
    trainer = Trainer(args.config, args.batch, args.threads, args.device, args.seed)
    print(json.dumps({"ready": True, **trainer.info()}), flush=True)
    for line in sys.stdin:
        words_ = line.split()
        if not words_:
            continue
        if words_[0] == "quit":
            break
        if words_[0] == "step" and len(words_) == 2 and words_[1].isdigit():
            times = [trainer.step() for _ in range(int(words_[1]))]
            print(json.dumps({"times_s": times, "loss": trainer.last_loss}), flush=True)
        else:
            print(json.dumps({"error": f"unknown command {line.strip()!r}"}), flush=True)


def main() -> None:
    # libgomp (torch's OpenMP) spin-waits between parallel regions by default; when another
    # process holds a core of a small machine, every op then waits for a descheduled spinner
    # (measured here: 2.0 s instead of 0.16 s per probe step at 2 threads). Waiting threads
    # sleep instead, as rayon's do, unless the environment says otherwise. Set before torch
    # loads; reported in the `info` of every answer.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--installed", action="store_true", help=argparse.SUPPRESS)
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("describe", help="the parameter table as JSON (no torch)")
    d.add_argument("--config", type=Path, required=True)
    for name in ("step", "serve"):
        s = sub.add_parser(name)
        s.add_argument("--config", type=Path, required=True)
        s.add_argument("--batch", type=int, default=None, help="default: [stage1.optim] batch_size")
        s.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
        s.add_argument("--device", default="cpu", help="cpu or cuda")
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--no-install", action="store_true", help="never create bench/.venv")
        if name == "step":
            s.add_argument("--iters", type=int, default=10)
            s.add_argument("--warmup", type=int, default=2)
    args = parser.parse_args()
    if args.command == "describe":
        _, cfg = load_config(args.config)
        print(json.dumps(describe(cfg)))
    elif args.command == "step":
        cmd_step(args)
    else:
        cmd_serve(args)


if __name__ == "__main__":
    main()
