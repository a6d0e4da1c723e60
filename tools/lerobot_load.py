"""Loads an `alignsim export lerobot` folder with the real `LeRobotDataset` class, offline, and
checks what a training loop would see: every episode's first, middle and last frame, each
camera's decoded video frame (3, H, W) in [0, 1], the 16-bit depth image, the state, the action,
the phase label and the task string; with `export --language`, that lerobot's own resolver finds
every frame's phase as its active subtask. Run with the python of tools/lerobot_venv.sh.

Usage: python lerobot_load.py LRDIR [VIDEO_BACKEND]
VIDEO_BACKEND defaults to pyav (its wheels bundle FFmpeg; torchcodec needs the system's FFmpeg
libraries). Prints one JSON object on stdout; exits 1 naming every problem on stderr.
"""

import json
import os
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def check_language(dataset, features, problems):
    """With `export --language`: every frame's active subtask, as lerobot's own resolver
    (`language_render.active_at`, lerobot 0.6 and later) reads it from `language_persistent`,
    names the frame's `phase_index`. Reads the frame table only (no video decoding)."""
    if "language_persistent" not in features:
        return None
    if features["language_persistent"]["dtype"] != "language":
        problems.append(f"language_persistent dtype {features['language_persistent']['dtype']!r}")
    try:
        from lerobot.datasets.language_render import active_at
    except ImportError:
        problems.append("this lerobot has no language_render.active_at (lerobot 0.6 or later)")
        return None
    names = features["phase_index"]["names"]
    table = dataset.hf_dataset
    columns = ["timestamp", "phase_index", "language_persistent", "language_events"]
    frames = agreeing = events = 0
    for row in table.select_columns(columns):
        frames += 1
        active = active_at(float(row["timestamp"]), persistent=row["language_persistent"], style="subtask")
        want = names[int(row["phase_index"])]
        if active is not None and active["content"] == want:
            agreeing += 1
        elif len(problems) < 20:
            got = None if active is None else active["content"]
            problems.append(f"frame at {float(row['timestamp']):.3f} s: subtask {got!r}, phase {want!r}")
        events += len(row["language_events"] or [])
    return {"frames": frames, "subtask_agrees_with_phase_index": agreeing, "event_rows": events}


def main(root, video_backend):
    problems = []
    started = time.time()
    dataset = LeRobotDataset("alignsim/export", root=root, video_backend=video_backend)
    opened_s = time.time() - started
    meta = dataset.meta
    features = meta.features
    video_keys = meta.video_keys
    depth_keys = [k for k, ft in features.items() if ft["dtype"] == "image"]
    if len(dataset) != meta.total_frames:
        problems.append(f"len {len(dataset)} against total_frames {meta.total_frames}")
    items = 0
    depth_seen = {}
    started = time.time()
    for e in range(meta.total_episodes):
        episode = meta.episodes[e]
        start, end = episode["dataset_from_index"], episode["dataset_to_index"]
        for index in sorted({start, (start + end) // 2, end - 1}):
            item = dataset[index]
            items += 1
            if int(item["episode_index"]) != e or int(item["index"]) != index:
                problems.append(f"item {index}: episode {item['episode_index']} index {item['index']}")
            if item["task"] != meta.tasks.index[0]:
                problems.append(f"item {index}: task {item['task']!r}")
            if tuple(item["observation.state"].shape) != (8,) or tuple(item["action"].shape) != (8,):
                problems.append(f"item {index}: state {tuple(item['observation.state'].shape)}")
            for key in video_keys:
                h, w, c = features[key]["shape"]
                frame = item[key]
                if tuple(frame.shape) != (c, h, w):
                    problems.append(f"item {index}: {key} is {tuple(frame.shape)}")
                elif not (0.0 <= float(frame.min()) and float(frame.max()) <= 1.0):
                    problems.append(f"item {index}: {key} outside [0, 1]")
            for key in depth_keys:
                h, w, _ = features[key]["shape"]
                depth = item[key]
                if depth.shape[-2:] != (h, w):
                    problems.append(f"item {index}: {key} is {tuple(depth.shape)}")
                depth_seen[key] = {"dtype": str(depth.dtype), "max": float(depth.max())}
    language = check_language(dataset, features, problems)
    summary = {
        "lerobot_version": getattr(lerobot, "__version__", "unknown"),
        "video_backend": video_backend,
        "episodes": meta.total_episodes,
        "frames": len(dataset),
        "fps": meta.fps,
        "video_keys": video_keys,
        "depth_keys": depth_keys,
        "items_checked": items,
        "open_s": round(opened_s, 2),
        "items_per_s": round(items / (time.time() - started), 2),
        "phase_names": features["phase_index"]["names"],
        "depth_items": depth_seen,
        "language": language,
    }
    print(json.dumps(summary))
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else "pyav"))
