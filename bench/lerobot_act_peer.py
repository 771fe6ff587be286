#!/usr/bin/env python3
"""LeRobot's own ACT as the reference of actgaze's ACT (crate actgaze-act).

Run it through `bench/lerobot_act_peer.sh`, which makes the venv, exports a dataset and calls
the three steps in turn:

    python bench/lerobot_act_peer.py train --root DATASET --out RUN [--steps N]
        Trains LeRobot's ACT on a LeRobot v3.0 dataset with LeRobot's own training script
        (`lerobot.scripts.lerobot_train`, as `lerobot-train` runs it: ImageNet mean and std for
        the cameras, the dataset's for state and action, ACT's optimizer preset) on the CPU, from
        a randomly initialised backbone (`pretrained_backbone_weights=None`: nothing fetched), in
        a small but complete configuration (SMALL below; every camera and the state of the
        dataset, the VAE on). LeRobot saves the checkpoint as it always does, under
        RUN/checkpoints/NNNNNN/pretrained_model: config.json, model.safetensors,
        train_config.json, policy_preprocessor.json and policy_postprocessor.json with their
        stats files (`*_normalizer_processor.safetensors`, `*_unnormalizer_processor.safetensors`).
    python bench/lerobot_act_peer.py predict --checkpoint DIR --root DATASET --out FILE [--frames N]
        Loads the checkpoint with LeRobot (`ACTPolicy.from_pretrained`, the processors with
        `make_pre_post_processors(..., pretrained_path=DIR)`), takes N frames spread evenly over
        the dataset, runs the preprocessor, `policy.predict_action_chunk` (eval mode: the
        latent is zeros, no dropout) and the postprocessor, and writes to FILE (safetensors):
            <camera feature> and observation.state     the raw inputs, images float in [0, 1]
                                                       [N, 3, H, W], state [N, state_dim]
            normalized.<feature>                       the same after the preprocessor, what
                                                       the model saw
            chunk.normalized                           the model's output [N, chunk, action_dim]
            chunk                                      after the postprocessor (unnormalized)
            frame.index, frame.episode_index,          which dataset frames these are (int64)
            frame.frame_index
            action                                     the dataset's action at those frames
        With --keys FILE, also every tensor of model.safetensors, its shape and dtype, a line each.
    python bench/lerobot_act_peer.py select --checkpoint DIR --root DATASET [--frames N]
        Loads a checkpoint directory (LeRobot's or one actgaze wrote) as `predict` does (both
        check model.safetensors strictly: every tensor of LeRobot's ACT under its name, with its
        shape, float32, nothing else; LeRobot itself only logs a missing one) and runs
        `policy.select_action` on the first N frames of the dataset, one at a time, through the
        pre- and postprocessor; checks that the actions are finite and that the first one is the
        first action of the chunk `predict_action_chunk` gives. Exits non-zero on any error.

    python bench/lerobot_act_peer.py loss --checkpoint DIR --root DATASET --out FILE [--seed S]
        One training step of LeRobot's ACT as `lerobot-train` takes it, made deterministic: the
        dataset opened with the policy's `delta_timestamps` (the action chunk and its
        `action_is_pad`), 8 frames (spread over the dataset, and episode ends so that some steps
        are padded) collated and run through the preprocessor, the policy in train mode with
        its dropout at p = 0 (`nn.Dropout.p` and `nn.MultiheadAttention.dropout`; LeRobot trains
        with 0.1), the VAE's noise `eps` drawn from a seeded generator and handed to
        `torch.randn_like`, `policy.forward` (L1 + kl_weight * KL), backward,
        `clip_grad_norm_(policy.parameters(), grad_clip_norm)` and one step of the optimizer
        `ACTConfig.get_optimizer_preset()` builds over `policy.get_optim_params()` (AdamW, the
        backbone's group at `optimizer_lr_backbone`). Writes to FILE (safetensors):
            batch.<camera>, batch.observation.state   the normalized inputs
            batch.action, batch.action_is_pad         the normalized target chunk, the pad mask
                                                      (float32, 1 = padded)
            batch.eps                                 the noise [B, latent_dim]
            mu, log_sigma_x2, chunk                   the VAE's posterior, the predicted chunk
            l1, kld, total, grad_norm                 [1] each; grad_norm before clipping
            grad.<param>, after.<param>               each parameter's gradient (before
                                                      clipping) and its value after the step

Each prints the LeRobot version it ran under, and one JSON line with what it found.
Offline: HF_HUB_OFFLINE is set, so nothing is fetched from the Hub.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

# The ACT trained as the reference: LeRobot's defaults except these (resnet18 backbone, latent 32,
# 4 VAE encoder layers, dropout 0.1, kl_weight 10, lr 1e-5 as LeRobot has them).
SMALL = {
    "dim_model": 64,
    "n_heads": 4,
    "dim_feedforward": 128,
    "n_encoder_layers": 2,
    "n_decoder_layers": 1,
    "chunk_size": 10,
    "n_action_steps": 10,
    "use_vae": "true",
}


def version() -> str:
    from importlib.metadata import version as v

    return v("lerobot")


def train(root: str, out: str, steps: int, batch_size: int, seed: int) -> dict:
    started = time.time()
    args = [
        sys.executable,
        "-m",
        "lerobot.scripts.lerobot_train",
        "--dataset.repo_id=actgaze/act-peer",
        f"--dataset.root={root}",
        "--policy.type=act",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null",
        *(f"--policy.{k}={v}" for k, v in SMALL.items()),
        f"--output_dir={out}",
        "--job_name=act_peer",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        "--num_workers=0",
        f"--save_freq={steps}",
        "--log_freq=5",
        f"--seed={seed}",
        "--wandb.enable=false",
    ]
    log = Path(out + ".log")
    with open(log, "w") as f:
        rc = subprocess.run(args, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        sys.stderr.write(log.read_text()[-4000:])
        raise SystemExit(f"lerobot_train failed ({rc}); log in {log}")
    ckpt = Path(out) / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    losses = [float(w.split(":")[1]) for line in log.read_text().splitlines() for w in line.split() if w.startswith("loss:")]
    files = sorted(p.name for p in ckpt.iterdir())
    for want in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        if want not in files:
            raise SystemExit(f"{ckpt} lacks {want}")
    return {
        "mode": "train",
        "lerobot": version(),
        "root": root,
        "checkpoint": str(ckpt),
        "files": files,
        "steps": steps,
        "batch_size": batch_size,
        "config": SMALL,
        "losses_logged": losses,
        "seconds": round(time.time() - started, 2),
    }


def load(checkpoint: str):
    """The policy and its processors, loaded as LeRobot loads them, and checked strictly.

    `from_pretrained` loads model.safetensors with strict=False and casts on the way: a missing
    tensor would keep its random initial value and only be logged, one of another dtype would be
    converted. So every tensor of the policy's state dict must be in the file under its name with
    its shape, as float32, nothing else may be there, and each must have arrived unchanged.
    """
    import torch
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors
    from safetensors import safe_open

    policy = ACTPolicy.from_pretrained(checkpoint)
    policy.eval()
    state = policy.state_dict()
    problems = []
    with safe_open(str(Path(checkpoint) / "model.safetensors"), "pt") as f:
        names = set(f.keys())
        problems += [f"missing {k}" for k in sorted(set(state) - names)]
        problems += [f"unexpected {k}" for k in sorted(names - set(state))]
        for k in sorted(names & set(state)):
            t = f.get_tensor(k)
            if t.dtype != torch.float32 or t.shape != state[k].shape:
                problems.append(f"{k}: {t.dtype} {list(t.shape)}, the policy's {state[k].dtype} {list(state[k].shape)}")
            elif not torch.equal(t, state[k].cpu()):
                problems.append(f"{k}: loaded otherwise than stored")
    if problems:
        raise SystemExit(f"{checkpoint}/model.safetensors does not match LeRobot's ACT ({len(problems)}): " + "; ".join(problems[:20]))
    # LeRobot's normalizer passes a feature through untouched where its stats lack it; here each
    # feature the (un)normalizer lists must have the stats its mode needs.
    need = {"MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90")}
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        path = Path(checkpoint) / name
        if not path.is_file():
            raise SystemExit(f"{checkpoint} lacks {name}")
        for step in json.loads(path.read_text())["steps"]:
            if step.get("registry_name") not in ("normalizer_processor", "unnormalizer_processor"):
                continue
            with safe_open(str(Path(checkpoint) / step["state_file"]), "pt") as f:
                have = set(f.keys())
            cfg = step["config"]
            for feature, spec in cfg["features"].items():
                mode = cfg["norm_map"].get(spec["type"], "IDENTITY")
                missing = [f"{feature}.{s}" for s in need.get(mode, ()) if f"{feature}.{s}" not in have]
                if missing:
                    raise SystemExit(f"{step['state_file']} lacks {', '.join(missing)} ({mode}): LeRobot would leave {feature} unnormalized")
    pre, post = make_pre_post_processors(policy.config, pretrained_path=checkpoint)
    return policy, pre, post


def frames_of(root: str, n: int, spread: bool):
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("actgaze/act-peer", root=root)
    idx = [int(i) for i in np.linspace(0, len(ds) - 1, n).round()] if spread else list(range(min(n, len(ds))))
    return ds, idx


def predict(checkpoint: str, root: str, out: str, n: int, keys: str | None) -> dict:
    import torch
    from safetensors import safe_open
    from safetensors.torch import save_file

    started = time.time()
    policy, pre, post = load(checkpoint)
    cfg = policy.config
    ds, idx = frames_of(root, n, spread=True)
    items = [ds[i] for i in idx]
    inputs = list(cfg.image_features) + (["observation.state"] if cfg.robot_state_feature else [])
    raw = {k: torch.stack([it[k] for it in items]).float().contiguous() for k in inputs}
    batch = pre(dict(raw))
    # What the model computes on the way, for finding where a reimplementation departs: each
    # camera's backbone feature map, the encoder's input tokens and positional embeddings, the
    # encoder's and the decoder's outputs (sequence first, as LeRobot has them).
    seen: dict[str, list] = {"backbone": [], "encoder": [], "decoder": []}
    hooks = [
        policy.model.backbone.register_forward_hook(lambda m, a, out: seen["backbone"].append(out["feature_map"])),
        policy.model.encoder.register_forward_hook(
            lambda m, a, kw, out: seen["encoder"].append((a[0], kw.get("pos_embed"), out)), with_kwargs=True
        ),
        policy.model.decoder.register_forward_hook(lambda m, a, out: seen["decoder"].append(out)),
    ]
    with torch.no_grad():
        chunk_n = policy.predict_action_chunk(batch)
        for h in hooks:
            h.remove()
        again = policy.predict_action_chunk(batch)
        # The first frame on its own: batch elements must not see each other.
        alone = policy.predict_action_chunk(pre({k: v[:1] for k, v in raw.items()}))
    chunk = post(chunk_n.clone())
    tensors = {k: v.clone() for k, v in raw.items()}
    for k in inputs:
        tensors[f"normalized.{k}"] = batch[k].float().clone()
    tensors["chunk.normalized"] = chunk_n.float().contiguous()
    tensors["chunk"] = chunk.float().contiguous()
    for cam, fmap in zip(cfg.image_features, seen["backbone"]):
        tensors[f"intermediate.backbone.{cam}"] = fmap.float().contiguous()
    tokens, pos, enc_out = seen["encoder"][0]
    tensors["intermediate.encoder_in_tokens"] = tokens.float().contiguous()
    tensors["intermediate.encoder_in_pos_embed"] = pos.float().contiguous()
    tensors["intermediate.encoder_out"] = enc_out.float().contiguous()
    tensors["intermediate.decoder_out"] = seen["decoder"][0].float().contiguous()
    for k in ("index", "episode_index", "frame_index"):
        tensors[f"frame.{k}"] = torch.tensor([int(it[k]) for it in items], dtype=torch.int64)
    tensors["action"] = torch.stack([it["action"] for it in items]).float().contiguous()
    save_file(tensors, out, metadata={"lerobot": version(), "image_features": ",".join(cfg.image_features)})
    if keys is not None:
        with safe_open(str(Path(checkpoint) / "model.safetensors"), "pt") as f, open(keys, "w") as k:
            for name in sorted(f.keys()):
                s = f.get_slice(name)
                k.write(f"{name} {list(s.get_shape())} {s.get_dtype()}\n")
    return {
        "mode": "predict",
        "lerobot": version(),
        "checkpoint": checkpoint,
        "out": out,
        "frames": idx,
        "image_features": list(cfg.image_features),
        "tensors": {k: [list(v.shape), str(v.dtype).replace("torch.", "")] for k, v in tensors.items()},
        "chunk_normalized_abs_mean": round(float(chunk_n.abs().mean()), 6),
        "chunk_first_frame": [round(float(x), 6) for x in chunk[0, 0]],
        "repeat_max_diff": float((again - chunk_n).abs().max()),
        "alone_vs_batch_max_diff": float((alone[0] - chunk_n[0]).abs().max()),
        "normalized_image_range": [
            round(min(float(batch[k].min()) for k in cfg.image_features), 4),
            round(max(float(batch[k].max()) for k in cfg.image_features), 4),
        ],
        "seconds": round(time.time() - started, 2),
    }


def perturb(checkpoint: str, out: str, seed: int) -> dict:
    """The checkpoint with every FrozenBatchNorm2d buffer of the backbone drawn at random.

    A backbone trained from scratch by lerobot-train keeps its batch norms at the identity
    (weight 1, bias 0, running mean 0, running variance 1: FrozenBatchNorm2d is never trained),
    so a reimplementation that got them wrong would still match; real checkpoints start from
    ImageNet weights, whose batch norms are far from it. Saved with LeRobot's own save_pretrained
    (policy and both processors), so it loads as any checkpoint does.
    """
    import torch
    from torchvision.ops.misc import FrozenBatchNorm2d

    started = time.time()
    policy, pre, post = load(checkpoint)
    g = torch.Generator().manual_seed(seed)
    changed = 0
    for name, m in policy.model.backbone.named_modules():
        if isinstance(m, FrozenBatchNorm2d):
            n = m.weight.shape[0]
            m.weight.copy_(torch.empty(n).uniform_(0.5, 1.5, generator=g))
            m.bias.copy_(torch.randn(n, generator=g) * 0.1)
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
            m.running_var.copy_(torch.empty(n).uniform_(0.5, 2.0, generator=g))
            changed += 1
    Path(out).mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return {
        "mode": "perturb",
        "lerobot": version(),
        "checkpoint": checkpoint,
        "out": out,
        "batch_norms_changed": changed,
        "files": sorted(p.name for p in Path(out).iterdir()),
        "seconds": round(time.time() - started, 2),
    }


def select(checkpoint: str, root: str, n: int) -> dict:
    import torch

    started = time.time()
    policy, pre, post = load(checkpoint)
    cfg = policy.config
    ds, idx = frames_of(root, n, spread=False)
    inputs = list(cfg.image_features) + (["observation.state"] if cfg.robot_state_feature else [])
    policy.reset()
    actions, first_chunk = [], None
    for j, i in enumerate(idx):
        item = ds[i]
        obs = pre({k: item[k] for k in inputs})
        if j == 0:
            first_chunk = post(policy.predict_action_chunk(obs))
        with torch.no_grad():
            a = post(policy.select_action(obs))
        if a.shape != (1, cfg.action_feature.shape[0]) or not torch.isfinite(a).all():
            raise SystemExit(f"select_action at frame {i}: shape {tuple(a.shape)}, finite {bool(torch.isfinite(a).all())}")
        actions.append(a[0])
    diff = float((actions[0] - first_chunk[0, 0]).abs().max())
    if diff > 1e-5:
        raise SystemExit(f"the first selected action differs from the chunk's first by {diff}")
    return {
        "mode": "select",
        "lerobot": version(),
        "checkpoint": checkpoint,
        "frames": len(actions),
        "n_action_steps": cfg.n_action_steps,
        "first_action": [round(float(x), 6) for x in actions[0]],
        "first_vs_chunk_max_diff": diff,
        "seconds": round(time.time() - started, 2),
    }


def loss(checkpoint: str, root: str, out: str, seed: int) -> dict:
    import numpy as np
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from safetensors.torch import save_file

    started = time.time()
    policy, pre, _ = load(checkpoint)
    cfg = policy.config
    meta = LeRobotDatasetMetadata("actgaze/act-peer", root=root)
    ds = LeRobotDataset("actgaze/act-peer", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    episodes = np.asarray(ds.hf_dataset["episode_index"])
    ends = [int(np.nonzero(episodes == e)[0].max()) for e in np.unique(episodes)]
    idx = [int(i) for i in np.linspace(0, len(ds) - 1, 5).round()[:-1]]
    idx += [ends[0] - 3, ends[1 % len(ends)], ends[-1] - 6, ends[-1]]
    batch = torch.utils.data.default_collate([ds[i] for i in idx])
    batch = pre(batch)
    if "action_is_pad" not in batch or not bool(batch["action_is_pad"].any()):
        raise SystemExit("the batch has no padded action step")
    policy.train()
    for m in policy.modules():
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
        elif isinstance(m, torch.nn.MultiheadAttention):
            m.dropout = 0.0
    eps = torch.randn(len(idx), cfg.latent_dim, generator=torch.Generator().manual_seed(seed))
    seen = {}
    hook = policy.model.register_forward_hook(lambda m, a, o: seen.update(chunk=o[0], mu=o[1][0], lv=o[1][1]))
    randn_like = torch.randn_like
    torch.randn_like = lambda x, *a, **k: eps.clone().to(x.dtype)
    try:
        total, info = policy.forward(batch)
    finally:
        torch.randn_like = randn_like
        hook.remove()
    l1 = (torch.nn.functional.l1_loss(batch["action"], seen["chunk"], reduction="none") * ~batch["action_is_pad"].unsqueeze(-1)).mean()
    lv, mu = seen["lv"], seen["mu"]
    kld = (-0.5 * (1 + lv - mu.pow(2) - lv.exp())).sum(-1).mean()
    optim_cfg = cfg.get_optimizer_preset()
    optimizer = optim_cfg.build(policy.get_optim_params())
    optimizer.zero_grad()
    total.backward()
    params = dict(policy.named_parameters())
    grads = {n: p.grad.detach().clone() for n, p in params.items() if p.grad is not None}
    grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), optim_cfg.grad_clip_norm, error_if_nonfinite=False)
    optimizer.step()
    tensors = {}
    for k in list(cfg.image_features) + (["observation.state"] if cfg.robot_state_feature else []):
        tensors[f"batch.{k}"] = batch[k]
    tensors["batch.action"] = batch["action"]
    tensors["batch.action_is_pad"] = batch["action_is_pad"].float()
    tensors["batch.eps"] = eps
    tensors["mu"], tensors["log_sigma_x2"], tensors["chunk"] = mu, lv, seen["chunk"]
    for name, v in (("l1", l1), ("kld", kld), ("total", total), ("grad_norm", grad_norm)):
        tensors[name] = v.reshape(1)
    for n, g in grads.items():
        tensors[f"grad.{n}"] = g
    for n, p in params.items():
        tensors[f"after.{n}"] = p
    tensors = {k: v.detach().float().contiguous().clone() for k, v in tensors.items()}
    save_file(tensors, out, metadata={"lerobot": version(), "image_features": ",".join(cfg.image_features)})
    return {
        "mode": "loss",
        "lerobot": version(),
        "checkpoint": checkpoint,
        "out": out,
        "frames": idx,
        "padded_steps": int(batch["action_is_pad"].sum()),
        "l1": float(l1.detach()),
        "kld": float(kld.detach()),
        "total": float(total.detach()),
        "loss_dict": info,
        "grad_norm": float(grad_norm),
        "params": len(params),
        "params_with_grad": len(grads),
        "optimizer": {k: v for k, v in vars(optim_cfg).items() if isinstance(v, (int, float, tuple))},
        "lr_backbone": cfg.optimizer_lr_backbone,
        "seconds": round(time.time() - started, 2),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--root", required=True, help="a LeRobot v3.0 dataset")
    t.add_argument("--out", required=True, help="LeRobot's output directory (must not exist)")
    t.add_argument("--steps", type=int, default=20)
    t.add_argument("--batch-size", type=int, default=8)
    t.add_argument("--seed", type=int, default=0)
    pr = sub.add_parser("predict")
    pr.add_argument("--checkpoint", required=True, help="a pretrained_model directory")
    pr.add_argument("--root", required=True)
    pr.add_argument("--out", required=True, help="the safetensors file to write")
    pr.add_argument("--frames", type=int, default=8)
    pr.add_argument("--keys", help="write model.safetensors' tensor names, shapes and dtypes here")
    s = sub.add_parser("select")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--root", required=True)
    s.add_argument("--frames", type=int, default=12)
    pt = sub.add_parser("perturb")
    pt.add_argument("--checkpoint", required=True)
    pt.add_argument("--out", required=True, help="the pretrained_model directory to write")
    pt.add_argument("--seed", type=int, default=0)
    lo = sub.add_parser("loss")
    lo.add_argument("--checkpoint", required=True)
    lo.add_argument("--root", required=True)
    lo.add_argument("--out", required=True, help="the safetensors file to write")
    lo.add_argument("--seed", type=int, default=0, help="of the VAE's noise eps")
    a = p.parse_args()
    print(f"lerobot {version()} (python {sys.version.split()[0]})", file=sys.stderr)
    # LeRobot prints as it loads ("Loading weights from local directory"): stdout is the JSON line's.
    with contextlib.redirect_stdout(sys.stderr):
        out = run(a)
    print(json.dumps(out))


def run(a: argparse.Namespace) -> dict:
    if a.cmd == "train":
        out = train(a.root, a.out, a.steps, a.batch_size, a.seed)
    elif a.cmd == "predict":
        out = predict(a.checkpoint, a.root, a.out, a.frames, a.keys)
    elif a.cmd == "loss":
        out = loss(a.checkpoint, a.root, a.out, a.seed)
    elif a.cmd == "perturb":
        out = perturb(a.checkpoint, a.out, a.seed)
    else:
        out = select(a.checkpoint, a.root, a.frames)
    return out


if __name__ == "__main__":
    main()
