"""Write a task's demonstrations (a robomimic HDF5 file) as a LeRobotDataset (codebase v3.0).

    python -m envs.to_lerobot --task pusht --data data/pusht.hdf5 --out data/pusht-lerobot \
        [--fps 10] [--instruction "Push the T onto the target."] [--overwrite]

The task's observation keys become LeRobot's feature names by the task's one mapping
(`TaskSpec.lerobot_features`, envs/tasks.py): on Push-T `agent_pos` -> `observation.state` and
`environment_state` (the T's keypoints) -> `observation.environment_state`, as in LeRobot's own
Push-T keypoint dataset; on the robosuite tasks the robot's keys are concatenated into
`observation.state` and `object` becomes `observation.environment_state`. `actions` becomes
`action`. A file with camera frames (`python -m envs.generate --cameras ...`) also gets
them as LeRobot image features by the task's camera mapping (`TaskSpec.cameras`: Push-T's
`pixels` -> `observation.image`, robosuite's `agentview_image` ->
`observation.images.agentview`, ...): dtype `image`, each frame a PNG in the data parquet
(`{bytes, path}`, what LeRobot's writer stores for image features), statistics per channel
on [0, 1] as LeRobot computes them (shape (3, 1, 1)); `--no-cameras` leaves them out.
Episodes are written `train` split first, then `valid` (the file's masks), and
`meta/info.json` names both splits, so `ragdp.convert lerobot --filter train` builds the
knowledge base from the demonstrations a policy was trained on.

What LeRobot 0.4 writes, without LeRobot: `data/chunk-000/file-000.parquet` (one row per frame:
the features, timestamp, frame_index, episode_index, index, task_index),
`meta/episodes/chunk-000/file-000.parquet` (per episode its length, row range and statistics),
`meta/tasks.parquet`, `meta/info.json` and `meta/stats.json` (min, max, mean, std, count and the
q01 / q10 / q50 / q90 / q99 quantiles over all frames), plus `meta/ragdp_source.json` (the
source file's sha256 and the registry task, which `ragdp.convert` takes as the bundle's task).

**Normalisation.** The statistics are all a dataset carries; which of them a policy uses is
its config's `normalization_mapping`. LeRobot's DiffusionConfig default maps STATE and ACTION to
MIN_MAX and leaves ENV features (`observation.environment_state`) un-normalised: Push-T's
keypoints are pixels (0..~512), which the network then sees raw. Train with
`normalization_mapping={..., "ENV": "MIN_MAX"}` (scripts/lerobot_pusht.py does); the command
prints this note with the feature's range.

The directory is written under a temporary name beside OUT and renamed into place: a failed
run leaves nothing. Exit status 0 done, 2 bad input (a missing file, another task's file, an
existing OUT without --overwrite).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from envs.tasks import get_task, task_names
from ragdp.errors import ConfigError, cli
from ragdp.robomimic import open_dataset

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_FILE = Path("meta") / "episodes" / "chunk-000" / "file-000.parquet"
DATA_FILE = Path("data") / "chunk-000" / "file-000.parquet"
SOURCE = Path("meta") / "ragdp_source.json"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
INSTRUCTIONS = {"pusht": "Push the T onto the target."}
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# pandas' description of meta/tasks.parquet (LeRobot reads it with pandas: the task strings are
# the frame's index); written by hand so that this module needs no pandas.
_TASKS_PANDAS = {
    "index_columns": ["__index_level_0__"],
    "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                        "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
    "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": None},
                {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": None}],
    "attributes": {}, "creator": {"library": "pyarrow", "version": "15.0.0"},
    "pandas_version": "2.2.0"}


def _stats(x: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature statistics of frames x (n, d)."""
    x64 = x.astype(np.float64)
    integer = np.issubdtype(x.dtype, np.integer)
    cast = (lambda v: v.astype(np.int64).tolist()) if integer else (lambda v: v.tolist())
    out = {"min": cast(x.min(0)), "max": cast(x.max(0)), "mean": x64.mean(0).tolist(),
           "std": x64.std(0).tolist(), "count": [int(len(x))]}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x64, q, axis=0).tolist()
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_episodes(task: str, data: Path, cameras: bool = True
                  ) -> tuple[list[dict], dict[str, str], str | None]:
    """The file's demos in the dataset's order (train split first), each {"name", "split",
    feature: (n, d) float32 ..., "action"} (and, with `cameras`, each camera feature the file
    has: (n, H, W, 3) uint8); the splits as "start:stop"; the file's task."""
    spec = get_task(task)
    if not spec.lerobot_features:
        raise ConfigError(f"task {task!r} declares no LeRobot feature names")
    with open_dataset(data) as ds:
        file_task = ds.env_args.get("task")
        if file_task is not None and file_task != task:
            raise ConfigError(f"{data} holds demonstrations of task {file_task!r}, not {task!r}")
        names = ds.demo_names()
        present = set(ds.obs_keys()) if names else set()
        cams = [k for k in spec.cameras if k in present] if cameras else []
        filters = ds.filters
        if "train" in filters:
            train = set(ds.demo_names("train"))
            valid = set(ds.demo_names("valid")) if "valid" in filters else set()
            rest = [n for n in names if n not in train and n not in valid]
            order = [("train", [n for n in names if n in train]),
                     ("valid", [n for n in names if n in valid] + rest)]
        else:
            order = [("train", names)]
        episodes, splits, start = [], {}, 0
        for split, members in order:
            if not members:
                continue
            for demo in (ds.load(n, [*spec.obs_keys, *cams], extras=False, low_dim=not cams)
                         for n in members):
                ep = {"name": demo.name, "split": split,
                      "action": np.asarray(demo.actions, dtype=np.float32)}
                for feature, keys in spec.lerobot_features.items():
                    ep[feature] = np.concatenate(
                        [np.asarray(demo.obs[k], dtype=np.float32).reshape(len(demo), -1)
                         for k in keys], axis=1)
                for k in cams:
                    frames = np.asarray(demo.obs[k])
                    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
                        raise ConfigError(f"{data}: {demo.name}/obs/{k} is {frames.dtype} "
                                          f"{frames.shape}, not (n, H, W, 3) uint8 frames")
                    ep[spec.cameras[k]] = frames
                if ep["action"].shape[1] != spec.action_dim:
                    raise ConfigError(f"{data}: {demo.name} has {ep['action'].shape[1]}-d "
                                      f"actions; task {task!r} takes {spec.action_dim}")
                episodes.append(ep)
            splits[split] = f"{start}:{start + len(members)}"
            start += len(members)
    if not episodes:
        raise ConfigError(f"{data} holds no demonstrations")
    return episodes, splits, file_task


def _png(frame: np.ndarray) -> bytes:
    import io

    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def _image_stats(frames: np.ndarray) -> dict[str, list]:
    """LeRobot's statistics of an image feature over frames (n, H, W, 3) uint8: per channel,
    on values / 255, shaped (3, 1, 1); exact, from each channel's 256-bin histogram (the
    quantiles interpolate between order statistics as numpy's default does)."""
    values = np.arange(256, dtype=np.float64) / 255.0
    out: dict[str, list] = {s: [] for s in ("min", "max", "mean", "std",
                                            *(f"q{round(q * 100):02d}" for q in QUANTILES))}
    for c in range(frames.shape[-1]):
        hist = np.bincount(frames[..., c].reshape(-1), minlength=256).astype(np.float64)
        n = hist.sum()
        cum = np.cumsum(hist)
        mean = float((hist * values).sum() / n)
        nz = np.flatnonzero(hist)
        out["min"].append([[values[nz[0]]]])
        out["max"].append([[values[nz[-1]]]])
        out["mean"].append([[mean]])
        out["std"].append([[float(np.sqrt((hist * (values - mean) ** 2).sum() / n))]])
        for q in QUANTILES:
            pos = q * (n - 1)
            lo, hi = int(np.floor(pos)), int(np.ceil(pos))
            v_lo = values[np.searchsorted(cum, lo + 1)]
            v_hi = values[np.searchsorted(cum, hi + 1)]
            out[f"q{round(q * 100):02d}"].append([[float(v_lo + (pos - lo) * (v_hi - v_lo))]])
    out["count"] = [int(len(frames))]
    return out


def write(task: str, data: str | os.PathLike, out: str | os.PathLike, fps: float | None = None,
          instruction: str | None = None, overwrite: bool = False,
          cameras: bool = True) -> dict:
    """Write the LeRobotDataset at `out` (atomically); returns a summary with its statistics.
    `cameras`: the file's camera frames too, as image features."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    data, out = Path(data), Path(out)
    spec = get_task(task)
    if out.exists() and not overwrite:
        raise ConfigError(f"{out} exists: pass --overwrite to replace it")
    fps = float(fps or spec.control_freq)
    if not fps > 0:
        raise ConfigError(f"--fps must be positive, got {fps}")
    text = instruction or INSTRUCTIONS.get(task, f"Complete the {task} task.")
    episodes, splits, _ = read_episodes(task, data, cameras)
    features = [*spec.lerobot_features, "action"]
    images = [f for f in spec.cameras.values() if f in episodes[0]]
    lengths = [len(ep["action"]) for ep in episodes]
    total = int(sum(lengths))
    cols: dict[str, np.ndarray] = {f: np.concatenate([ep[f] for ep in episodes]) for f in features}
    bad = [f for f, v in cols.items() if not np.isfinite(v).all()]
    if bad:
        raise ConfigError(f"{data}: {bad} hold NaN or infinity")
    frame = np.concatenate([np.arange(n, dtype=np.int64) for n in lengths])
    cols["timestamp"] = (frame / fps).astype(np.float32)
    cols["frame_index"] = frame
    cols["episode_index"] = np.repeat(np.arange(len(episodes), dtype=np.int64), lengths)
    cols["index"] = np.arange(total, dtype=np.int64)
    cols["task_index"] = np.zeros(total, dtype=np.int64)

    info_features = {f: {"dtype": "float32", "shape": [int(cols[f].shape[1])], "names": None}
                     for f in features}
    info_features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for k in INDEX_COLUMNS[1:]:
        info_features[k] = {"dtype": "int64", "shape": [1], "names": None}
    hf = {f: {"feature": {"dtype": "float32", "_type": "Value"},
              "length": int(cols[f].shape[1]), "_type": "List"} for f in features}
    hf.update({k: {"dtype": info_features[k]["dtype"], "_type": "Value"} for k in INDEX_COLUMNS})
    image_cols: dict[str, pa.Array] = {}
    for f in images:       # LeRobot's image features: a PNG per frame, HF datasets' Image
        shape = episodes[0][f].shape[1:]
        if any(ep[f].shape[1:] != shape for ep in episodes):
            raise ConfigError(f"{data}: the {f} frames differ in size between demonstrations")
        info_features[f] = {"dtype": "image", "shape": [int(x) for x in shape],
                            "names": ["height", "width", "channels"]}
        hf[f] = {"_type": "Image"}
        pngs = [_png(frame) for ep in episodes for frame in ep[f]]
        image_cols[f] = pa.StructArray.from_arrays(
            [pa.array(pngs, pa.binary()), pa.array([None] * len(pngs), pa.string())],
            names=["bytes", "path"])

    def vector(v: np.ndarray) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1])

    table = pa.table({**{f: vector(cols[f]) for f in features}, **image_cols,
                      **{k: pa.array(cols[k]) for k in INDEX_COLUMNS}})
    table = table.replace_schema_metadata({"huggingface": json.dumps({"info": {"features": hf}})})

    def column_stats(v: np.ndarray) -> dict:
        return _stats(v if v.ndim == 2 else v[:, None])

    stats = {k: column_stats(cols[k]) for k in [*features, *INDEX_COLUMNS]}
    stats.update({f: _image_stats(np.concatenate([ep[f] for ep in episodes])) for f in images})
    bounds = np.cumsum([0, *lengths])
    ep_cols: dict[str, list] = {
        "episode_index": list(range(len(episodes))), "tasks": [[text]] * len(episodes),
        "length": lengths, "data/chunk_index": [0] * len(episodes),
        "data/file_index": [0] * len(episodes),
        "dataset_from_index": bounds[:-1].tolist(), "dataset_to_index": bounds[1:].tolist()}
    per_episode = [{**{k: column_stats(cols[k][lo:hi]) for k in [*features, *INDEX_COLUMNS]},
                    **{f: _image_stats(ep[f]) for f in images}}
                   for ep, lo, hi in zip(episodes, bounds[:-1], bounds[1:])]
    for k in [*features, *images, *INDEX_COLUMNS]:
        for s in stats[k]:
            ep_cols[f"stats/{k}/{s}"] = [e[k][s] for e in per_episode]
    ep_cols["meta/episodes/chunk_index"] = [0] * len(episodes)
    ep_cols["meta/episodes/file_index"] = [0] * len(episodes)

    info = {"codebase_version": CODEBASE_VERSION, "robot_type": task,
            "total_episodes": len(episodes), "total_frames": total, "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": int(fps) if fps == int(fps) else fps,
            "splits": splits, "data_path": DATA_PATH, "video_path": None,
            "features": info_features}
    source = {"task": task, "source": str(data), "source_sha256": _sha256(data),
              "episodes": [ep["name"] for ep in episodes],
              "features": {**{f: list(k) for f, k in spec.lerobot_features.items()},
                           **{f: [k] for k, f in spec.cameras.items() if f in images}},
              "written_by": "python -m envs.to_lerobot"}

    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    stage.chmod(0o755)
    try:
        (stage / DATA_FILE).parent.mkdir(parents=True)
        (stage / EPISODES_FILE).parent.mkdir(parents=True)
        pq.write_table(table, stage / DATA_FILE)
        pq.write_table(pa.table(ep_cols), stage / EPISODES_FILE)
        tasks = pa.table({"task_index": pa.array([0], pa.int64()),
                          "__index_level_0__": pa.array([text], pa.large_string())})
        tasks = tasks.replace_schema_metadata({"pandas": json.dumps(_TASKS_PANDAS)})
        pq.write_table(tasks, stage / "meta" / "tasks.parquet")
        (stage / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        (stage / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
        (stage / SOURCE).write_text(json.dumps(source, indent=1))
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            out.rename(old)
            stage.rename(out)
            shutil.rmtree(old)
        else:
            stage.rename(out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return {"dataset": str(out), "task": task, "episodes": len(episodes), "frames": total,
            "fps": fps, "splits": splits,
            "features": {f: {"from": list(spec.lerobot_features.get(f, ("actions",))),
                             "dim": int(cols[f].shape[1]),
                             "min": float(cols[f].min()), "max": float(cols[f].max())}
                         for f in features},
            "images": {f: {"from": [k for k, v in spec.cameras.items() if v == f],
                           "shape": info_features[f]["shape"]} for f in images}}


def normalisation_notes(summary: dict) -> list[str]:
    """What LeRobot's default normalisation does with these features."""
    env = summary["features"].get("observation.environment_state")
    if env is None:
        return []
    return [f"observation.environment_state spans [{env['min']:.4g}, {env['max']:.4g}]; it is "
            "a LeRobot ENV feature, which DiffusionConfig's default normalization_mapping leaves "
            "un-normalised: train with normalization_mapping ENV: MIN_MAX (as "
            "scripts/lerobot_pusht.py does), or the network sees raw values"]


@cli("python -m envs.to_lerobot", needs=("sim", "lerobot"))
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m envs.to_lerobot", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=task_names())
    ap.add_argument("--data", required=True, type=Path, help="robomimic HDF5 demonstrations")
    ap.add_argument("--out", required=True, type=Path, help="the dataset directory to write")
    ap.add_argument("--fps", type=float, default=None, help="default: the task's control rate")
    ap.add_argument("--instruction", default=None, help="the episodes' task text")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    ap.add_argument("--no-cameras", action="store_true",
                    help="leave the file's camera frames out (state features only)")
    args = ap.parse_args(argv)
    summary = write(args.task, args.data, args.out, args.fps, args.instruction, args.overwrite,
                    cameras=not args.no_cameras)
    for note in normalisation_notes(summary):
        print(f"python -m envs.to_lerobot: note: {note}", file=sys.stderr)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
