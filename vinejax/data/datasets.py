"""Demonstrations as data: episodes -> nodes and edges -> D_sys2 tuples and D_sys1 samples.

Storage is episode-major. `episodes_from_rollout` turns a recorded rollout into an
`EpisodeRecord`: `Frames` (obs, action, segment, done label) cut to each episode's
length and concatenated, and `Episodes` (outcome, plan, keyframes, node and edge
tokens). D_sys2 and D_sys1 are index tables over these records (`Sys2Table`,
`Sys1Table`) gathered into fixed-shape batches (`Sys2Batch`, `Sys1Batch`, jitted), so
nothing is stored twice.

The chain of an episode (`segment.py` gives the edges):
    n_0 --e_0--> n_1 --e_1--> ... n_K
- success: one more tuple (n_K, <done>, n_K), reward 1, terminal;
- failure: if frames follow the last keyframe, the edge the operator was executing
  when it failed leads to the failure node phi(final state), terminal, reward 0;
  otherwise the last tuple is terminal (its next node is the failure state);
- neither (cut by the rollout horizon): no terminal tuple.

On disk (`DatasetWriter`, `load`): shards `shard-NNNNN.npz` and a `manifest.json`
(schema version, vocabulary digest, counts, sha256 and size per shard) rewritten
atomically after every shard, so an interrupted collection leaves a loadable dataset
of whole shards (`complete: false`), never a half-written shard under its final name.
A dataset is replaced only on request and only once its successor is complete; every
loader error is a `DatasetError` naming the file and what differs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import functools
import io as _io
import json
import os
import shutil
import stat
import tempfile
import warnings
import weakref
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import io
from vinejax.data import segment as seg
from vinejax.envs import registry
from vinejax.scene import graph, text
from vinejax.types import pytree_dataclass, static_field

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
MAX_NODES = seg.MAX_SEGMENTS + 2  # n_0, a node per event, a failure node
MAX_TUPLES = seg.MAX_SEGMENTS + 1  # edges, then <done> or the failed edge


class DatasetError(ValueError):
    """A dataset directory that is missing, corrupt, or of another schema."""


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    chunk: int = 10  # H: actions per D_sys1 sample (0.5 s at 20 Hz)
    done_window: int = 3  # frames at the end of a segment labelled done
    segment: seg.SegmentConfig = seg.SegmentConfig()


def task_module(name: str):
    """The registered Task of a dataset's task name."""
    if name not in registry.names():
        raise DatasetError(f"unknown task {name!r}; known: {', '.join(registry.names())}")
    return registry.get(name)


# ----------------------------------------------------------------------------- records

# Shapes: E episodes, F frames (all episodes' frames, concatenated in episode order),
# K = operators.MAX_EDGES plan edges, n_causes = len(base.failure_causes(task)).
# Episode and frame records hold numpy arrays (host side, what a shard stores); they
# are pytrees so that one tree.map slices or concatenates every field.


@pytree_dataclass
class Episodes:
    """Per-episode arrays of an episode record."""

    # outcome
    length: np.ndarray  # int32[E] frames stored (up to and including the first done)
    success: np.ndarray  # bool[E]
    failure: np.ndarray  # bool[E]
    cause: np.ndarray  # int8[E] index into base.failure_causes(task), -1: none
    failure_cause: np.ndarray  # bool[E, n_causes] flags at the end, same columns
    # what the rollout was given
    config_id: np.ndarray  # int32[E] into task.CONFIG_NAMES
    profile_id: np.ndarray  # int32[E] into operators.PROFILE_NAMES
    path_id: np.ndarray  # int32[E] into the manifest's info["paths"]
    plan: np.ndarray  # int32[E, K, 3] commanded edges (verb, object, target)
    plan_len: np.ndarray  # int32[E]
    instruction: np.ndarray  # int32[E, INSTR_LEN] tokens of l
    # segmentation
    n_edges: np.ndarray  # int32[E] segments found
    keyframe: np.ndarray  # int32[E, MAX_SEGMENTS + 1] segment k spans [keyframe[k], keyframe[k+1])
    segment_overflow: np.ndarray  # bool[E] more events than MAX_SEGMENTS (the rest dropped)
    plan_recovered: np.ndarray  # bool[E] the segmented edges are exactly the plan
    # the chain n_0 --e_0--> n_1 ... (D_sys2 tuples k < n_tuples)
    n_nodes: np.ndarray  # int32[E]
    node_frame: np.ndarray  # int32[E, MAX_NODES] frame of each node (may be `length`: the end)
    # tokens of n_k; slots past n_nodes hold the final frame's node (keyframe padding)
    node_tokens: np.ndarray  # int16[E, MAX_NODES, NODE_LEN]
    n_tuples: np.ndarray  # int32[E]
    edge: np.ndarray  # int32[E, MAX_TUPLES, 3] e_k (verb, object, target; -1 past n_tuples)
    edge_tokens: np.ndarray  # int16[E, MAX_TUPLES, EDGE_LEN] tokens of e_k
    next_node: np.ndarray  # int32[E, MAX_TUPLES] node index of n_k+1 (k itself after <done>)
    terminal: np.ndarray  # bool[E, MAX_TUPLES]
    reward: np.ndarray  # bool[E, MAX_TUPLES] r_k: 1 on a success's terminal tuple


@pytree_dataclass
class Frames:
    """Per-frame arrays of an episode record (episode e's rows start at frame_start[e])."""

    obs: np.ndarray  # float32[F, OBS_DIM] s_t, the observation before the action
    action: np.ndarray  # float32[F, 7]
    segment: np.ndarray  # int16[F] segment k the frame belongs to, -1 after the last
    done_label: np.ndarray  # bool[F] within done_window frames of its segment's end


@pytree_dataclass
class EpisodeRecord:
    episodes: Episodes
    frames: Frames


# ----------------------------------------------------------------------------- building


@functools.partial(jax.jit, static_argnames=("task", "cfg"))
def _chains(task, obs, action, done, success, failure, op_edge, plans, plan_lens, cfg):
    """Per-episode chain arrays (device side) for a recorded batch [B, T, ...]."""
    b, t_len = done.shape
    rows = jnp.arange(b)
    length = seg.episode_length(done)
    succ = success[rows, length - 1]
    fail = failure[rows, length - 1]
    s = seg.segment_batch(task, obs, action, done, succ, cfg.segment)
    n = s.n_edges
    last_key = s.keyframe[rows, n]
    op_last = op_edge[rows, length - 1]  # the plan edge the operator ended on
    trailing_edge = plans[rows, jnp.minimum(op_last, plans.shape[1] - 1)]
    # a failed episode's last, unfinished edge: the one the operator was executing, unless
    # segmentation already cut it (a failure during an insert's release, after the open
    # event ended that insert, must not repeat it)
    trailing = fail & (last_key < s.end) & (op_last < plan_lens) & (op_last >= n)
    # node frames: keyframes, then the final state for a trailing failed edge (keyframes
    # are padded with the final frame, so the padding is that state too)
    node_frame = jnp.concatenate([s.keyframe, s.end[:, None]], axis=1)
    n_nodes = n + 1 + trailing
    nodes = jax.vmap(jax.vmap(lambda o: graph.phi(task, o)))(obs[rows[:, None], node_frame])
    node_tokens = jax.vmap(jax.vmap(text.serialise_node))(nodes)
    # edges: segmented ones, then <done> (success) or the failed one
    k = jnp.arange(MAX_TUPLES)
    seg_edge = jnp.pad(s.edge, ((0, 0), (0, 1), (0, 0)), constant_values=-1)
    done_edge = jnp.array([text.DONE, 0, 0], jnp.int32)
    extra = jnp.where(succ[:, None], done_edge, trailing_edge)
    edge = jnp.where((k[None] == n[:, None])[..., None], extra[:, None], seg_edge)
    n_tuples = n + (succ | trailing)
    valid = (k[None] < n_tuples[:, None]) & (edge[..., 0] >= 0)
    edge = jnp.where(valid[..., None], edge, -1)
    safe = jnp.where(valid[..., None], edge, done_edge)
    take = lambda a, i: jax.tree.map(lambda x: x[rows[:, None], i], a)
    edge_tokens = jax.vmap(jax.vmap(lambda e, g: text.serialise_edge(e, task, g)))(
        safe, take(nodes, jnp.minimum(k[None], n_nodes[:, None] - 1))
    )
    edge_tokens = jnp.where(valid[..., None], edge_tokens, text.PAD)
    next_node = jnp.where(edge[..., 0] == text.DONE, k[None], k[None] + 1)
    terminal = valid & (k[None] == n_tuples[:, None] - 1) & (succ | fail)[:, None]
    reward = terminal & succ[:, None]
    # per-frame segment index (-1 after the last segment) and done labels
    f = jnp.arange(t_len)
    in_seg = (f[None, :, None] >= s.keyframe[:, None, :-1]) & (
        f[None, :, None] < s.keyframe[:, None, 1:]
    )
    in_seg = in_seg & (jnp.arange(seg.MAX_SEGMENTS)[None, None] < n[:, None, None])
    frame_segment = jnp.where(jnp.any(in_seg, -1), jnp.argmax(in_seg, -1), -1)
    trail = trailing[:, None] & (f[None] >= last_key[:, None]) & (f[None] < length[:, None])
    frame_segment = jnp.where(trail, n[:, None], frame_segment)
    seg_end = jnp.take_along_axis(
        jnp.concatenate([s.keyframe[:, 1:], s.end[:, None]], 1), jnp.maximum(frame_segment, 0), 1
    )
    seg_end = jnp.where(trail, length[:, None], seg_end)
    done_label = (frame_segment >= 0) & ~trail & (f[None] >= seg_end - cfg.done_window)
    return {
        "length": length,
        "success": succ,
        "failure": fail,
        "n_edges": n,
        "segment_overflow": s.overflow,
        "plan_recovered": seg.recovers_plan(s, plans, plan_lens),
        "keyframe": s.keyframe,
        "node_frame": node_frame,
        "n_nodes": n_nodes,
        "node_tokens": node_tokens.astype(jnp.int16),  # VOCAB_SIZE fits: half the bytes
        "n_tuples": n_tuples,
        "edge": edge,
        "edge_tokens": edge_tokens.astype(jnp.int16),
        "next_node": next_node,
        "terminal": terminal,
        "reward": reward,
        "frame_segment": frame_segment,
        "frame_done": done_label,
    }


def episodes_from_rollout(
    task, traj, outcome, meta: dict, cfg: DatasetConfig = DatasetConfig()
) -> EpisodeRecord:
    """An episode record from `collect.rollout(..., record=True)`.

    meta: per-episode int arrays [B] config_id, profile_id, path_id and plan [B, K, 3],
    plan_len [B] (what the rollout was given). Frames are cut to each episode's length.
    """
    for key in ("config_id", "profile_id", "path_id", "plan", "plan_len"):
        if key not in meta:
            raise ValueError(f"episode meta lacks {key!r}")
    c = _chains(
        task,
        traj.obs,
        traj.action,
        traj.done,
        traj.success,
        traj.failure,
        traj.edge,
        jnp.asarray(meta["plan"]),
        jnp.asarray(meta["plan_len"]),
        cfg,
    )
    c = jax.tree.map(np.asarray, c)
    keep = np.arange(traj.obs.shape[1])[None, :] < c["length"][:, None]
    frames = Frames(
        obs=np.asarray(traj.obs)[keep],
        action=np.asarray(traj.action)[keep],
        segment=c.pop("frame_segment")[keep].astype(np.int16),
        done_label=c.pop("frame_done")[keep],
    )
    episodes = Episodes(
        **c,
        cause=np.asarray(outcome.cause, np.int8),
        failure_cause=np.asarray(outcome.failure_cause),
        instruction=text.instructions(task)[np.asarray(meta["config_id"])],
        config_id=np.asarray(meta["config_id"], np.int32),
        profile_id=np.asarray(meta["profile_id"], np.int32),
        path_id=np.asarray(meta["path_id"], np.int32),
        plan=np.asarray(meta["plan"], np.int32),
        plan_len=np.asarray(meta["plan_len"], np.int32),
    )
    return EpisodeRecord(episodes, frames)


def concatenate(records: list[EpisodeRecord]) -> EpisodeRecord:
    """One record of several (episodes in order)."""
    if not records:
        raise ValueError("no records to concatenate")
    return jax.tree.map(lambda *parts: np.concatenate(parts), *records)


def take_episodes(record: EpisodeRecord, episodes) -> EpisodeRecord:
    """The record of some of its episodes (indices, in the given order)."""
    episodes = np.asarray(episodes, np.int64)
    starts, length = frame_start(record), record.episodes.length
    rows = np.concatenate(
        [np.arange(starts[e], starts[e] + length[e]) for e in episodes] or [np.zeros(0, np.int64)]
    )
    return EpisodeRecord(
        episodes=jax.tree.map(lambda v: v[episodes], record.episodes),
        frames=jax.tree.map(lambda v: v[rows], record.frames),
    )


def frame_start(record: EpisodeRecord) -> np.ndarray:
    """int64[E]: each episode's first row in the frame arrays."""
    length = record.episodes.length.astype(np.int64)
    return np.concatenate([[0], np.cumsum(length)[:-1]])


# ----------------------------------------------------------------------------- storage

_SHARD_KEYS = ("file", "episodes", "frames", "bytes", "sha256")
_MANIFEST_KEYS = ("task", "vocabulary", "complete", "episodes", "frames", "shards", "info")
_PARTS = {"episodes": Episodes, "frames": Frames}  # EpisodeRecord's fields and their types


def named_arrays(record: EpisodeRecord) -> dict[str, np.ndarray]:
    """The record's arrays by the names a shard stores them under: "episodes/length", ...,
    "frames/obs", ... (in field order)."""
    return {
        f"{part}/{f.name}": getattr(getattr(record, part), f.name)
        for part, cls in _PARTS.items()
        for f in dataclasses.fields(cls)
    }


def _shard_bytes(record: EpisodeRecord) -> bytes:
    buf = _io.BytesIO()
    np.savez(buf, **named_arrays(record))
    return buf.getvalue()


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def check_target(
    root,
    task: str,
    overwrite: bool = False,
    append: bool = False,
    paths=None,
    flags: tuple[str, str] = ("overwrite=True", "append=True"),
) -> dict | None:
    """Checks that a dataset may be written to `root`; returns the manifest it appends to.

    A directory holding a dataset (a manifest) is refused unless `overwrite` (replaced
    once the new set is complete) or `append` (same schema, vocabulary, task and, given
    `paths`, the same path list, since shards store path ids into it). A file, or a
    non-empty directory that holds no dataset, is always refused: nothing but a dataset
    is ever replaced. flags: how the caller spells the two options, for the messages.
    """
    root = Path(root)
    if overwrite and append:
        raise DatasetError(f"{root}: {flags[0]} and {flags[1]} exclude each other")
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root}: is a file, not a dataset directory")
    if not root.exists():
        above = next(p for p in (root, *root.parents) if p.exists())
        if not above.is_dir():
            raise DatasetError(f"{root}: cannot be created ({above} is a file)")
        if not os.access(above, os.W_OK | os.X_OK):
            raise DatasetError(f"{root}: cannot be created ({above} is not writable)")
        return None
    if not (root / MANIFEST).exists():
        if any(root.iterdir()):
            raise DatasetError(
                f"{root}: not empty and holds no dataset ({MANIFEST}); choose a new or "
                "empty directory"
            )
        return None
    if (append or overwrite) and (foreign := _foreign_entries(root)):
        shown = ", ".join(foreign[:4]) + (
            f" and {len(foreign) - 4} more" if len(foreign) > 4 else ""
        )
        raise DatasetError(
            f"{root}: also holds {shown}, not part of its dataset; "
            f"{flags[1] if append else flags[0]} swaps the whole directory for a new one and "
            "would delete them: move them out first"
        )
    if append:
        manifest = read_manifest(root)
        if manifest["task"] != task:
            raise DatasetError(
                f"{root}: holds a {manifest['task']} dataset; cannot append {task} episodes"
            )
        old = manifest["info"].get("paths")
        if paths is not None and old is not None and list(old) != list(paths):
            raise DatasetError(
                f"{root}: its episodes index paths {old}; this collection's paths are "
                f"{list(paths)} (select the same configurations to append)"
            )
        return manifest
    if not overwrite:
        try:
            what = read_manifest(root)
            what = f"{what['episodes']} {what['task']} episodes"
        except DatasetError:
            what = "an unreadable dataset"
        raise DatasetError(
            f"{root}: already holds a dataset ({what}); {flags[0]} replaces it, "
            f"{flags[1]} adds to it"
        )
    if not os.access(root.parent, os.W_OK | os.X_OK):
        raise DatasetError(f"{root}: cannot be replaced ({root.parent} is not writable)")
    return None


class DatasetWriter:
    """Writes a dataset directory shard by shard; the manifest follows every shard.

    info: JSON-able facts kept in the manifest (task configuration names, path names,
    how it was collected). Use as a context manager or call `close()` to mark it complete.

    A new dataset is written in place, so an interrupted one is a loadable incomplete set
    of whole shards. `overwrite` writes the new set in a sibling directory (`staging`)
    and swaps it in only when complete: until then the old set loads as before, and an
    interrupted overwrite leaves the old set and the new incomplete one beside it.
    `append` (`check_target`) stages the same way, starting from hard links to the old
    shards and continuing their numbering, so an interrupted append leaves the old set
    complete too. A writer holds a lock on its directory from construction to `close` or
    `abandon` (or its collection), so a second writer of it is refused.
    """

    def __init__(
        self,
        root,
        task: str,
        info: dict | None = None,
        overwrite: bool = False,
        append: bool = False,
        paths=None,
    ):
        task_module(task)
        self.root = Path(root)
        info = dict(info or {})
        self.staging = None
        # released by close or abandon, or when the writer is collected
        self._unlock = weakref.finalize(self, _release_lock, _take_lock(self.root))
        try:
            old = check_target(self.root, task, overwrite, append, paths or info.get("paths"))
            if (self.root / MANIFEST).exists():  # overwrite or append: stage beside, swap on close
                stamp = f"{datetime.datetime.now():%Y%m%d-%H%M%S}-{os.getpid()}-"
                where = self.root.absolute()
                self.staging = Path(
                    tempfile.mkdtemp(prefix=f"{where.name}.new-{stamp}", dir=where.parent)
                )
                # mkdtemp makes it 0700: the root's own mode (a group's setgid bit too)
                os.chmod(self.staging, stat.S_IMODE(os.stat(self.root).st_mode))
            self._begin(old, task, info)
        except BaseException:
            if self.staging is not None:
                shutil.rmtree(self.staging, ignore_errors=True)
            self._unlock()
            raise

    def _begin(self, old: dict | None, task: str, info: dict) -> None:
        self.dir = self.staging or self.root
        self._made_dir = not self.dir.exists()
        self.dir.mkdir(parents=True, exist_ok=True)
        self.leftover = None  # the previous set, swapped out by close and not yet removed
        if old is not None:
            self.manifest = old
            self.manifest["complete"] = False
            merged = list(old["info"].get("configs", []))
            merged += [c for c in info.get("configs", []) if c not in merged]
            if merged:
                self.manifest["info"]["configs"] = merged
            self.manifest.setdefault("appended", []).append({"created": _now(), "info": info})
            for entry in old["shards"]:  # shards are never rewritten in place: links are safe
                _link_or_copy(self.root / entry["file"], self.dir / entry["file"])
            io.atomic_write_json(self.dir / MANIFEST, self.manifest)
        else:
            self.manifest = {
                "schema_version": SCHEMA_VERSION,
                "task": task,
                "vocabulary": text.vocabulary_digest(),
                "created": _now(),
                "complete": False,
                "episodes": 0,
                "frames": 0,
                "shards": [],
                "info": info,
            }
        taken = [_shard_index(s["file"]) for s in self.manifest["shards"]]
        self._next = max([i for i in taken if i is not None], default=-1) + 1
        self.added = 0  # shards this writer wrote

    def add(self, record: EpisodeRecord) -> None:
        name = f"shard-{self._next:05d}.npz"
        self._next += 1
        data = _shard_bytes(record)
        digest = io.sha256(data)
        for listed in self.manifest["shards"]:
            if listed.get("sha256") == digest:  # an append with the same key and schedule
                raise DatasetError(
                    f"{self.dir}: the new shard repeats {listed['file']} byte for byte (the "
                    "same episodes: collected with the same key?); not written"
                )
        io.atomic_write_bytes(self.dir / name, data)
        e, f = len(record.episodes.length), len(record.frames.obs)
        entry = {"file": name, "episodes": e, "frames": f, "bytes": len(data)}
        manifest = {
            **self.manifest,
            "shards": [*self.manifest["shards"], {**entry, "sha256": digest}],
            "episodes": self.manifest["episodes"] + e,
            "frames": self.manifest["frames"] + f,
        }
        # the manifest in memory is the one on disk: a shard counts once it is listed there
        io.atomic_write_json(self.dir / MANIFEST, manifest)
        self.manifest = manifest
        self.added += 1

    def close(self) -> None:
        """Marks the dataset complete (and swaps it in for the one it replaces). A writer
        given no episodes refuses: an empty set would replace a dataset with nothing."""
        if not self.manifest["shards"]:
            self.abandon()
            raise DatasetError(f"no episodes to write: {self.on_disk()}")
        try:
            self._complete()
        finally:  # done, or stopped: either way this writer writes no more
            self._unlock()

    def _complete(self) -> None:
        complete = {**self.manifest, "complete": True}
        io.atomic_write_json(self.dir / MANIFEST, complete)
        self.manifest = complete
        if self.staging is None:
            return
        new = _inode(self.staging)
        try:
            io.exchange(self.staging, self.root)  # the old set now sits at the staging path
        finally:  # the swap is one step; what interrupted it may have come after it
            if _inode(self.root) == new:
                self.leftover, self.staging, self.dir = self.staging, None, self.root
        try:
            shutil.rmtree(self.leftover)
        except OSError as e:  # the new set is in place and complete: say so, do not fail
            warnings.warn(f"the previous dataset is left at {self.leftover}: {e}", stacklevel=3)
        else:
            self.leftover = None

    def abandon(self) -> None:
        """After a failure: removes what this writer made and added nothing to (a staging
        directory, or a new dataset's empty directory); shards written stay."""
        try:
            if self.added:
                return
            if self.staging is not None:
                shutil.rmtree(self.staging)
                self.staging = None
            elif self._made_dir and not self.manifest["complete"]:
                with contextlib.suppress(OSError):  # not empty: someone else wrote there
                    self.dir.rmdir()
        finally:
            self._unlock()

    def on_disk(self) -> str:
        """Where the datasets stand, in a sentence (for a collection that stopped early)."""
        m, root = self.manifest, self.root
        shards = f"{len(m['shards'])} whole shard(s), {m['episodes']} episodes"
        if m["complete"]:
            where = f"{self.dir} holds the complete new dataset ({shards})"
            if self.staging is not None:
                return f"{where}; {root} still holds the previous one"
            if self.leftover is not None:
                return f"{where}; the previous one is left at {self.leftover}"
            return where
        if self.staging is not None:
            return (
                f"{self.staging} keeps {shards} (manifest complete: false); "
                f"{root} still holds the previous dataset"
            )
        if self.dir != root:  # the staging directory was removed (abandon)
            return f"{root} still holds the previous dataset, unchanged"
        if not m["shards"]:
            return f"no shard was written to {root}"
        return f"{root} keeps {shards} (manifest complete: false)"

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None:
            self.close()
        else:
            self.abandon()


def _take_lock(root: Path) -> int | None:
    """An exclusive lock on writing `root`, held until the writer ends (or its process
    dies): flock on a hidden file beside it, kept there (removing a lock file races with
    its next taker). Two writers of one directory would overwrite each other's shards and
    manifests. None where no lock file can be made."""
    try:
        import fcntl
    except ImportError:  # not a POSIX system
        return None
    path = root.absolute().with_name(f".{root.name}.lock")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)  # a first collection's new parents
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:  # check_target says why the directory cannot be written
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise DatasetError(
            f"{root}: another writer is writing it (it holds {path}); let it finish or "
            "choose another directory"
        ) from None
    return fd


def _release_lock(fd: int | None) -> None:
    if fd is not None:
        os.close(fd)  # closing the descriptor releases its flock


def _inode(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _foreign_entries(root: Path) -> list[str]:
    """Entries of a dataset directory that no writer made: not the manifest, a shard
    (listed or orphaned by an interruption) or an atomic write's temporary file."""
    ours = lambda name: (
        name == MANIFEST
        or (name.endswith(".npz") and _shard_index(name) is not None)
        or io.is_temporary(name)
    )
    return sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir() if not ours(p.name))


def _shard_index(name: str) -> int | None:
    stem = Path(name).stem
    return int(stem[6:]) if stem.startswith("shard-") and stem[6:].isdigit() else None


def write(
    root,
    task: str,
    record: EpisodeRecord,
    info: dict | None = None,
    shard_episodes: int = 4096,
    overwrite: bool = True,
):
    """Writes a whole record as a complete dataset (shards of shard_episodes episodes);
    a dataset already at `root` is replaced once the new one is complete."""
    with DatasetWriter(root, task, info, overwrite=overwrite) as w:
        n = len(record.episodes.length)
        for lo in range(0, n, shard_episodes):
            w.add(take_episodes(record, np.arange(lo, min(lo + shard_episodes, n))))


@dataclasses.dataclass(frozen=True)
class Dataset:
    root: Path
    manifest: dict
    record: EpisodeRecord

    @property
    def task(self):
        return task_module(self.manifest["task"])

    @property
    def episodes(self) -> Episodes:
        return self.record.episodes

    @property
    def frames(self) -> Frames:
        return self.record.frames

    @property
    def shard_hashes(self) -> list[str]:
        """The shards' sha256, in order: what names this collection's contents."""
        return [shard["sha256"] for shard in self.manifest["shards"]]

    def __len__(self) -> int:
        return len(self.episodes.length)


def read_manifest(root) -> dict:
    """The manifest of a dataset directory, checked for schema, vocabulary, task and keys."""
    path = Path(root) / MANIFEST
    if not path.exists():
        raise DatasetError(f"{root}: no {MANIFEST} (not a dataset, or nothing finished writing)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    except OSError as e:
        raise DatasetError(f"{path}: unreadable ({e.strerror})") from e
    if not isinstance(manifest, dict):
        raise DatasetError(f"{path}: a JSON {type(manifest).__name__}, expected an object")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(
            f"{path}: schema version {version!r}; this vinejax reads version {SCHEMA_VERSION}"
        )
    missing = [k for k in _MANIFEST_KEYS if k not in manifest]
    if missing:
        raise DatasetError(
            f"{path}: lacks {', '.join(map(repr, missing))} (schema {SCHEMA_VERSION} has "
            f"{', '.join(_MANIFEST_KEYS)})"
        )
    if manifest.get("vocabulary") != text.vocabulary_digest():
        raise DatasetError(
            f"{path}: tokens were written with another vocabulary "
            f"({manifest.get('vocabulary')!r}, this vinejax: {text.vocabulary_digest()!r})"
        )
    if manifest["task"] not in registry.names():
        known = ", ".join(registry.names())
        raise DatasetError(f"{path}: unknown task {manifest['task']!r}; known: {known}")
    for key, kind in (("complete", bool), ("shards", list), ("info", dict)):
        if not isinstance(manifest[key], kind):
            raise DatasetError(
                f"{path}: {key!r} is {manifest[key]!r}, expected a JSON {kind.__name__}"
            )
    for i, entry in enumerate(manifest["shards"]):
        lacks = [k for k in _SHARD_KEYS if k not in entry] if isinstance(entry, dict) else None
        if lacks is None or lacks:
            raise DatasetError(
                f"{path}: shard entry {i} lacks {', '.join(map(repr, lacks or _SHARD_KEYS))}"
            )
        if Path(str(entry["file"])).name != entry["file"] or entry["file"].startswith("."):
            raise DatasetError(f"{path}: shard entry {i} names {entry['file']!r}, not a shard file")
        for key in ("episodes", "frames", "bytes"):
            value = entry[key]
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise DatasetError(
                    f"{path}: shard entry {i} ({entry['file']}) has {key} {value!r}, "
                    "expected an int >= 0"
                )
    for key in ("episodes", "frames"):
        total = sum(s[key] for s in manifest["shards"])
        if total != manifest[key]:
            raise DatasetError(f"{path}: says {manifest[key]!r} {key}, its shards hold {total}")
    return manifest


def _read_shard(root: Path, entry: dict) -> EpisodeRecord:
    path = root / entry["file"]
    if not path.exists():
        raise DatasetError(f"{path}: shard listed in the manifest is missing")
    data = path.read_bytes()
    if len(data) != entry["bytes"]:
        raise DatasetError(
            f"{path}: corrupt: {len(data)} bytes, the manifest says {entry['bytes']}"
        )
    digest = io.sha256(data)
    if digest != entry["sha256"]:
        raise DatasetError(
            f"{path}: corrupt: sha256 {digest} differs from the manifest's {entry['sha256']} "
            f"(the size, {len(data)} bytes, matches)"
        )
    try:
        with np.load(_io.BytesIO(data)) as z:
            flat = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, a truncated member, pickled objects, ...
        raise DatasetError(f"{path}: not a readable .npz archive ({type(e).__name__}: {e})") from e
    parts = {part: {} for part in _PARTS}
    for key, value in flat.items():
        part, _, name = key.partition("/")
        if part not in parts or not name:
            raise DatasetError(f"{path}: array {key!r} is neither episodes/... nor frames/...")
        parts[part][name] = value
    for part, cls in _PARTS.items():
        names = [f.name for f in dataclasses.fields(cls)]
        for name in names:
            if name not in parts[part]:
                raise DatasetError(f"{path}: lacks the array {part}/{name}")
        for name in parts[part]:
            if name not in names:
                raise DatasetError(
                    f"{path}: array {part}/{name} is not in schema {SCHEMA_VERSION} (its {part} "
                    f"arrays: {', '.join(names)})"
                )
    record = EpisodeRecord(**{part: cls(**parts[part]) for part, cls in _PARTS.items()})
    e, f = len(record.episodes.length), len(record.frames.obs)
    if (e, f) != (entry["episodes"], entry["frames"]):
        raise DatasetError(
            f"{path}: {e} episodes / {f} frames, manifest says {entry['episodes']} / {entry['frames']}"
        )
    return record


def load(root, allow_incomplete: bool = False) -> Dataset:
    """Reads and verifies a dataset directory (schema, vocabulary, shard hashes and counts)."""
    root = Path(root)
    manifest = read_manifest(root)
    if not manifest["complete"] and not allow_incomplete:
        raise DatasetError(
            f"{root}: collection did not finish ({manifest['episodes']} episodes in "
            f"{len(manifest['shards'])} whole shards; allow_incomplete=True loads them)"
        )
    if not manifest["shards"]:
        raise DatasetError(f"{root}: no shards")
    record = concatenate([_read_shard(root, s) for s in manifest["shards"]])
    return Dataset(root=root, manifest=manifest, record=record)


# ----------------------------------------------------------------------------- splits


def split(n_episodes: int, val_fraction: float, key: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) episode indices: a random split by episode, at least one of each."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction {val_fraction} must lie in (0, 1)")
    if n_episodes < 2:
        raise ValueError(f"cannot split {n_episodes} episode(s)")
    perm = np.asarray(jax.random.permutation(key, n_episodes))
    n_val = min(max(1, round(val_fraction * n_episodes)), n_episodes - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


# ----------------------------------------------------------------------------- D_sys2

# Tables keep per-episode arrays whole (E: every episode of the dataset, so rows index
# episodes by their dataset index) and add one row per sample (N); batches gather B rows.


@pytree_dataclass
class Sys2Table:
    """Device arrays of D_sys2: one row per (episode, k) tuple."""

    episode: jax.Array  # int32[N] episode of the row
    k: jax.Array  # int32[N] its tuple index
    node_tokens: jax.Array  # int32[E, MAX_NODES, NODE_LEN]
    edge_tokens: jax.Array  # int32[E, MAX_TUPLES, EDGE_LEN]
    next_node: jax.Array  # int32[E, MAX_TUPLES] node index of n_k+1
    terminal: jax.Array  # bool[E, MAX_TUPLES]
    reward: jax.Array  # float32[E, MAX_TUPLES]
    instruction: jax.Array  # int32[E, INSTR_LEN]
    s0: jax.Array  # float32[E, OBS_DIM] the episode's first observation


@pytree_dataclass
class Sys2Batch:
    """D_sys2 tuples (n_k, e_k, n_k+1, history, l, s0, r_k, terminal). History: the
    episode's whole chain with k; only nodes 0..k and edges 0..k-1 precede n_k."""

    node: jax.Array  # int32[B, NODE_LEN] tokens of n_k
    edge: jax.Array  # int32[B, EDGE_LEN] tokens of e_k
    next_node: jax.Array  # int32[B, NODE_LEN] tokens of n_k+1
    nodes: jax.Array  # int32[B, MAX_NODES, NODE_LEN] the episode's nodes
    edges: jax.Array  # int32[B, MAX_TUPLES, EDGE_LEN] the episode's edges
    k: jax.Array  # int32[B]
    instruction: jax.Array  # int32[B, INSTR_LEN] tokens of l
    s0: jax.Array  # float32[B, OBS_DIM]
    reward: jax.Array  # float32[B] r_k
    terminal: jax.Array  # bool[B]


def sys2_table(ds: Dataset, episodes: np.ndarray | None = None) -> Sys2Table:
    """The D_sys2 table of the episodes (default: all)."""
    ep = ds.episodes
    idx = np.arange(len(ds)) if episodes is None else np.asarray(episodes)
    k = np.arange(MAX_TUPLES)
    ok = k[None] < ep.n_tuples[idx, None]
    rows_e, rows_k = np.nonzero(ok)
    starts = frame_start(ds.record)
    return Sys2Table(
        episode=jnp.asarray(idx[rows_e], jnp.int32),
        k=jnp.asarray(rows_k, jnp.int32),
        node_tokens=jnp.asarray(ep.node_tokens, jnp.int32),
        edge_tokens=jnp.asarray(ep.edge_tokens, jnp.int32),
        next_node=jnp.asarray(ep.next_node, jnp.int32),
        terminal=jnp.asarray(ep.terminal),
        reward=jnp.asarray(ep.reward, jnp.float32),
        instruction=jnp.asarray(ep.instruction, jnp.int32),
        s0=jnp.asarray(ds.frames.obs[starts]),
    )


@jax.jit
def sys2_batch(table: Sys2Table, rows: jax.Array) -> Sys2Batch:
    """The D_sys2 batch of row indices int32[B] of the table."""
    e, k = table.episode[rows], table.k[rows]
    return Sys2Batch(
        node=table.node_tokens[e, k],
        edge=table.edge_tokens[e, k],
        next_node=table.node_tokens[e, table.next_node[e, k]],
        nodes=table.node_tokens[e],
        edges=table.edge_tokens[e],
        k=k,
        instruction=table.instruction[e],
        s0=table.s0[e],
        reward=table.reward[e, k],
        terminal=table.terminal[e, k],
    )


# ----------------------------------------------------------------------------- D_sys1


@pytree_dataclass
class Sys1Table:
    """Device arrays of D_sys1: one row per frame of a completed segment (F: every frame of
    the dataset, so rows index frames by their dataset index)."""

    frame: jax.Array  # int32[N] frame of the row
    episode: jax.Array  # int32[F] episode of each frame
    segment: jax.Array  # int32[F] segment k of each frame (-1 outside)
    segment_end: jax.Array  # int32[F] first frame after its segment
    obs: jax.Array  # float32[F, OBS_DIM]
    action: jax.Array  # float32[F, 7]
    done_label: jax.Array  # bool[F]
    instruction: jax.Array  # int32[E, INSTR_LEN]
    edge_tokens: jax.Array  # int32[E, MAX_TUPLES, EDGE_LEN]
    node_tokens: jax.Array  # int32[E, MAX_NODES, NODE_LEN]
    chunk: int = static_field()  # H: actions per sample (a compile-time size of the batch)


@pytree_dataclass
class Sys1Batch:
    """D_sys1 samples (s_t, A_t, l, e_k, n_k+1, done)."""

    state: jax.Array  # float32[B, OBS_DIM] s_t
    actions: jax.Array  # float32[B, H, 7] A_t, padded past the segment end with its last action
    action_valid: jax.Array  # bool[B, H] the real actions of A_t
    instruction: jax.Array  # int32[B, INSTR_LEN] tokens of l
    edge: jax.Array  # int32[B, EDGE_LEN] tokens of e_k, the segment's edge
    next_node: jax.Array  # int32[B, NODE_LEN] tokens of n_k+1, where e_k leads
    done: jax.Array  # bool[B] done label of s_t


def sys1_table(
    ds: Dataset,
    episodes: np.ndarray | None = None,
    successful_only: bool = True,
    cfg: DatasetConfig = DatasetConfig(),
) -> Sys1Table:
    """The D_sys1 table of the episodes (default: all; only the successful ones by default,
    as the paper trains System 1)."""
    ep, fr = ds.episodes, ds.frames
    idx = np.arange(len(ds)) if episodes is None else np.asarray(episodes)
    chosen = np.zeros(len(ds), bool)
    chosen[idx] = True
    if successful_only:
        chosen &= ep.success
    episode_of = np.repeat(np.arange(len(ds)), ep.length)
    segment = fr.segment.astype(np.int64)
    completed = (segment >= 0) & (segment < ep.n_edges[episode_of])
    rows = np.nonzero(chosen[episode_of] & completed)[0]
    starts = frame_start(ds.record)
    # segment end (exclusive) per frame, for chunks that stop at the segment
    key = ep.keyframe[episode_of, np.maximum(segment, 0) + 1] + starts[episode_of]
    return Sys1Table(
        frame=jnp.asarray(rows, jnp.int32),
        episode=jnp.asarray(episode_of, jnp.int32),
        segment=jnp.asarray(segment, jnp.int32),
        segment_end=jnp.asarray(key, jnp.int32),
        obs=jnp.asarray(fr.obs),
        action=jnp.asarray(fr.action),
        done_label=jnp.asarray(fr.done_label),
        instruction=jnp.asarray(ep.instruction, jnp.int32),
        edge_tokens=jnp.asarray(ep.edge_tokens, jnp.int32),
        node_tokens=jnp.asarray(ep.node_tokens, jnp.int32),
        chunk=cfg.chunk,
    )


@jax.jit
def sys1_batch(table: Sys1Table, rows: jax.Array) -> Sys1Batch:
    """The D_sys1 batch of row indices int32[B] of the table."""
    f = table.frame[rows]
    e, k = table.episode[f], table.segment[f]
    end = table.segment_end[f][:, None]
    t = f[:, None] + jnp.arange(table.chunk)[None]
    return Sys1Batch(
        state=table.obs[f],
        actions=table.action[jnp.minimum(t, end - 1)],  # pad with the segment's last action
        action_valid=t < end,
        instruction=table.instruction[e],
        edge=table.edge_tokens[e, k],
        next_node=table.node_tokens[e, k + 1],
        done=table.done_label[f],
    )


# ----------------------------------------------------------------------------- batching


def batches(n_rows: int, batch_size: int, key: jax.Array, epochs: int = 1):
    """Shuffled fixed-size row-index batches int32[batch_size] (the last partial one of
    each epoch is dropped, so every batch has the same shape: one compile)."""
    if batch_size > n_rows:
        raise ValueError(f"batch size {batch_size} exceeds the {n_rows} rows")
    for epoch in range(epochs):
        perm = jax.random.permutation(jax.random.fold_in(key, epoch), n_rows)
        for lo in range(0, n_rows - batch_size + 1, batch_size):
            yield perm[lo : lo + batch_size]


def normalisation_stats(ds: Dataset) -> dict:
    """Mean, std (floored), min, max of states and actions over all frames."""
    out = {}
    for name, values in (("obs", ds.frames.obs), ("action", ds.frames.action)):
        x = values.astype(np.float64)
        out[name] = {
            "mean": x.mean(0).astype(np.float32),
            "std": np.maximum(x.std(0), 1e-6).astype(np.float32),
            "min": x.min(0).astype(np.float32),
            "max": x.max(0).astype(np.float32),
        }
    return out


def edge_text(record: EpisodeRecord, e: int, k: int) -> str:
    """Words of edge k of episode e (empty for no edge)."""
    tokens = record.episodes.edge_tokens[e, k]
    return text.to_words(tokens[tokens != text.PAD]) if np.any(tokens != text.PAD) else ""
