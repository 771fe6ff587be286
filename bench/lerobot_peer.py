#!/usr/bin/env python3
"""LeRobot itself as the peer of actgaze's LeRobot v3.0 reader and writer.

Run it through `bench/lerobot_peer.sh`, which makes the venv and calls both halves:

    python bench/lerobot_peer.py read --root DIR [--against DIR2]
        Loads a dataset actgaze wrote with `LeRobotDataset(repo_id, root=DIR)` and decodes every
        frame of every camera (LeRobot's own video decoding, across every data and video file
        of a split dataset), checking shapes, ranges and that the state and action rows equal
        the parquet file's; reports the tasks and files it found. With `--against`, another
        export of the same seeds (DIR split, DIR2 not), every frame of an episode both hold
        must have the same state and action and nearly the same pixels in both.
    python bench/lerobot_peer.py write --root DIR [--episodes N] [--frames T] [--split]
        Writes a dataset with LeRobot's own writer (`LeRobotDataset.create`, `add_frame`,
        `save_episode`, `finalize`): three cameras of 96x72 pixels named like a real robot's
        (`observation.images.cam_high`, `cam_left_wrist`, `cam_right_wrist`), a 5-dimensional
        state and action, and two tasks taking turns by episode (`add_frame` with each
        episode's `task`); a coloured square moves towards a target, the green one or the blue
        one as the episode's instruction says, so that the actions are predictable from the
        frames and the instruction. With `--split`, LeRobot's own file size limits made tiny
        (`meta.update_chunk_settings`) split it over several files of each kind and chunks.

Both print the LeRobot version they ran under, and one JSON line with what they found.
Offline: HF_HUB_OFFLINE is set, so nothing is fetched from the Hub.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

CAMERAS = ["observation.images.cam_high", "observation.images.cam_left_wrist", "observation.images.cam_right_wrist"]
# The instruction of episode i is TASKS[i % 2]; each names the target it pushes towards.
TASKS = ["push the red square onto the green target", "push the red square onto the blue target"]
TARGET_COLOURS = [(30, 200, 60), (40, 60, 220)]


def version() -> str:
    from importlib.metadata import version as v

    return v("lerobot")


def read(root: str, against: str | None) -> dict:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    started = time.time()
    ds = LeRobotDataset("actgaze/benchmark", root=root)
    keys = ds.meta.video_keys
    # `against`: another export of the same seeds (one file of each kind where `root` is split),
    # its frames indexed by (episode, frame) to compare with this one's.
    other, other_rows = None, {}
    if against is not None:
        other = LeRobotDataset("actgaze/benchmark", root=against)
        table = other.hf_dataset.with_format(None)
        for j in range(len(other)):
            other_rows[(int(table[j]["episode_index"]), int(table[j]["frame_index"]))] = j
    compared, errors = 0, []
    frames = 0
    lo, hi = 1.0, 0.0
    tasks_seen = set()
    for i in range(len(ds)):
        item = ds[i]
        tasks_seen.add(item["task"])
        j = other_rows.get((int(item["episode_index"]), int(item["frame_index"])))
        if j is not None:
            twin = other[j]
            for k in ("observation.state", "action"):
                if not torch.equal(item[k], twin[k]):
                    raise SystemExit(f"{k} of episode {int(item['episode_index'])} frame {int(item['frame_index'])} differs from {against}")
            errors.append(max(float((item[k] - twin[k]).abs().mean()) for k in keys))
            compared += 1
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
    if other is not None:
        if compared == 0:
            raise SystemExit(f"no frame of {root} is in {against}")
        # In 0..255: the split and the unsplit export measured 0.01 mean, 0.55 at most
        # (2026-12-17, LeRobot 0.4.4); a frame against its episode's next one differs by 2.2 at
        # least (6.9 on average), and against another episode's by 6.8 at least.
        if np.mean(errors) > 0.5 / 255 or np.max(errors) > 1.5 / 255:
            raise SystemExit(f"frames differ from {against}: mean {np.mean(errors) * 255:.2f}, max {np.max(errors) * 255:.2f} (0..255)")
    # The rows LeRobot returns equal the parquet rows (the first and the last: in a split
    # dataset, of the first and the last data file).
    table = ds.hf_dataset.with_format(None)
    for i in (0, len(ds) - 1):
        for k in ("observation.state", "action"):
            row = np.asarray(table[i][k], dtype=np.float32)
            if not np.array_equal(row, ds[i][k].numpy()):
                raise SystemExit(f"{k} of row {i} differs from the parquet row")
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
        "tasks": sorted(ds.meta.tasks.index.tolist()),
        "tasks_of_frames": sorted(tasks_seen),
        "data_files": sorted(str(p.relative_to(root)) for p in Path(root).glob("data/*/*.parquet")),
        "video_files": sorted(str(p.relative_to(root)) for p in Path(root).glob("videos/*/*/*.mp4")),
        "extra_columns": sorted(k for k in ds.features if k.startswith("actgaze.")),
        **(
            {
                "against": against,
                "frames_compared": compared,
                # Per frame, the largest over cameras of the mean absolute pixel difference
                # (in 0..1): two AV1 streams of the same frames, not bit-identical.
                "pixel_error_mean": round(float(np.mean(errors)), 5),
                "pixel_error_max": round(float(np.max(errors)), 5),
            }
            if other is not None
            else {}
        ),
        "seconds": round(time.time() - started, 2),
    }


def write(root: str, episodes: int, frames: int, split: bool, images: bool = False) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    started = time.time()
    h, w = 72, 96
    features = {
        "observation.state": {"dtype": "float32", "shape": (5,), "names": ["x", "y", "z", "yaw", "gripper"]},
        "action": {"dtype": "float32", "shape": (5,), "names": ["x", "y", "z", "yaw", "gripper"]},
    }
    # `images`: LeRobot's use_videos=False, camera features of dtype `image` (PNG bytes in the
    # data files' {bytes, path} column), as many datasets on the Hub hold them.
    kind = "image" if images else "video"
    for k in CAMERAS:
        features[k] = {"dtype": kind, "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create("peer/lerobot-written", fps=10, root=root, features=features, robot_type="peer", use_videos=not images)
    if split:
        # LeRobot starts a new file when one would grow past its size in MB (100 MB of data and
        # 200 MB of video by default) and a new chunk after `chunks_size` files; an episode here
        # is about 3 KB of data, 5 KB of video per camera and 8 KB of episodes metadata, so
        # these limits split 8 episodes over several files of each kind and several chunks.
        ds.meta.update_chunk_settings(chunks_size=2, data_files_size_in_mb=0.008, video_files_size_in_mb=0.012)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        task = TASKS[e % len(TASKS)]
        pos = rng.uniform(0.15, 0.85, size=2)
        goals = rng.uniform(0.15, 0.85, size=(len(TASKS), 2))
        goal = goals[e % len(TASKS)]
        for t in range(frames):
            step = (goal - pos) * 0.15
            state = np.array([pos[0], pos[1], 0.1, 0.0, 1.0], dtype=np.float32)
            action = np.array([pos[0] + step[0], pos[1] + step[1], 0.1, 0.0, 1.0 if t < frames - 5 else 0.0], dtype=np.float32)
            frame = {"observation.state": state, "action": action, "task": task}
            for c, k in enumerate(CAMERAS):
                img = np.full((h, w, 3), 40 + 30 * c, dtype=np.uint8)
                # Both targets in every frame; the instruction says which one to push onto.
                for g, colour in zip(goals, TARGET_COLOURS):
                    gy, gx = int(g[1] * (h - 8)), int(g[0] * (w - 8))
                    img[gy : gy + 8, gx : gx + 8] = colour
                py, px = int(pos[1] * (h - 8)), int(pos[0] * (w - 8))
                img[py : py + 8, px : px + 8] = (220, 40, 40)
                frame[k] = img
            ds.add_frame(frame)
            pos = pos + step
        ds.save_episode()
    ds.finalize()
    # What LeRobot itself made of it, read back through its own loader.
    back = LeRobotDataset("peer/lerobot-written", root=root)
    return {
        "mode": "write",
        "lerobot": version(),
        "root": root,
        "episodes": back.meta.total_episodes,
        "frames": back.meta.total_frames,
        "cameras": CAMERAS,
        "camera_dtype": kind,
        "camera_dtypes": sorted({back.meta.features[k]["dtype"] for k in CAMERAS}),
        "camera_shape": [h, w, 3],
        "tasks": sorted(back.meta.tasks.index.tolist()),
        "data_files": sorted(str(p.relative_to(root)) for p in Path(root).glob("data/*/*.parquet")),
        "video_files": sorted(str(p.relative_to(root)) for p in Path(root).glob("videos/*/*/*.mp4")),
        "episodes_files": sorted(str(p.relative_to(root)) for p in Path(root).glob("meta/episodes/*/*.parquet")),
        "seconds": round(time.time() - started, 2),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("read")
    r.add_argument("--root", required=True)
    r.add_argument("--against", help="another export of the same episodes, to compare frames with")
    wr = sub.add_parser("write")
    wr.add_argument("--root", required=True)
    wr.add_argument("--episodes", type=int, default=8)
    wr.add_argument("--frames", type=int, default=40)
    wr.add_argument("--split", action="store_true", help="split into several files and chunks (LeRobot's size limits made tiny)")
    wr.add_argument("--images", action="store_true", help="cameras as image features (use_videos=False): PNG bytes inside the data files")
    a = p.parse_args()
    print(f"lerobot {version()} (python {sys.version.split()[0]})", file=sys.stderr)
    out = read(a.root, a.against) if a.cmd == "read" else write(a.root, a.episodes, a.frames, a.split, a.images)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
