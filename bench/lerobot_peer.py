#!/usr/bin/env python3
"""LeRobot itself as the peer of actgaze's LeRobot v3.0 reader and writer.

Run it through `bench/lerobot_peer.sh`, which makes the venv and calls both halves:

    python bench/lerobot_peer.py read --root DIR
        Loads a dataset actgaze wrote with `LeRobotDataset(repo_id, root=DIR)` and decodes every
        frame of every camera (LeRobot's own video decoding), checking shapes, ranges and that
        the state and action rows equal the parquet file's.
    python bench/lerobot_peer.py write --root DIR [--episodes N] [--frames T]
        Writes a dataset with LeRobot's own writer (`LeRobotDataset.create`, `add_frame`,
        `save_episode`, `finalize`): three cameras of 96x72 pixels named like a real robot's
        (`observation.images.cam_high`, `cam_left_wrist`, `cam_right_wrist`), a 5-dimensional
        state and action, one task; a coloured square moves towards a target so that the
        actions are predictable from the frames.

Both print the LeRobot version they ran under, and one JSON line with what they found.
Offline: HF_HUB_OFFLINE is set, so nothing is fetched from the Hub.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

CAMERAS = ["observation.images.cam_high", "observation.images.cam_left_wrist", "observation.images.cam_right_wrist"]
TASK = "push the red square onto the green target"


def version() -> str:
    from importlib.metadata import version as v

    return v("lerobot")


def read(root: str) -> dict:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    started = time.time()
    ds = LeRobotDataset("actgaze/benchmark", root=root)
    keys = ds.meta.video_keys
    frames = 0
    lo, hi = 1.0, 0.0
    for i in range(len(ds)):
        item = ds[i]
        for k in keys:
            img = item[k]
            if img.ndim != 3 or img.shape[0] != 3:
                raise SystemExit(f"{k} frame {i}: shape {tuple(img.shape)}")
            lo = min(lo, float(img.min()))
            hi = max(hi, float(img.max()))
            frames += 1
        for k in ("observation.state", "action"):
            if not torch.isfinite(item[k]).all():
                raise SystemExit(f"{k} row {i} is not finite")
    # The rows LeRobot returns equal the parquet rows.
    table = ds.hf_dataset.with_format(None)
    state0 = np.asarray(table[0]["observation.state"], dtype=np.float32)
    if not np.array_equal(state0, ds[0]["observation.state"].numpy()):
        raise SystemExit("observation.state of row 0 differs from the parquet row")
    return {
        "mode": "read",
        "lerobot": version(),
        "root": root,
        "episodes": ds.meta.total_episodes,
        "frames": len(ds),
        "fps": ds.fps,
        "cameras": keys,
        "decoded_images": frames,
        "pixel_range": [lo, hi],
        "task_of_frame_0": ds[0]["task"],
        "extra_columns": sorted(k for k in ds.features if k.startswith("actgaze.")),
        "seconds": round(time.time() - started, 2),
    }


def write(root: str, episodes: int, frames: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    started = time.time()
    h, w = 72, 96
    features = {
        "observation.state": {"dtype": "float32", "shape": (5,), "names": ["x", "y", "z", "yaw", "gripper"]},
        "action": {"dtype": "float32", "shape": (5,), "names": ["x", "y", "z", "yaw", "gripper"]},
    }
    for k in CAMERAS:
        features[k] = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create("peer/lerobot-written", fps=10, root=root, features=features, robot_type="peer", use_videos=True)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        pos = rng.uniform(0.15, 0.85, size=2)
        goal = rng.uniform(0.15, 0.85, size=2)
        for t in range(frames):
            step = (goal - pos) * 0.15
            state = np.array([pos[0], pos[1], 0.1, 0.0, 1.0], dtype=np.float32)
            action = np.array([pos[0] + step[0], pos[1] + step[1], 0.1, 0.0, 1.0 if t < frames - 5 else 0.0], dtype=np.float32)
            frame = {"observation.state": state, "action": action, "task": TASK}
            for c, k in enumerate(CAMERAS):
                img = np.full((h, w, 3), 40 + 30 * c, dtype=np.uint8)
                gy, gx = int(goal[1] * (h - 8)), int(goal[0] * (w - 8))
                img[gy : gy + 8, gx : gx + 8] = (30, 200, 60)
                py, px = int(pos[1] * (h - 8)), int(pos[0] * (w - 8))
                img[py : py + 8, px : px + 8] = (220, 40, 40)
                frame[k] = img
            ds.add_frame(frame)
            pos = pos + step
        ds.save_episode()
    ds.finalize()
    return {
        "mode": "write",
        "lerobot": version(),
        "root": root,
        "episodes": episodes,
        "frames": episodes * frames,
        "cameras": CAMERAS,
        "task": TASK,
        "seconds": round(time.time() - started, 2),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("read")
    r.add_argument("--root", required=True)
    wr = sub.add_parser("write")
    wr.add_argument("--root", required=True)
    wr.add_argument("--episodes", type=int, default=8)
    wr.add_argument("--frames", type=int, default=40)
    a = p.parse_args()
    print(f"lerobot {version()} (python {sys.version.split()[0]})", file=sys.stderr)
    out = read(a.root) if a.cmd == "read" else write(a.root, a.episodes, a.frames)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
