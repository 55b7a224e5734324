"""Export of a vinejax dataset to the LeRobot v3 layout (parquet + JSON), without torch.

    out/
      meta/info.json                 codebase_version v3.0, counts, fps, features
      meta/stats.json                per feature: mean, std, min, max, count
      meta/tasks.parquet             task_index, task (the instruction text)
      meta/episodes/chunk-000/file-000.parquet
      data/chunk-000/file-NNN.parquet

Frames carry observation.state, action, timestamp, frame/episode/global index,
task_index, next.done / next.success / next.failure, and the subtask annotation this
project adds: subtask.index (segment k, -1 outside), subtask.edge (the edge's words) and
subtask.done (the done label). Episodes carry their length, frame range, file, path,
configuration, operator profile and outcome. An episode lies whole in one data file, as
LeRobot's readers (which open an episode's `data/file_index` only) expect. tasks.parquet
is what pandas writes for LeRobot's task table (the task text its index, `task_index` a
column), so `pd.read_parquet(...).iloc[i].name` is the instruction, without pandas here.

The export is written beside `out` and swapped in whole: a previous export at `out` is
replaced (no file of it is left for a reader's glob to find), anything else is refused.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from vinejax import io
from vinejax.data import datasets
from vinejax.envs import base
from vinejax.scene import text

CODEBASE_VERSION = "v3.0"
FPS = 20
FRAMES_PER_FILE = 1_000_000


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ImportError("the LeRobot export needs pyarrow: pip install 'vinejax[lerobot]'") from e
    return pa, pq


def frame_schema(state_dim: int, action_dim: int):
    """The pyarrow schema of the frame files."""
    pa, _ = _pyarrow()
    return pa.schema(
        [
            ("observation.state", pa.list_(pa.float32(), state_dim)),
            ("action", pa.list_(pa.float32(), action_dim)),
            ("timestamp", pa.float32()),
            ("frame_index", pa.int64()),
            ("episode_index", pa.int64()),
            ("index", pa.int64()),
            ("task_index", pa.int64()),
            ("next.done", pa.bool_()),
            ("next.success", pa.bool_()),
            ("next.failure", pa.bool_()),
            ("subtask.index", pa.int64()),
            ("subtask.edge", pa.string()),
            ("subtask.done", pa.bool_()),
        ]
    )


def _feature(dtype: str, shape, names=None) -> dict:
    return {"dtype": dtype, "shape": list(shape), "names": names}


def _stats(x: np.ndarray) -> dict:
    x = x.reshape(len(x), -1).astype(np.float64)
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "count": [len(x)],
    }


def episode_files(length: np.ndarray, frames_per_file: int = FRAMES_PER_FILE) -> np.ndarray:
    """int64[E]: the data file of each episode, episodes whole and in order, a new file
    begun where an episode would take one past frames_per_file (a longer episode has a
    file of its own)."""
    files, f, used = np.zeros(len(length), np.int64), 0, 0
    for e, n in enumerate(np.asarray(length, np.int64)):
        if used and used + n > frames_per_file:
            f, used = f + 1, 0
        files[e], used = f, used + int(n)
    return files


def export(
    ds: datasets.Dataset,
    out,
    robot_type: str = "vinejax_arm6",
    frames_per_file: int = FRAMES_PER_FILE,
) -> dict:
    """Writes ds to `out` in the LeRobot v3 layout; returns the info.json it wrote.
    DatasetError if `out` holds something other than a LeRobot export (module docstring)."""
    out = Path(out)
    if out.exists() and not _replaceable(out):
        raise datasets.DatasetError(
            f"{out}: holds something other than a LeRobot export (no meta/info.json); "
            "export to a new or empty directory"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.with_name(f".{out.name}.export-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    try:
        info = _write_export(ds, staging, robot_type, frames_per_file)
        if out.exists():
            io.exchange(staging, out)  # the previous export now sits at the staging path
        else:
            os.rename(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return info


def _replaceable(out: Path) -> bool:
    """An empty directory, or an earlier export of this module's (its info.json says so)."""
    if not out.is_dir():
        return False
    if not any(out.iterdir()):
        return True
    try:
        return "vinejax" in json.loads((out / "meta/info.json").read_text())
    except (OSError, ValueError):
        return False


def _write_export(ds: datasets.Dataset, out: Path, robot_type: str, frames_per_file: int):
    pa, pq = _pyarrow()
    ep, fr = ds.episodes, ds.frames
    n_ep, n_fr = len(ds), len(fr.obs)
    starts = datasets.frame_start(ds.record)
    length = ep.length.astype(np.int64)
    episode_index = np.repeat(np.arange(n_ep), length)
    frame_index = np.arange(n_fr) - starts[episode_index]
    last = frame_index == length[episode_index] - 1

    # tasks: the distinct instructions
    words = [text.to_words(t[t != text.PAD]) for t in ep.instruction]
    tasks = sorted(set(words))
    task_of_episode = np.array([tasks.index(w) for w in words], np.int64)
    edge_words = {}
    segment = fr.segment.astype(np.int64)
    subtask_edge = []
    for e, k in zip(episode_index, segment):
        if (e, k) not in edge_words:
            edge_words[(e, k)] = datasets.edge_text(ds.record, e, k) if k >= 0 else ""
        subtask_edge.append(edge_words[(e, k)])

    state_dim, action_dim = fr.obs.shape[1], fr.action.shape[1]
    schema = frame_schema(state_dim, action_dim)
    columns = {
        "observation.state": fr.obs.astype(np.float32),
        "action": fr.action.astype(np.float32),
        "timestamp": (frame_index / FPS).astype(np.float32),
        "frame_index": frame_index,
        "episode_index": episode_index,
        "index": np.arange(n_fr, dtype=np.int64),
        "task_index": task_of_episode[episode_index],
        "next.done": last,
        "next.success": last & ep.success[episode_index],
        "next.failure": last & ep.failure[episode_index],
        "subtask.index": segment,
        "subtask.edge": np.array(subtask_edge, object),
        "subtask.done": fr.done_label.astype(bool),
    }
    file_of_episode = episode_files(length, frames_per_file)
    file_of_frame = file_of_episode[episode_index]
    for f in range(int(file_of_frame.max()) + 1 if n_fr else 0):
        rows = file_of_frame == f
        arrays = []
        for field in schema:
            col = columns[field.name][rows]
            if pa.types.is_fixed_size_list(field.type):
                flat = pa.array(col.reshape(-1), pa.float32())
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, field.type.list_size))
            else:
                arrays.append(pa.array(col, field.type))
        _write_table(
            pq,
            pa.Table.from_arrays(arrays, schema=schema),
            out / f"data/chunk-000/file-{f:03d}.parquet",
        )

    paths = ds.manifest["info"].get("paths", [])
    configs = ds.task.config_names  # what config_id indexes (info["configs"] is those run)
    profiles = ds.manifest["info"].get("profiles", [])
    name = lambda names, i: names[i] if i < len(names) else str(i)
    causes = base.failure_causes(ds.task)
    episodes = pa.table(
        {
            "episode_index": pa.array(np.arange(n_ep), pa.int64()),
            "tasks": pa.array([[words[e]] for e in range(n_ep)], pa.list_(pa.string())),
            "length": pa.array(length, pa.int64()),
            "dataset_from_index": pa.array(starts, pa.int64()),
            "dataset_to_index": pa.array(starts + length, pa.int64()),
            "data/chunk_index": pa.array(np.zeros(n_ep, np.int64)),
            "data/file_index": pa.array(file_of_episode, pa.int64()),
            "path": pa.array([name(paths, int(i)) for i in ep.path_id], pa.string()),
            "config": pa.array([name(configs, int(i)) for i in ep.config_id], pa.string()),
            "profile": pa.array([name(profiles, int(i)) for i in ep.profile_id], pa.string()),
            "success": pa.array(ep.success.astype(bool)),
            "failure": pa.array(ep.failure.astype(bool)),
            # what ended a failed episode (base.failure_causes), "" for a success
            "failure_cause": pa.array(
                [causes[c] if c >= 0 else "" for c in ep.cause.astype(int)], pa.string()
            ),
            "edges": pa.array(
                [
                    [datasets.edge_text(ds.record, e, k) for k in range(int(ep.n_tuples[e]))]
                    for e in range(n_ep)
                ],
                pa.list_(pa.string()),
            ),
        }
    )
    _write_table(pq, episodes, out / "meta/episodes/chunk-000/file-000.parquet")
    _write_table(pq, task_table(tasks), out / "meta/tasks.parquet")
    stats = {
        k: _stats(np.asarray(columns[k]))
        for k in (
            "observation.state",
            "action",
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index",
        )
    }
    io.atomic_write_json(out / "meta/stats.json", stats)
    features = {
        "observation.state": _feature("float32", (state_dim,)),
        "action": _feature(
            "float32",
            (action_dim,),
            {"motors": [f"joint_{i}" for i in range(action_dim - 1)] + ["gripper"]},
        ),
        "timestamp": _feature("float32", (1,)),
        "frame_index": _feature("int64", (1,)),
        "episode_index": _feature("int64", (1,)),
        "index": _feature("int64", (1,)),
        "task_index": _feature("int64", (1,)),
        "next.done": _feature("bool", (1,)),
        "next.success": _feature("bool", (1,)),
        "next.failure": _feature("bool", (1,)),
        "subtask.index": _feature("int64", (1,)),
        "subtask.edge": _feature("string", (1,)),
        "subtask.done": _feature("bool", (1,)),
    }
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": n_ep,
        "total_frames": n_fr,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "fps": FPS,
        "splits": {"train": f"0:{n_ep}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": features,
        "vinejax": {"task": ds.manifest["task"], "schema_version": ds.manifest["schema_version"]},
    }
    io.atomic_write_json(out / "meta/info.json", info)
    return info


def task_table(tasks: list[str]):
    """LeRobot's task table as pandas writes it: the column task_index, the index "task"
    (pandas' metadata names it the index, so pandas reads the text back as the row name)."""
    pa, _ = _pyarrow()
    table = pa.table(
        {"task_index": pa.array(np.arange(len(tasks)), pa.int64()), "task": pa.array(tasks)}
    )
    column = lambda name, kind: {
        "name": name,
        "field_name": name,
        "pandas_type": kind,
        "numpy_type": "int64" if kind == "int64" else "object",
        "metadata": None,
    }
    pandas = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [column("task_index", "int64"), column("task", "unicode")],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas).encode()})


def _write_table(pq, table, path: Path) -> None:
    pa, _ = _pyarrow()
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    io.atomic_write_bytes(path, sink.getvalue().to_pybytes())
