"""Reads a LeRobot v3.0 dataset that `dlo-servo collect` wrote with pyarrow, pandas and Pillow
(and PyAV for video storage) alone (no LeRobot, no network), as LeRobot's own reader does, and
checks what a trainer relies on.

Video features are decoded as LeRobot's pyav backend does: every frame of the episode's file,
each dataset frame matched to the video frame presented at `from_timestamp + timestamp`, which
must lie within LeRobot's tolerance of 1e-4 s.

Used by `datasets/tests/lerobot_python.rs`; run by hand: `python lerobot_dataset_check.py DIR
[EXPECTED.json]`. EXPECTED (written by the test) names frames whose pixels (exact, or within a
stated tolerance for video) and state are known. Prints one JSON line of what it read; exits
non-zero on the first broken expectation.
"""

import glob
import io
import json
import os
import sys

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

root = sys.argv[1]
expected = json.load(open(sys.argv[2])) if len(sys.argv) > 2 else None


def fail(what):
    print(f"FAIL: {what}", file=sys.stderr)
    sys.exit(1)


info = json.load(open(os.path.join(root, "meta/info.json")))
if info["codebase_version"] != "v3.0":
    fail(f"codebase_version {info['codebase_version']}")
fps = info["fps"]
features = info["features"]

# Tasks: pandas restores the task strings as the index (LeRobot looks them up so).
tasks = pd.read_parquet(os.path.join(root, "meta/tasks.parquet"))
if len(tasks) != info["total_tasks"]:
    fail(f"{len(tasks)} tasks, info says {info['total_tasks']}")
for name, row in tasks.iterrows():
    if tasks.loc[name].task_index != row.task_index or not isinstance(name, str):
        fail(f"task {name!r} not found by its index")
task_of = {int(r.task_index): name for name, r in tasks.iterrows()}

# Episodes: every file under meta/episodes, in order.
episodes = pa.concat_tables(
    [pq.read_table(f) for f in sorted(glob.glob(os.path.join(root, "meta/episodes/*/*.parquet")))]
).to_pandas()
if len(episodes) != info["total_episodes"]:
    fail(f"{len(episodes)} episode rows, info says {info['total_episodes']}")
if list(episodes.episode_index) != list(range(len(episodes))):
    fail("episode_index is not 0, 1, …")

# Data: exactly two levels, as LeRobot globs them.
files = sorted(glob.glob(os.path.join(root, "data/*/*.parquet")))
data = pa.concat_tables([pq.read_table(f) for f in files])
if data.num_rows != info["total_frames"]:
    fail(f"{data.num_rows} rows, info says {info['total_frames']}")
schema = data.schema
for key, f in features.items():
    if f["dtype"] == "video":
        if key in schema.names:
            fail(f"{key}: a video feature is not a data column")
        continue
    t = schema.field(key).type
    if f["dtype"] == "image":
        if not (pa.types.is_struct(t) and t.get_field_index("bytes") >= 0 and t.get_field_index("path") >= 0):
            fail(f"{key}: {t} is not the Image struct {{bytes, path}}")
    elif f["shape"] == [1]:
        if str(t) != {"float32": "float", "int64": "int64"}[f["dtype"]]:
            fail(f"{key}: {t} for {f['dtype']}")
    else:
        if not (pa.types.is_fixed_size_list(t) and t.list_size == f["shape"][0] and str(t.value_type) == "float"):
            fail(f"{key}: {t} is not fixed_size_list<float>[{f['shape'][0]}]")

index = data.column("index").to_numpy()
if not np.array_equal(index, np.arange(data.num_rows)):
    fail("index is not 0 … total_frames − 1 in row order")
frame_index = data.column("frame_index").to_numpy()
episode_index = data.column("episode_index").to_numpy()
timestamp = data.column("timestamp").to_numpy()
if not np.array_equal(timestamp, (frame_index / fps).astype(np.float32)):
    fail("timestamp is not frame_index / fps")
for _, e in episodes.iterrows():
    lo, hi = int(e.dataset_from_index), int(e.dataset_to_index)
    if not (episode_index[lo:hi] == e.episode_index).all():
        fail(f"episode {e.episode_index}: rows {lo}:{hi} are not all its own")
    if not np.array_equal(frame_index[lo:hi], np.arange(hi - lo)):
        fail(f"episode {e.episode_index}: frame_index does not run 0 … length − 1")
    task_index = data.column("task_index").to_numpy()[lo:hi]
    if any(task_of[int(t)] not in list(e.tasks) for t in set(task_index)):
        fail(f"episode {e.episode_index}: a frame's task is not among the episode's tasks")

state = np.stack(data.column("observation.state").to_numpy(zero_copy_only=False))
action = np.stack(data.column("action").to_numpy(zero_copy_only=False))
if not (np.isfinite(state).all() and np.isfinite(action).all()):
    fail("a non-finite state or action")

# Images decode to the declared shape.
decoded = 0
for key, f in features.items():
    if f["dtype"] != "image":
        continue
    col = data.column(key).to_pylist()
    for k in range(0, len(col), max(1, len(col) // 50)):
        img = np.asarray(Image.open(io.BytesIO(col[k]["bytes"])).convert("RGB"))
        if list(img.shape) != f["shape"]:
            fail(f"{key} row {k}: shape {img.shape}, info says {f['shape']}")
        decoded += 1

# Videos: each episode's frames at their timestamps, as LeRobot's decoder finds them.
TOLERANCE_S = 1e-4
video_frames = {}  # (key, episode) -> (length, H, W, 3) uint8
for key, f in features.items():
    if f["dtype"] != "video":
        continue
    if not info.get("video_path"):
        fail("a video feature without info.video_path")
    for _, e in episodes.iterrows():
        path = os.path.join(root, info["video_path"].format(
            video_key=key, chunk_index=int(e[f"videos/{key}/chunk_index"]),
            file_index=int(e[f"videos/{key}/file_index"])))
        with av.open(path) as c:
            stream = c.streams.video[0]
            in_file = [(float(fr.pts * stream.time_base), fr.to_ndarray(format="rgb24"))
                       for fr in c.decode(stream)]
        lo, hi = int(e.dataset_from_index), int(e.dataset_to_index)
        start = float(e[f"videos/{key}/from_timestamp"])
        got = []
        for ts in timestamp[lo:hi]:
            want = start + float(ts)
            t, img = min(in_file, key=lambda d: abs(d[0] - want))
            if abs(t - want) > TOLERANCE_S:
                fail(f"{path}: no frame within {TOLERANCE_S} s of {want:.4f} (nearest {t:.4f})")
            if list(img.shape) != f["shape"]:
                fail(f"{path}: frame shape {img.shape}, info says {f['shape']}")
            got.append(img)
        if abs(float(e[f"videos/{key}/to_timestamp"]) - (start + (hi - lo) / fps)) > TOLERANCE_S:
            fail(f"{path}: to_timestamp is not from_timestamp + length / fps")
        video_frames[(key, int(e.episode_index))] = np.stack(got)

# Statistics: min/max/mean/std of the stored values, as numpy computes them.
stats = json.load(open(os.path.join(root, "meta/stats.json")))
for key, values in (("observation.state", state), ("action", action)):
    s = stats[key]
    v = values.astype(np.float64)
    for name, want in (("min", v.min(0)), ("max", v.max(0)), ("mean", v.mean(0)), ("std", v.std(0)),
                       ("q50", np.quantile(v, 0.5, axis=0))):
        if not np.allclose(s[name], want, rtol=1e-9, atol=1e-12):
            fail(f"stats {key}.{name} {s[name]} vs numpy {list(want)}")
    if s["count"] != [data.num_rows]:
        fail(f"stats {key}.count {s['count']}")

# Known frames: bit for bit as PNG, within the codec's error (mean absolute, 0–255) as video.
if expected:
    for e in expected["frames"]:
        row = e["index"]
        if features[e["key"]]["dtype"] == "video":
            ep = int(episode_index[row])
            img = video_frames[(e["key"], ep)][int(frame_index[row])]
        else:
            img = np.asarray(Image.open(io.BytesIO(data.column(e["key"])[row].as_py()["bytes"])).convert("RGB"))
        want = np.frombuffer(bytes.fromhex(e["rgb_hex"]), dtype=np.uint8).reshape(img.shape)
        err = np.abs(img.astype(np.float64) - want).mean()
        if err > e.get("tolerance", 0.0):
            fail(f"{e['key']} row {row}: pixels differ (mean error {err:.2f})")
        if not np.array_equal(state[row], np.array(e["state"], dtype=np.float32)):
            fail(f"state row {row}: {state[row]} vs {e['state']}")

print(json.dumps({
    "episodes": len(episodes),
    "frames": data.num_rows,
    "tasks": len(tasks),
    "images_decoded": decoded + sum(len(v) for v in video_frames.values()),
    "materials": sorted(set(episodes.material)),
    "columns": schema.names,
}))
