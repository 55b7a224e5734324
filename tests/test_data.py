"""Demonstrations -> datasets: schedules, segmentation, D_sys2 / D_sys1, storage, LeRobot export.

One tiny collection per task (a few episodes on the C engine, shared by the module) feeds
the tests that need physics; storage and batching tests also run on it. That the engines
agree on these sets is tests/test_engines_*.py's business.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import threading
from io import StringIO
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vinejax.data import collect, datasets, lerobot, pipeline, report, segment
from vinejax.data import operators as ops
from vinejax.envs import drawer, plug
from vinejax.scene import graph, text
from vinejax.types import replace

pytestmark = pytest.mark.timeout(1500)

# the smallest schedules that still cover every edge verb and both outcomes
TINY = {
    plug.NAME: (plug, 2, ("seen/A/2s",)),
    drawer.NAME: (drawer, 3, ("seen/A/box/spam",)),
}


def collect_tiny(task, schedule, out, progress=None, lanes: int = 1, batch_size=None) -> dict:
    """The schedule on the C engine (default: in one batch), one thread, nominal hidden
    variation."""
    return pipeline.collect_dataset(
        task,
        schedule,
        out,
        jax.random.key(0),
        batch_size=batch_size or len(schedule),
        params=task.make_params(engine="c", threads=1, hidden=task.NOMINAL_HIDDEN),
        progress=progress,
        lanes=lanes,
    )


@pytest.fixture(scope="module", params=[plug.NAME, drawer.NAME])
def collected(request, tmp_path_factory):
    task, n, configs = TINY[request.param]
    schedule = collect.balanced_schedule(task, n, configs)
    root = tmp_path_factory.mktemp(task.NAME)
    timing = collect_tiny(task, schedule, root / "data")
    return task, schedule, datasets.load(root / "data"), timing


# ----------------------------------------------------------------------------- schedules


def test_schedules_are_balanced_over_every_path():
    s = collect.balanced_schedule(plug, 450)
    assert len(s.paths) == 10  # 6 orders on 3 sockets, 2 x 2 on the 2-socket strips
    counts = np.bincount(s.path_ids, minlength=len(s.paths))
    assert counts.min() == counts.max() == 45
    for p in range(len(s.paths)):  # each path sees all its configurations and profiles
        path = collect.task_paths(plug)[p]
        assert set(s.config_ids[s.path_ids == p]) == set(path.config_ids)
        assert set(s.profile_ids[s.path_ids == p]) == set(range(len(ops.PROFILE_NAMES)))
    d = collect.balanced_schedule(drawer, 240)
    assert sorted(d.paths) == sorted(f"{x}/{y}" for x in ("box", "can") for y in drawer.STRATEGIES)
    assert np.bincount(d.path_ids).tolist() == [40] * 6


@pytest.mark.parametrize("per_path", [1, 3, 8, 24])
def test_a_path_is_spread_over_its_configurations_and_profiles_at_any_n(per_path):
    """Within a path, configurations and profiles are within one episode of even at any n,
    and C x P episodes of the path see every (configuration, profile) pair."""
    paths = collect.task_paths(plug)
    s = collect.balanced_schedule(plug, per_path * len(paths))
    n_prof = len(ops.PROFILE_NAMES)
    for p, path in enumerate(paths):
        hit = s.path_ids == p
        configs = np.array([path.config_ids.index(c) for c in s.config_ids[hit]])
        for ids, k in ((configs, len(path.config_ids)), (s.profile_ids[hit], n_prof)):
            counts = np.bincount(ids, minlength=k)
            assert counts.max() - counts.min() <= 1, (path.name, counts)
        if per_path >= len(path.config_ids) * n_prof:
            pairs = set(zip(configs, s.profile_ids[hit]))
            assert len(pairs) == len(path.config_ids) * n_prof


def test_schedule_names_an_unknown_configuration():
    with pytest.raises(ValueError, match="seen/Z/2s"):
        collect.balanced_schedule(plug, 4, ["seen/Z/2s"])


# ----------------------------------------------------------------------------- segmentation


def test_segmentation_recovers_the_commanded_edges(collected):
    task, schedule, ds, _ = collected
    ep = ds.episodes
    ok = ep.success
    assert ok.any(), f"no successful {task.NAME} episode in the tiny set"
    assert ep.plan_recovered[ok].mean() >= 0.99
    # keyframes are increasing and inside the episode
    for e in range(len(ds)):
        n = ep.n_edges[e]
        keys = ep.keyframe[e, : n + 1]
        assert np.all(np.diff(keys) > 0), keys
        assert keys[-1] <= ep.length[e]


def test_no_failed_chain_ends_with_a_repeated_edge(collected):
    task, _, ds, _ = collected
    ep = ds.episodes
    failed = np.flatnonzero(ep.failure)
    assert failed.size, f"no failed {task.NAME} episode in the tiny set"
    for e in failed:
        n = int(ep.n_tuples[e])
        if n >= 2:
            assert not np.array_equal(ep.edge[e, n - 1], ep.edge[e, n - 2]), ep.edge[e]


def test_segment_rejects_a_batch_without_vmap():
    obs = jnp.zeros((2, 5, plug.OBS_DIM))
    with pytest.raises(ValueError, match="one episode"):
        segment.segment(
            plug, obs, jnp.zeros((2, 5, 7)), jnp.zeros((2, 5), bool), jnp.zeros(2, bool)
        )


def test_frames_carry_their_segment_and_done_labels(collected):
    _, _, ds, _ = collected
    ep, fr = ds.episodes, ds.frames
    starts = datasets.frame_start(ds.record)
    for e in range(len(ds)):
        rows = slice(starts[e], starts[e] + ep.length[e])
        segs, done = fr.segment[rows], fr.done_label[rows]
        for k in range(ep.n_edges[e]):
            lo, hi = ep.keyframe[e, k], ep.keyframe[e, k + 1]
            assert np.all(segs[lo:hi] == k)
            assert done[hi - 1] and not done[lo]


# ----------------------------------------------------------------------------- nodes and tuples


_phi = jax.jit(graph.phi, static_argnums=0)


def test_every_node_round_trips_through_text(collected):
    """phi -> serialise -> parse is the identity on every node of the dataset."""
    task, _, ds, _ = collected
    ep = ds.episodes
    starts = datasets.frame_start(ds.record)
    for e in range(len(ds)):
        for k in range(ep.n_nodes[e]):
            tokens = ep.node_tokens[e, k]
            node = text.parse_node(tokens)
            np.testing.assert_array_equal(np.asarray(text.serialise_node(node)), tokens)
            frame = ep.node_frame[e, k]
            if frame < ep.length[e]:  # (the final state after the last action is not stored)
                assert graph.equal(node, _phi(task, jnp.asarray(ds.frames.obs[starts[e] + frame])))
        for k in range(ep.n_tuples[e]):
            node = text.parse_node(ep.node_tokens[e, k])
            edge = text.parse_edge(ep.edge_tokens[e, k], task, node)
            np.testing.assert_array_equal(edge, ep.edge[e, k])


@functools.partial(jax.jit, static_argnames="task")
def _node_tokens(task, obs):
    return jax.vmap(lambda o: text.serialise_node(graph.phi(task, o)))(obs)


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_equal_states_give_equal_tokens(collected, data):
    task, _, ds, _ = collected
    frames = ds.frames.obs
    f, g = (data.draw(st.integers(0, len(frames) - 1)) for _ in range(2))
    a = _node_tokens(task, jnp.asarray(frames[[f, g]]))
    b = _node_tokens(task, jnp.asarray(frames[[g, f]]))  # batch mates do not matter
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[::-1])
    if np.array_equal(frames[f], frames[g]):
        np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(a[1]))


def test_stored_nodes_are_phi_of_their_keyframes(collected):
    task, _, ds, _ = collected
    ep = ds.episodes
    starts = datasets.frame_start(ds.record)
    for e in range(len(ds)):
        n = ep.n_nodes[e]
        # node frames index the episode's frames; the last may be the state after the last action
        rows = np.minimum(starts[e] + ep.node_frame[e, :n], starts[e] + ep.length[e] - 1)
        inside = ep.node_frame[e, :n] < ep.length[e]
        tokens = np.asarray(_node_tokens(task, jnp.asarray(ds.frames.obs[rows])))
        np.testing.assert_array_equal(tokens[inside], ep.node_tokens[e, :n][inside])


def test_tuples_end_in_done_or_failure(collected):
    _, _, ds, _ = collected
    ep = ds.episodes
    for e in range(len(ds)):
        n = ep.n_tuples[e]
        term, reward = ep.terminal[e, :n], ep.reward[e, :n]
        assert not term[:-1].any() and not reward[:-1].any()
        if ep.success[e]:
            assert term[-1] and reward[-1] == 1 and ep.edge[e, n - 1, 0] == text.DONE
            assert ep.next_node[e, n - 1] == n - 1  # <done> stays at n_K
        elif ep.failure[e]:
            assert term[-1] and reward[-1] == 0
        assert np.all(ep.edge[e, n:] == -1)


def test_sys2_and_sys1_batches_have_fixed_shapes(collected):
    _, _, ds, _ = collected
    t2 = datasets.sys2_table(ds)
    n2 = len(t2.episode)
    assert n2 == int(ds.episodes.n_tuples.sum())
    rows = next(datasets.batches(n2, min(4, n2), jax.random.key(0)))
    b = datasets.sys2_batch(t2, rows)
    assert b.node.shape == (len(rows), text.NODE_LEN)
    assert b.edge.shape == (len(rows), text.EDGE_LEN)
    assert b.nodes.shape == (len(rows), datasets.MAX_NODES, text.NODE_LEN)
    e, k = np.asarray(t2.episode)[rows], np.asarray(t2.k)[rows]
    np.testing.assert_array_equal(np.asarray(b.reward), ds.episodes.reward[e, k])
    np.testing.assert_array_equal(
        np.asarray(b.s0), ds.frames.obs[datasets.frame_start(ds.record)[e]]
    )

    t1 = datasets.sys1_table(ds, successful_only=False)
    n1 = len(t1.frame)
    rows = np.asarray(next(datasets.batches(n1, 8, jax.random.key(1))))
    b = datasets.sys1_batch(t1, jnp.asarray(rows))
    assert b.actions.shape == (8, datasets.DatasetConfig().chunk, 7)
    f = np.asarray(t1.frame)[rows]
    np.testing.assert_array_equal(np.asarray(b.state), ds.frames.obs[f])
    # a chunk never crosses its segment's end: padding repeats the segment's last action
    end = np.asarray(t1.segment_end)[f]
    for i in range(8):
        n_valid = int(np.asarray(b.action_valid[i]).sum())
        assert n_valid == min(datasets.DatasetConfig().chunk, end[i] - f[i])
        np.testing.assert_array_equal(
            np.asarray(b.actions[i, :n_valid]), ds.frames.action[f[i] : f[i] + n_valid]
        )
        assert np.all(np.asarray(b.actions[i, n_valid:]) == ds.frames.action[end[i] - 1])


def test_batches_are_records_that_pass_through_jit(collected):
    """Sys2Batch and Sys1Batch are pytrees: jit takes and returns them whole, every field
    with the shape and dtype its record declares; Sys1Table's chunk is static (H)."""
    _, _, ds, _ = collected
    t2, t1 = datasets.sys2_table(ds), datasets.sys1_table(ds, successful_only=False)
    b2 = datasets.sys2_batch(t2, jnp.arange(3) % len(t2.episode))
    b1 = datasets.sys1_batch(t1, jnp.arange(3) % len(t1.frame))
    h = datasets.DatasetConfig().chunk
    node, edge, instr = text.NODE_LEN, text.EDGE_LEN, text.INSTR_LEN
    obs = ds.frames.obs.shape[1]
    expected = {
        datasets.Sys2Batch: {
            "node": ((3, node), jnp.int32),
            "edge": ((3, edge), jnp.int32),
            "next_node": ((3, node), jnp.int32),
            "nodes": ((3, datasets.MAX_NODES, node), jnp.int32),
            "edges": ((3, datasets.MAX_TUPLES, edge), jnp.int32),
            "k": ((3,), jnp.int32),
            "instruction": ((3, instr), jnp.int32),
            "s0": ((3, obs), jnp.float32),
            "reward": ((3,), jnp.float32),
            "terminal": ((3,), jnp.bool_),
        },
        datasets.Sys1Batch: {
            "state": ((3, obs), jnp.float32),
            "actions": ((3, h, 7), jnp.float32),
            "action_valid": ((3, h), jnp.bool_),
            "instruction": ((3, instr), jnp.int32),
            "edge": ((3, edge), jnp.int32),
            "next_node": ((3, node), jnp.int32),
            "done": ((3,), jnp.bool_),
        },
    }
    for batch in (b2, b1):
        back = jax.jit(lambda b: b)(batch)
        assert type(back) is type(batch)
        fields = expected[type(batch)]
        assert [f.name for f in dataclasses.fields(batch)] == list(fields)
        for name, (shape, dtype) in fields.items():
            value = getattr(back, name)
            assert value.shape == shape and value.dtype == dtype, (name, value.shape, value.dtype)
            np.testing.assert_array_equal(value, getattr(batch, name), err_msg=name)
    assert len(jax.tree.leaves(t1)) == len(dataclasses.fields(t1)) - 1  # chunk is no leaf
    rows = jnp.zeros(2, jnp.int32)
    assert datasets.sys1_batch(replace(t1, chunk=4), rows).actions.shape == (2, 4, 7)


def test_split_is_by_episode_and_covers_all():
    train, val = datasets.split(40, 0.2, jax.random.key(0))
    assert len(val) == 8 and len(train) == 32
    assert sorted(np.concatenate([train, val]).tolist()) == list(range(40))
    with pytest.raises(ValueError, match="val_fraction"):
        datasets.split(40, 1.5, jax.random.key(0))


def test_batches_are_full_and_shuffled():
    got = list(datasets.batches(10, 3, jax.random.key(0), epochs=2))
    assert len(got) == 6 and all(b.shape == (3,) for b in got)
    assert len(set(np.concatenate([np.asarray(b) for b in got[:3]]).tolist())) == 9


# ----------------------------------------------------------------------------- storage


def test_round_trip_is_exact(collected, tmp_path):
    task, _, ds, _ = collected
    datasets.write(tmp_path / "copy", task.NAME, ds.record, ds.manifest["info"], shard_episodes=2)
    back = datasets.load(tmp_path / "copy")
    assert len(back.manifest["shards"]) == -(-len(ds) // 2)
    stored = datasets.named_arrays(back.record)
    for k, v in datasets.named_arrays(ds.record).items():
        np.testing.assert_array_equal(stored[k], v, err_msg=k)


def test_corrupt_shard_wrong_schema_and_missing_files_are_named(collected, tmp_path):
    task, _, ds, _ = collected
    root = tmp_path / "d"
    datasets.write(root, task.NAME, ds.record, ds.manifest["info"])
    shard = root / "shard-00000.npz"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(datasets.DatasetError, match="shard-00000.npz: corrupt"):
        datasets.load(root)
    shard.unlink()
    with pytest.raises(
        datasets.DatasetError, match="shard-00000.npz: shard listed in the manifest is missing"
    ):
        datasets.load(root)
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["schema_version"] = 99
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(datasets.DatasetError, match="schema version 99"):
        datasets.load(root)
    (root / "manifest.json").unlink()
    with pytest.raises(datasets.DatasetError, match="no manifest.json"):
        datasets.load(root)


def test_an_interrupted_collection_leaves_only_whole_shards(collected, tmp_path, monkeypatch):
    task, _, ds, _ = collected
    root = tmp_path / "d"
    one = datasets.take_episodes(ds.record, [0])
    writer = datasets.DatasetWriter(root, task.NAME)
    writer.add(one)

    def torn(chunks):  # the process dies half way through writing the second shard
        yield chunks[: len(chunks) // 2]
        raise KeyboardInterrupt

    from vinejax import io

    real = io.atomic_write_bytes
    monkeypatch.setattr(io, "atomic_write_bytes", lambda path, chunks: real(path, torn(chunks)))
    with pytest.raises(KeyboardInterrupt):
        writer.add(datasets.take_episodes(ds.record, [1]))
    monkeypatch.undo()
    assert sorted(p.name for p in root.iterdir()) == ["manifest.json", "shard-00000.npz"]
    with pytest.raises(datasets.DatasetError, match="did not finish"):
        datasets.load(root)
    part = datasets.load(root, allow_incomplete=True)
    assert len(part) == 1


def test_batches_run_in_lanes_give_the_same_dataset(collected, tmp_path):
    # batches of one episode in two lanes (the drawer's third batch waits for the first
    # lane), against the same batches one after another
    task, schedule, _, _ = collected
    n = len(schedule)
    collect_tiny(task, schedule, tmp_path / "one", batch_size=1)
    lines = StringIO()
    timing = collect_tiny(task, schedule, tmp_path / "two", progress=lines, lanes=2, batch_size=1)
    one, two = datasets.load(tmp_path / "one"), datasets.load(tmp_path / "two")
    assert len(two.shard_hashes) == n and two.shard_hashes == one.shard_hashes
    assert datasets.read_manifest(tmp_path / "two")["info"]["lanes"] == 2
    assert timing["lanes"] == 2 and timing["batches"] == n
    assert f"{n}/{n} episodes" in lines.getvalue() and f"batches 1-2/{n}" in lines.getvalue()


def test_each_lane_counts_its_own_batch_into_the_running_total_and_stops_with_it():
    progress = pipeline.Progress(total=8, batches=2, running=2)
    lanes, lock = [], threading.Lock()
    lanes.extend(pipeline._Lane(progress, lanes, lock) for _ in range(2))
    a, b = lanes
    a.batch_episodes, b.batch_episodes = 4, 3
    pipeline._report_done(a, np.array([True, True, False, True]))
    pipeline._report_done(b, np.array([True, False, False, True]))  # the fourth is padding
    assert (a.batch_done, b.batch_done, progress.batch_done) == (3, 1, 4)
    assert progress.batch_episodes == 7
    progress.stop = True
    assert pipeline._report_done(b, np.zeros(4, bool)).all()  # asked to stop: all done


def test_two_lanes_are_the_default_only_for_many_c_threads_and_never_more_than_batches():
    many = plug.make_params(engine="c", threads=pipeline.LANES_FROM_THREADS)
    few = plug.make_params(engine="c", threads=pipeline.LANES_FROM_THREADS - 1)
    assert pipeline.lanes_for(many, 9, 8) == 2  # two batches
    assert pipeline.lanes_for(many, 8, 8) == 1  # nothing to run beside the one batch
    assert pipeline.lanes_for(few, 9, 8) == 1
    assert pipeline.lanes_for(plug.make_params(engine="mjx"), 9, 8) == 1
    assert pipeline.lanes_for(many, 9, 8, mesh=object()) == 1
    assert pipeline.lanes_for(few, 17, 8, lanes=4) == 3  # asked for 4: there are 3 batches
    assert pipeline.lanes_for(few, 17, 8, lanes=2) == 2


def test_lanes_off_the_c_engine_or_below_one_and_empty_batches_are_refused(tmp_path):
    schedule = collect.balanced_schedule(plug, 4, ("seen/A/2s",))
    refused = [
        (dict(lanes=0), "c", "lanes=0"),
        (dict(lanes=2), "mjx", "not the mjx engine"),
        (dict(batch_size=0), "c", "batch_size=0"),
    ]
    for kwargs, engine, match in refused:
        with pytest.raises(ValueError, match=match):
            pipeline.collect_dataset(
                plug,
                schedule,
                tmp_path / "x",
                jax.random.key(0),
                **{"batch_size": 4, **kwargs},
                params=plug.make_params(engine=engine),
                progress=None,
            )
    assert not (tmp_path / "x").exists()  # refused before anything was written


def test_a_failed_write_stops_the_batch_running_in_the_other_lane(monkeypatch, tmp_path):
    task, n, configs = TINY[plug.NAME]
    schedule = collect.balanced_schedule(task, n, configs)
    made, progress = [], pipeline.Progress

    def recorded(**kwargs):
        made.append(progress(**kwargs))
        return made[-1]

    monkeypatch.setattr(pipeline, "Progress", recorded)

    def full_disk(self, record):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(datasets.DatasetWriter, "add", full_disk)
    lines = StringIO()
    with pytest.raises(OSError, match="No space left"):
        collect_tiny(task, schedule, tmp_path / "x", progress=lines, lanes=2, batch_size=1)
    # batch 2 ran beside batch 1: the failure asked it to stop and waited for it
    assert made[0].stop
    assert not [t for t in threading.enumerate() if t.name == "vinejax-batch" and t.is_alive()]
    assert lines.getvalue().splitlines()[-1] == f"failed: no shard was written to {tmp_path / 'x'}"
    assert not (tmp_path / "x").exists()  # the writer made it and wrote nothing there


# ----------------------------------------------------------------------------- export and report


def test_lerobot_export_reads_back_with_its_schema(collected, tmp_path):
    import pyarrow.parquet as pq

    _, _, ds, _ = collected
    info = lerobot.export(ds, tmp_path / "lr")
    table = pq.read_table(tmp_path / "lr/data/chunk-000/file-000.parquet")
    state_dim = ds.frames.obs.shape[1]
    assert table.schema.equals(lerobot.frame_schema(state_dim, 7))
    assert table.num_rows == info["total_frames"] == len(ds.frames.obs)
    episodes = pq.read_table(tmp_path / "lr/meta/episodes/chunk-000/file-000.parquet")
    assert episodes.num_rows == info["total_episodes"] == len(ds)
    assert episodes.column("length").to_numpy().sum() == table.num_rows
    names = ds.task.config_names  # config_id indexes the task's, not the collection's, list
    assert episodes.column("config").to_pylist() == [names[c] for c in ds.episodes.config_id]
    stats = json.loads((tmp_path / "lr/meta/stats.json").read_text())
    state = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False))
    np.testing.assert_allclose(
        stats["observation.state"]["mean"],
        ds.frames.obs.astype(np.float64).mean(0),
        rtol=1e-6,
        atol=1e-9,
    )
    np.testing.assert_allclose(
        stats["action"]["std"], ds.frames.action.astype(np.float64).std(0), rtol=1e-6, atol=1e-9
    )
    np.testing.assert_array_equal(state, ds.frames.obs)
    meta = json.loads((tmp_path / "lr/meta/info.json").read_text())
    assert meta["codebase_version"] == "v3.0" and set(meta["features"]) == set(table.schema.names)
    # LeRobot reads the task text as the row name of pandas' frame: the table's index
    tasks = pq.read_table(tmp_path / "lr/meta/tasks.parquet")
    assert tasks.schema.pandas_metadata["index_columns"] == ["task"]
    assert tasks.column("task").to_pylist()[0].startswith("<instr>")


def test_lerobot_files_hold_whole_episodes_and_a_new_export_replaces_the_old(collected, tmp_path):
    import pyarrow.parquet as pq

    _, _, ds, _ = collected
    length = ds.episodes.length
    cap = int(length.max()) + 1  # at most two short episodes to a file: several files
    assert lerobot.episode_files([3, 3, 5, 1, 9], 6).tolist() == [0, 0, 1, 1, 2]
    out = tmp_path / "lr"
    lerobot.export(ds, out, frames_per_file=cap)
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    files = sorted((out / "data/chunk-000").iterdir())
    assert len(files) == int(max(episodes["data/file_index"])) + 1 > 1
    for e, f in zip(episodes["episode_index"], episodes["data/file_index"]):
        frames = pq.read_table(files[f]).column("episode_index").to_numpy()
        assert (frames == e).sum() == length[e]  # the episode's file holds all of it
    # a smaller export in its place leaves none of the old files behind
    one = datasets.Dataset(ds.root, ds.manifest, datasets.take_episodes(ds.record, [0]))
    lerobot.export(one, out, frames_per_file=cap)
    assert [f.name for f in (out / "data/chunk-000").iterdir()] == ["file-000.parquet"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lr"]  # no staging left
    # a directory that holds anything else is refused, and stays as it was
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    with pytest.raises(datasets.DatasetError, match=f"{other}: holds something other"):
        lerobot.export(one, other)
    assert [p.name for p in other.iterdir()] == ["mine.txt"]


def test_path_tree_counts_and_figure(collected, tmp_path):
    _, schedule, ds, _ = collected
    rows = report.dataset_rows(ds)
    tree = report.tree(rows)
    assert tree[()] == (len(ds), int(ds.episodes.success.sum()))
    for r in rows:
        assert tree[report.steps(r["path"])] == (r["n"], r["successes"])
    report.plot_tree(rows, tmp_path / "tree.png")
    assert (tmp_path / "tree.png").read_bytes()[:4] == b"\x89PNG"
    assert "all" in report.summary(ds)


def test_the_data_statistics_notebook_runs_on_collected_data(collected, tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    from vinejax import io

    _, _, ds, timing = collected
    results = {
        "device": "cpu",
        "date": "today",
        "families": [report.dataset_row(ds, timing, "tiny")],
    }
    io.atomic_write_json(tmp_path / "datasets.json", results)
    monkeypatch.setenv("DATASETS_JSON", str(tmp_path / "datasets.json"))
    root = Path(__file__).resolve().parents[1] / "notebooks"
    nb = nbformat.read(root / "data_statistics.ipynb", as_version=4)
    NotebookClient(nb, timeout=300, resources={"metadata": {"path": str(root)}}).execute()
    printed = "".join(
        o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    # the tiny set under the nominal variation has a path that works and one that does not
    assert ds.manifest["task"] in printed and "multi-modal: True" in printed, printed
