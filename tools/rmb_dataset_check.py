"""Reads the RoboManipBaselines episodes `dlo-servo collect --format rmb|rmb-compact` wrote with
h5py (and PyAV for the videos), as RMB's trainer does, and checks what it relies on.

Lists the episodes as RMB's `find_rmb_files` does (a sorted recursive glob of `*.rmb`
directories and `*.hdf5` files, without `*.rmb.hdf5`), then per episode: the root attributes
(`camera_names`, `env`, `task_desc`, `format`, …), every key's dtype and shape (float64, time on
the first axis), the gripper in the Robotiq's 0–255 register units, each camera's images —
`(T, H, W, 3)` uint8 inside a single-file episode, or `<camera>_rgb_image.rmb.mp4` beside a
`.rmb` directory's `main.rmb.hdf5`, decoded by frame index as RMB's reader does (torchcodec
there, PyAV's libav here), with exactly T frames — and RMB's default sub-sampling (`[::3]`);
where an episode has depth, each camera's `<camera>_depth_image` — float32 `(T, H, W)` metres
inside a single-file episode, or `<camera>_depth_image.rmb.mp4` (lossless yuv444p H.264, the
millimetres unfolded from its planes as `videoio.uint16read` does, × 1e-3 as RMB's reader) —
with its `<camera>_depth_image_fovy`.
Used by `datasets/tests/rmb.rs`; by hand: `python rmb_dataset_check.py DIR [EXPECTED.json]`.
Prints one JSON line; exits non-zero on the first broken expectation.
"""

import glob
import json
import os
import sys

import av
import h5py
import numpy as np

root = sys.argv[1]
expected = json.load(open(sys.argv[2])) if len(sys.argv) > 2 else None


def fail(what):
    print(f"FAIL: {what}", file=sys.stderr)
    sys.exit(1)


files = sorted(
    [f for f in glob.glob(os.path.join(root, "**", "*.rmb"), recursive=True) if os.path.isdir(f)]
    + [f for f in glob.glob(os.path.join(root, "**", "*.hdf5"), recursive=True) if not f.endswith(".rmb.hdf5")]
)
if not files:
    fail(f"no .rmb or .hdf5 episode under {root}")


def video_frames(path):
    """Every frame of the video at `path` as (T, H, W, 3) uint8, in frame-index order."""
    with av.open(path) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def depth_video_m(path):
    """Every frame of the depth video at `path` as (T, H, W) float32 metres: the low byte in Y
    (mirrored where the high byte is odd), the high byte in V, as videoio's uint16read reads
    them, then RMB's 1e-3 factor."""
    frames = []
    with av.open(path) as c:
        for f in c.decode(video=0):
            if f.format.name != "yuv444p":
                fail(f"{path}: {f.format.name} frames, RMB's depth videos are yuv444p")
            planes = f.to_ndarray(format="yuv444p")
            high, low = planes[2].astype(np.uint16), planes[0].astype(np.uint16)
            low = np.where(high % 2 == 1, 255 - low, low)
            frames.append(1e-3 * (high * 256 + low))
    return np.stack(frames).astype(np.float32)

JOINT_KEYS = {
    "measured_joint_pos": 7,
    "measured_joint_vel": 7,
    "measured_gripper_joint_pos": 1,
    "measured_eef_pose": 7,
    "command_joint_pos": 7,
    "command_gripper_joint_pos": 1,
    "command_eef_pose": 7,
    "measured_joint_pos_rel": 7,
    "command_joint_pos_rel": 7,
    "measured_gripper_joint_pos_rel": 1,
    "command_gripper_joint_pos_rel": 1,
    "measured_eef_wrench": 6,
}
seen = []
for path in files:
    compact = os.path.isdir(path)
    with h5py.File(os.path.join(path, "main.rmb.hdf5") if compact else path, "r") as f:
        a = f.attrs
        for key in ("demo_name", "task_desc", "version", "env", "format", "material", "groove_task"):
            if not isinstance(a[key], str):
                fail(f"{path}: attribute {key} is {type(a[key])}, not a string")
        if a["format"] != ("RmbData-Compact" if compact else "RmbData-SingleHDF5"):
            fail(f"{path}: format {a['format']}")
        cams = [str(c) for c in a["camera_names"]]
        if not cams:
            fail(f"{path}: no camera_names")
        int(a["world_idx"])
        t = f["time"][()]
        T = len(t)
        if t.dtype != np.float64 or t.shape != (T,) or not (np.diff(t) > 0).all():
            fail(f"{path}: time must be float64 (T,) increasing")
        for key, width in JOINT_KEYS.items():
            d = f[key]
            if d.dtype != np.float64 or d.shape != (T, width):
                fail(f"{path}: {key} is {d.dtype} {d.shape}, RMB reads float64 ({T}, {width})")
            if not np.isfinite(d[()]).all():
                fail(f"{path}: {key} has a non-finite value")
        for key in ("measured_joint_pos", "command_joint_pos"):
            g = f[key][:, 6]
            if g.min() < 0 or g.max() > 255:
                fail(f"{path}: {key} gripper outside 0–255")
            if not np.array_equal(g, f[key.replace("joint_pos", "gripper_joint_pos")][:, 0]):
                fail(f"{path}: {key}[:, 6] differs from the gripper key")
        rel = f["command_joint_pos_rel"][()]
        if not np.allclose(rel[1:], np.diff(f["command_joint_pos"][()], axis=0)) or rel[0].any():
            fail(f"{path}: command_joint_pos_rel is not the step difference")
        shapes = {}
        images = {}
        depths = {}
        for cam in cams:
            if compact:
                if f"{cam}_rgb_image" in f:
                    fail(f"{path}: images inside main.rmb.hdf5; the .rmb layout keeps them in videos")
                video = os.path.join(path, f"{cam}_rgb_image.rmb.mp4")
                if not os.path.isfile(video):
                    fail(f"{path}: no {os.path.basename(video)}")
                img = video_frames(video)
            else:
                img = f[f"{cam}_rgb_image"]
            images[cam] = img
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != T or img.shape[3] != 3:
                fail(f"{path}: {cam}_rgb_image is {img.dtype} {img.shape}, RMB reads uint8 ({T}, H, W, 3)")
            shapes[cam] = list(img.shape[1:3])
            depth_video = os.path.join(path, f"{cam}_depth_image.rmb.mp4") if compact else None
            if (compact and os.path.isfile(depth_video)) or (not compact and f"{cam}_depth_image" in f):
                d = depth_video_m(depth_video) if compact else f[f"{cam}_depth_image"][()]
                if d.dtype != np.float32 or d.shape != (T,) + img.shape[1:3]:
                    fail(f"{path}: {cam}_depth_image is {d.dtype} {d.shape}, RMB reads float32 ({T}, H, W)")
                if not (np.isfinite(d).all() and (d >= 0).all()):
                    fail(f"{path}: {cam}_depth_image holds a non-finite or negative depth")
                fovy = a[f"{cam}_depth_image_fovy"]
                if not (isinstance(fovy, (float, np.floating)) and 0 < fovy < 180):
                    fail(f"{path}: {cam}_depth_image_fovy is {fovy!r}, not degrees")
                depths[cam] = d
            # RMB's default skip of 3, images and keys alike.
            if img[::3].shape[0] != len(t[::3]):
                fail(f"{path}: sub-sampled images and times differ in length")
        seen.append({"file": os.path.basename(path), "frames": T, "cameras": cams, "image_hw": shapes,
                     "depth_cameras": sorted(depths),
                     "material": a["material"], "success": int(a["success"]),
                     "gripper_max": float(f["measured_joint_pos"][:, 6].max())})
        if expected:
            for e in expected["frames"]:
                if e["file"] != os.path.basename(path):
                    continue
                img = images[e["key"].removesuffix("_rgb_image")][e["frame"]]
                want = np.frombuffer(bytes.fromhex(e["rgb_hex"]), dtype=np.uint8).reshape(img.shape)
                # Bit-exact inside HDF5; within the codec's error (mean absolute, 0–255) in a video.
                err = np.abs(img.astype(np.float64) - want).mean()
                if err > e.get("tolerance", 0.0):
                    fail(f"{path}: {e['key']} frame {e['frame']} differs (mean error {err:.2f})")
                if "depth" in e:
                    cam = e["key"].removesuffix("_rgb_image")
                    want = np.array(e["depth"], dtype=np.float32).reshape(depths[cam].shape[1:])
                    if not np.array_equal(depths[cam][e["frame"]], want):
                        diff = np.abs(depths[cam][e["frame"]] - want).max()
                        fail(f"{path}: {cam}_depth_image frame {e['frame']} differs (by {diff} m)")
                if not np.array_equal(f["measured_joint_pos"][e["frame"]], np.array(e["measured"])):
                    fail(f"{path}: measured_joint_pos frame {e['frame']} {f['measured_joint_pos'][e['frame']]}")

print(json.dumps({"episodes": seen}))
