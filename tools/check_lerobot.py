"""Independent check of a LeRobot v3.0 dataset folder, with pyarrow and pandas only (run it with
the python of tools/pyarrow_venv.sh): every mandatory file, key and column present, and the
numbers consistent with each other (frame counts, index ranges, timestamps against fps, video
spans, per-feature statistics recomputed from the data).

Usage: python check_lerobot.py LRDIR
Prints one JSON object (what it found) on stdout; exits 1 naming every problem on stderr.
"""

import hashlib
import json
import struct
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

INFO_KEYS = [
    "codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks",
    "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path",
    "robot_type", "splits",
]
MANDATORY_COLUMNS = {
    "timestamp": pa.float32(),
    "frame_index": pa.int64(),
    "episode_index": pa.int64(),
    "index": pa.int64(),
    "task_index": pa.int64(),
}
EPISODE_COLUMNS = [
    "episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
    "dataset_from_index", "dataset_to_index",
]
STAT_KEYS = ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]

problems = []


def problem(message):
    problems.append(message)


def png_info(data):
    """(width, height, bit depth, colour type) from a PNG's IHDR, or None."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    return width, height, depth, colour


def main(root):
    root = Path(root)
    info = json.loads((root / "meta/info.json").read_text())
    for key in INFO_KEYS:
        if key not in info:
            problem(f"meta/info.json: no {key}")
    if info.get("codebase_version") != "v3.0":
        problem(f"codebase_version {info.get('codebase_version')!r}")
    fps = info["fps"]
    features = info["features"]

    # Data files: every row, in file order.
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not data_files:
        problem("no data/chunk-*/file-*.parquet")
    tables = []
    row_groups = []
    for path in data_files:
        parquet = pq.ParquetFile(path)
        row_groups += [parquet.metadata.row_group(i).num_rows for i in range(parquet.num_row_groups)]
        tables.append(parquet.read())
    data = pa.concat_tables(tables)
    schema = data.schema
    for name, dtype in MANDATORY_COLUMNS.items():
        if name not in schema.names:
            problem(f"data: no column {name}")
        elif schema.field(name).type != dtype:
            problem(f"data: {name} is {schema.field(name).type}, expected {dtype}")
    for name, ft in features.items():
        if ft["dtype"] == "language":
            continue  # checked with the episodes below
        if ft["dtype"] == "video":
            if name in schema.names:
                problem(f"data: video feature {name} has a column")
            continue
        if name not in schema.names:
            problem(f"data: feature {name} has no column")
            continue
        t = schema.field(name).type
        if ft["dtype"] == "image":
            if not pa.types.is_struct(t) or t.get_field_index("bytes") < 0:
                problem(f"data: image feature {name} is {t}, expected struct<bytes, path>")
        elif ft["shape"] != [1] and len(ft["shape"]) == 1:
            if not pa.types.is_fixed_size_list(t) or t.list_size != ft["shape"][0]:
                problem(f"data: {name} is {t}, expected fixed_size_list[{ft['shape'][0]}]")
            elif str(t.value_type) != ft["dtype"].replace("float32", "float"):
                problem(f"data: {name} values are {t.value_type}, expected {ft['dtype']}")
    frames = data.num_rows
    if frames != info["total_frames"]:
        problem(f"{frames} data rows, info.total_frames {info['total_frames']}")
    index = data.column("index").to_numpy()
    if not np.array_equal(index, np.arange(frames)):
        problem("data: index is not 0..total_frames-1 in order")

    # Episodes.
    episode_files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
    episodes_table = pa.concat_tables([pq.read_table(p) for p in episode_files])
    episodes = episodes_table.to_pandas()
    for column in EPISODE_COLUMNS:
        if column not in episodes.columns:
            problem(f"meta/episodes: no column {column}")
    if len(episodes) != info["total_episodes"]:
        problem(f"{len(episodes)} episode rows, info.total_episodes {info['total_episodes']}")
    if row_groups != list(episodes["length"]):
        problem(f"data row groups {row_groups} are not one per episode {list(episodes['length'])}")
    episode_index = data.column("episode_index").to_numpy()
    frame_index = data.column("frame_index").to_numpy()
    timestamp = data.column("timestamp").to_numpy()
    video_keys = [k for k, ft in features.items() if ft["dtype"] == "video"]
    for _, ep in episodes.iterrows():
        e, start, end = int(ep["episode_index"]), int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
        if end - start != ep["length"]:
            problem(f"episode {e}: from/to {start}/{end} against length {ep['length']}")
        rows = slice(start, end)
        if not (episode_index[rows] == e).all():
            problem(f"episode {e}: rows {start}..{end} hold other episodes")
        if not np.array_equal(frame_index[rows], np.arange(end - start)):
            problem(f"episode {e}: frame_index is not 0..length-1")
        if np.abs(timestamp[rows] - frame_index[rows] / fps).max() > 1e-4:
            problem(f"episode {e}: timestamps are not frame_index / fps")
        data_path = root / info["data_path"].format(
            chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"])
        )
        if not data_path.exists():
            problem(f"episode {e}: {data_path} missing")
        for key in video_keys:
            video = root / info["video_path"].format(
                video_key=key,
                chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                file_index=int(ep[f"videos/{key}/file_index"]),
            )
            if not video.exists():
                problem(f"episode {e}: {video} missing")
            span = ep[f"videos/{key}/to_timestamp"] - ep[f"videos/{key}/from_timestamp"]
            if abs(span - ep["length"] / fps) > 1e-6:
                problem(f"episode {e}: {key} spans {span} s for {ep['length']} frames")
        if list(ep["tasks"]) == []:
            problem(f"episode {e}: no tasks")

    # Language annotations: every frame of an episode carries the episode's persistent rows
    # (subtasks from their start time on); events belong to single frames.
    language_subtasks = None
    if "language_persistent" in features:
        row_type = pa.struct([
            pa.field("role", pa.string(), nullable=False),
            pa.field("content", pa.string()),
            pa.field("style", pa.string()),
            pa.field("timestamp", pa.float32(), nullable=False),
            pa.field("camera", pa.string()),
            pa.field("tool_calls", pa.list_(pa.string())),
        ])
        t = schema.field("language_persistent").type if "language_persistent" in schema.names else None
        if t is None or not pa.types.is_list(t) or t.value_type != row_type:
            problem(f"data: language_persistent is {t}, expected list<{row_type}>")
        if "language_events" not in schema.names:
            problem("data: language_events feature has no column")
        language_subtasks = []
        persistent = data.column("language_persistent").to_pylist()
        events = data.column("language_events").to_pylist() if "language_events" in schema.names else []
        for _, ep in episodes.iterrows():
            start, end = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
            rows = persistent[start]
            if any(persistent[k] != rows for k in range(start, end)):
                problem(f"episode {ep['episode_index']}: language_persistent differs between frames")
            for r in rows:
                if r["style"] != "subtask" or r["role"] != "assistant" or r["camera"] is not None:
                    problem(f"episode {ep['episode_index']}: language row {r}")
            language_subtasks.append([[r["content"], r["timestamp"]] for r in rows])
        if any(events[k] for k in range(len(events))):
            problem("data: language_events rows where none were expected")

    # Tasks: pandas must give the task strings as the index.
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    if tasks.index.name != "task" or "task_index" not in tasks.columns:
        problem(f"meta/tasks.parquet: index {tasks.index.name!r}, columns {list(tasks.columns)}")
    if len(tasks) != info["total_tasks"]:
        problem(f"{len(tasks)} tasks, info.total_tasks {info['total_tasks']}")
    used = set(data.column("task_index").to_numpy().tolist())
    if not used <= set(tasks["task_index"].tolist()):
        problem(f"data task_index {sorted(used)} not all in tasks.parquet")

    # Statistics, recomputed from the data columns.
    stats = json.loads((root / "meta/stats.json").read_text())
    for name, ft in features.items():
        if ft["dtype"] == "language":
            continue  # text: no statistics
        if name not in stats:
            problem(f"meta/stats.json: no {name}")
            continue
        for key in STAT_KEYS:
            if key not in stats[name]:
                problem(f"meta/stats.json: {name} has no {key}")
        if ft["dtype"] in ("video", "image"):
            depth = ft.get("info", {}).get("is_depth_map", False)
            channels = ft["shape"][2]
            for key in ["min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99"]:
                a = np.asarray(stats[name][key], dtype=np.float64)
                if a.shape != (channels, 1, 1):
                    problem(f"meta/stats.json: {name}.{key} has shape {a.shape}")
                elif (a < 0).any() or (not depth and (a > 1).any()):
                    # Colour in [0, 1]; depth in its depth_unit.
                    problem(f"meta/stats.json: {name}.{key} out of range: {a.ravel().tolist()}")
            continue
        if ft["dtype"] not in ("float32", "float64", "int64", "int32"):
            continue
        column = data.column(name).to_pylist()
        values = np.asarray(column, dtype=np.float64).reshape(frames, -1)
        expected = {
            "min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0),
            "q01": np.quantile(values, 0.01, axis=0), "q10": np.quantile(values, 0.10, axis=0),
            "q50": np.quantile(values, 0.50, axis=0), "q90": np.quantile(values, 0.90, axis=0),
            "q99": np.quantile(values, 0.99, axis=0),
        }
        for key, want in expected.items():
            got = np.asarray(stats[name].get(key), dtype=np.float64).reshape(-1)
            if got.shape != want.shape or not np.allclose(got, want, rtol=1e-4, atol=1e-5):
                problem(f"meta/stats.json: {name}.{key} {got.tolist()} against {want.tolist()}")
        if np.asarray(stats[name]["count"]).reshape(-1)[0] != frames:
            problem(f"meta/stats.json: {name}.count {stats[name]['count']} against {frames}")

    # Per-episode statistics (`stats/<feature>/<statistic>` episode columns), recomputed from
    # each episode's rows.
    for ep in episodes_table.to_pylist():
        e, start, end = int(ep["episode_index"]), int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
        for name, ft in features.items():
            if ft["dtype"] == "language":
                continue
            missing = [k for k in STAT_KEYS if f"stats/{name}/{k}" not in episodes.columns]
            if missing:
                problem(f"meta/episodes: no stats/{name}/{missing}")
                continue
            count = np.asarray(ep[f"stats/{name}/count"]).reshape(-1)[0]
            if count != end - start:
                problem(f"episode {e}: stats/{name}/count {count} for {end - start} frames")
            if ft["dtype"] in ("video", "image"):
                a = np.asarray(ep[f"stats/{name}/mean"], dtype=np.float64)
                if a.shape != (ft["shape"][2], 1, 1):
                    problem(f"episode {e}: stats/{name}/mean has shape {a.shape}")
                continue
            if ft["dtype"] not in ("float32", "float64", "int64", "int32"):
                continue
            values = np.asarray(data.column(name).slice(start, end - start).to_pylist(), dtype=np.float64)
            values = values.reshape(end - start, -1)
            for key, want in [("min", values.min(0)), ("max", values.max(0)), ("mean", values.mean(0)),
                              ("std", values.std(0)), ("q50", np.quantile(values, 0.5, axis=0))]:
                got = np.asarray(ep[f"stats/{name}/{key}"], dtype=np.float64).reshape(-1)
                if got.shape != want.shape or not np.allclose(got, want, rtol=1e-4, atol=1e-5):
                    problem(f"episode {e}: stats/{name}/{key} {got.tolist()} against {want.tolist()}")

    # Depth images: lossless 16-bit PNGs of the feature's size.
    depth_png = {}
    depth_sha256 = {}
    for name, ft in features.items():
        if ft["dtype"] == "image" and ft.get("info", {}).get("is_depth_map"):
            first = data.column(name)[0].as_py()
            found = png_info(first["bytes"])
            h, w = ft["shape"][0], ft["shape"][1]
            if found != (w, h, 16, 0):
                problem(f"{name}: first image is {found}, expected a {w}x{h} 16-bit grayscale PNG")
            depth_png[name] = found
            depth_sha256[name] = hashlib.sha256(first["bytes"]).hexdigest()

    summary = {
        "episodes": len(episodes),
        "frames": frames,
        "fps": fps,
        "tasks": list(tasks.index),
        "features": sorted(features),
        "video_keys": video_keys,
        "depth_png": {k: list(v) if v else None for k, v in depth_png.items()},
        "columns": schema.names,
        "episode_columns": list(episodes.columns),
        "row_groups": row_groups,
        # Content, for the caller to compare with the source episodes.
        "phase_index": data.column("phase_index").to_pylist(),
        "state_first_rows": data.column("observation.state").slice(0, 3).to_pylist(),
        "first_depth_png_sha256": depth_sha256,
        "subtasks": [
            {
                "names": list(ep["subtask_names"]),
                "starts": [int(x) for x in ep["subtask_start_frames"]],
                "ends": [int(x) for x in ep["subtask_end_frames"]],
            }
            for _, ep in episodes.iterrows()
        ] if "subtask_names" in episodes.columns else None,
        "language_subtasks": language_subtasks,
        "episode_provenance": [
            {
                "episode": ep.get("alignsim/episode"),
                "embodiment": ep.get("alignsim/embodiment"),
                "seed": int(ep["alignsim/seed"]) if "alignsim/seed" in ep else None,
                "success": bool(ep["alignsim/success"]) if "alignsim/success" in ep else None,
            }
            for _, ep in episodes.iterrows()
        ],
        "video_from_timestamps": {
            key: [float(x) for x in episodes[f"videos/{key}/from_timestamp"]] for key in video_keys
        },
    }
    print(json.dumps(summary))
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
