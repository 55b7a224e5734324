"""The `vinejax` command keeps datasets safe and says what it is doing.

One tiny plug dataset (two shards, collected through the CLI in-process on the C engine)
is copied into each test that needs a dataset; every refusal leaves its files byte for
byte as they were. Collections that must be a separate process (Ctrl-C, the demo's first
seconds, what reaches the terminal) run `python -m vinejax.cli`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import types
from pathlib import Path

import numpy as np
import pytest
from monitoring import jax_events

from eval import truth
from vinejax import cli
from vinejax.data import collect, datasets, pipeline
from vinejax.envs import plug

pytestmark = pytest.mark.timeout(600)

REPO = Path(__file__).resolve().parents[1]
# the smallest collection: two plug episodes of 40 control steps, one per batch
TINY = ["--configs", "seen/A/2s", "--steps", "40", "--engine", "c", "--threads", "1"]
LIMIT = plug.make_params(engine="c", threads=1).max_steps  # plug's episode limit


def run(args) -> tuple[int, str, str]:
    """vinejax.cli.main in-process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main([str(a) for a in args])
        except SystemExit as e:  # --help
            code = e.code
    return code, out.getvalue(), err.getvalue()


def files(root: Path) -> dict[str, str]:
    """{name: sha256} of every file under root (what a refusal must leave alone)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def assert_one_line_error(code, err, *names):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for name in names:
        assert name in lines[0], (name, lines[0])


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli") / "plug"
    code, out, err = run(["collect", "--episodes", 2, "--batch", 1, *TINY, "--out", root])
    assert code == 0, err
    return root, files(root)


@pytest.fixture
def dataset(original, tmp_path):
    """A copy of the tiny dataset and its file hashes."""
    root = tmp_path / "plug"
    shutil.copytree(original[0], root)
    return root, files(root)


def siblings(root: Path) -> list[str]:
    """What lies beside a dataset directory (staging left behind?), its writers' lock
    file aside."""
    return sorted(p.name for p in root.parent.iterdir() if p.name != f".{root.name}.lock")


def assert_unchanged(root, before):
    assert files(root) == before
    ds = datasets.load(root)
    assert [s["sha256"] for s in ds.manifest["shards"]] == [
        before[s["file"]] for s in ds.manifest["shards"]
    ]


# ----------------------------------------------------------------------------- refusals


def test_negative_batch_into_a_dataset_is_refused_before_anything_is_touched(dataset):
    root, before = dataset
    code, _, err = run(["collect", "--batch", -1, *TINY, "--out", root])
    assert_one_line_error(code, err, "--batch", "-1", "1 or more")
    assert_unchanged(root, before)


def test_a_directory_holding_a_dataset_is_refused_without_overwrite(dataset):
    root, before = dataset
    code, _, err = run(["collect", "--episodes", 1, *TINY, "--out", root])
    assert_one_line_error(
        code, err, str(root), "already holds a dataset", "--overwrite", "--append"
    )
    assert_unchanged(root, before)


@pytest.mark.parametrize(
    "args, names",
    [
        (["--configs", "bogus"], ["'bogus'", "seen/A/2s", "unseen/placement"]),
        (["--configs", ""], ["--configs ''", "seen/A/2s"]),
        (["--episodes", "0"], ["--episodes", "0", "1 or more"]),
        (["--batch", "0"], ["--batch", "0", "1 or more"]),
        (["--steps", "-5"], ["--steps", "-5", "1 or more"]),
        (["--steps", "5000"], ["--steps 5000", f"episode limit {LIMIT}", f"1 to {LIMIT}"]),
        (["--episodes", "two"], ["--episodes", "'two'", "integer"]),
        (["--task", "cup"], ["--task", "'cup'", "plug", "drawer"]),
        (["--lanes", "0"], ["--lanes", "0", "1 or more"]),
        (["--engine", "mjx", "--lanes", "2"], ["--lanes 2", "--engine c", "mjx"]),
    ],
)
def test_bad_arguments_are_one_line_naming_the_value_and_the_valid_ones(tmp_path, args, names):
    out = tmp_path / "new"
    code, _, err = run(["collect", *TINY, *args, "--out", out])
    assert_one_line_error(code, err, *names)
    assert not out.exists()


def test_lanes_on_a_host_of_several_devices_are_refused_before_anything_runs(tmp_path, monkeypatch):
    import jax

    monkeypatch.setattr(jax, "device_count", lambda *a: 2)  # each batch would be split
    code, _, err = run(["collect", *TINY, "--engine", "c", "--lanes", 2, "--out", tmp_path / "x"])
    assert_one_line_error(code, err, "--lanes 2", "one device", "has 2")
    assert not (tmp_path / "x").exists()


def test_out_naming_a_file_is_refused(tmp_path):
    target = tmp_path / "notes.txt"
    target.write_text("mine")
    code, _, err = run(["collect", *TINY, "--out", target])
    assert_one_line_error(code, err, str(target), "is a file")
    assert target.read_text() == "mine"


def test_a_non_empty_directory_without_a_dataset_is_refused_even_with_overwrite(tmp_path):
    (tmp_path / "thesis.tex").write_text("mine")
    code, _, err = run(["collect", *TINY, "--overwrite", "--out", tmp_path])
    assert_one_line_error(code, err, str(tmp_path), "holds no dataset")
    assert (tmp_path / "thesis.tex").read_text() == "mine"


def test_debug_shows_the_traceback_of_a_failure(tmp_path):
    code, _, err = run(["inspect", tmp_path / "none"])
    assert code == 1 and len(err.strip().splitlines()) == 1 and "no manifest.json" in err
    with pytest.raises(datasets.DatasetError, match="no manifest.json"):
        cli.main(["inspect", str(tmp_path / "none"), "--debug"])


def test_help_lists_defaults_and_every_configuration_name():
    code, out, _ = run(["collect", "--help"])
    assert code == 0
    assert "(default: 256)" in out and "(default: seen)" in out
    for name in plug.CONFIG_NAMES:
        assert name in out
    assert "seen/A/box/spam" in out  # drawer's too


# ----------------------------------------------------------------------------- writing


def test_overwrite_replaces_the_dataset_and_leaves_no_old_shard(dataset):
    root, before = dataset
    assert len([f for f in before if f.startswith("shard-")]) == 2
    code, _, err = run(["collect", "--episodes", 1, *TINY, "--overwrite", "--out", root])
    assert code == 0, err
    ds = datasets.load(root)
    assert len(ds) == 1 and sorted(files(root)) == ["manifest.json", "shard-00000.npz"]
    assert siblings(root) == ["plug"]  # no staging left


def test_an_unfinished_overwrite_leaves_the_old_dataset_loading(dataset):
    root, before = dataset
    old = datasets.load(root)
    writer = datasets.DatasetWriter(root, plug.NAME, old.manifest["info"], overwrite=True)
    writer.add(datasets.take_episodes(old.record, [0]))  # then the process dies
    assert_unchanged(root, before)
    staged = datasets.load(writer.dir, allow_incomplete=True)
    assert not staged.manifest["complete"] and len(staged) == 1
    writer.close()
    assert len(datasets.load(root)) == 1
    assert siblings(root) == ["plug"]


def test_a_writer_stopped_early_says_what_is_on_disk(dataset, tmp_path):
    root, before = dataset
    old = datasets.load(root)
    info, one = old.manifest["info"], datasets.take_episodes(old.record, [0])
    writer = datasets.DatasetWriter(root, plug.NAME, info, overwrite=True)
    writer.abandon()  # failed before its first shard: the staging directory goes
    assert writer.on_disk() == f"{root} still holds the previous dataset, unchanged"
    assert siblings(root) == ["plug"]
    writer = datasets.DatasetWriter(root, plug.NAME, info, overwrite=True)
    writer.add(one)
    writer.abandon()  # a shard written: kept
    assert writer.on_disk() == (
        f"{writer.staging} keeps 1 whole shard(s), 1 episodes (manifest complete: false); "
        f"{root} still holds the previous dataset"
    )
    assert_unchanged(root, before)
    new = datasets.DatasetWriter(tmp_path / "new", plug.NAME, info)
    new.abandon()
    assert new.on_disk() == f"no shard was written to {tmp_path / 'new'}"
    assert not (tmp_path / "new").exists()


def test_a_second_writer_of_a_directory_is_refused_while_the_first_writes(dataset, tmp_path):
    root, before = dataset
    old = datasets.load(root)
    info = old.manifest["info"]
    first = datasets.DatasetWriter(root, plug.NAME, info, overwrite=True)
    for kw in ({"overwrite": True}, {"append": True}):
        with pytest.raises(datasets.DatasetError, match="another writer is writing it"):
            datasets.DatasetWriter(root, plug.NAME, info, **kw)
    first.add(datasets.take_episodes(old.record, [0]))
    first.close()
    assert siblings(root) == ["plug"]  # the refused writers left no staging behind
    datasets.DatasetWriter(root, plug.NAME, info, overwrite=True).abandon()  # free again
    # a first collection into directories that do not exist yet is locked as well
    new = datasets.DatasetWriter(tmp_path / "a" / "b" / "new", plug.NAME, info)
    with pytest.raises(datasets.DatasetError, match="another writer"):
        datasets.DatasetWriter(tmp_path / "a" / "b" / "new", plug.NAME, info)
    new.abandon()


def test_a_writer_that_failed_or_was_dropped_frees_its_directory(dataset):
    root, _ = dataset
    old = datasets.load(root)
    info, one = old.manifest["info"], datasets.take_episodes(old.record, [0])
    with pytest.raises(RuntimeError):
        with datasets.DatasetWriter(root, plug.NAME, info, overwrite=True):
            raise RuntimeError("the collection failed")
    assert siblings(root) == ["plug"]  # abandoned: its staging directory went
    dropped = datasets.DatasetWriter(root, plug.NAME, info, overwrite=True)
    del dropped
    gc.collect()
    datasets.write(root, plug.NAME, one, info)  # neither holds the lock any more
    assert len(datasets.load(root)) == 1


def test_an_overwrite_interrupted_after_its_swap_says_the_new_set_is_in_place(dataset, monkeypatch):
    root, _ = dataset
    old = datasets.load(root)
    writer = datasets.DatasetWriter(root, plug.NAME, old.manifest["info"], overwrite=True)
    writer.add(datasets.take_episodes(old.record, [0]))
    staging = writer.staging

    from vinejax import io

    swap = io.exchange

    def interrupted(a, b):  # Ctrl-C as the swap returns
        swap(a, b)
        raise KeyboardInterrupt

    monkeypatch.setattr(io, "exchange", interrupted)
    with pytest.raises(KeyboardInterrupt):
        writer.close()
    monkeypatch.undo()
    assert len(datasets.load(root)) == 1 and len(datasets.load(staging)) == 2
    assert writer.on_disk() == (
        f"{root} holds the complete new dataset (1 whole shard(s), 1 episodes); "
        f"the previous one is left at {staging}"
    )


def test_an_append_to_a_dataset_missing_a_shard_leaves_no_staging(dataset):
    root, _ = dataset
    (root / "shard-00001.npz").unlink()
    with pytest.raises(OSError):
        datasets.DatasetWriter(root, plug.NAME, append=True)
    assert siblings(root) == ["plug"]


def test_a_malformed_shard_count_names_the_entry_and_the_value(dataset):
    root, _ = dataset
    _edit_manifest(root, lambda m: m["shards"][0].update(episodes="two"))
    with pytest.raises(
        datasets.DatasetError, match=r"shard entry 0 \(shard-00000.npz\) has episodes 'two'"
    ):
        datasets.load(root)


def test_training_on_an_unfinished_collection_is_a_usage_error(dataset, tmp_path):
    root, _ = dataset
    _edit_manifest(root, lambda m: m.update(complete=False))
    code, _, err = run(["train-system2", "--data", root, "--out", tmp_path / "run"])
    assert_one_line_error(code, err, "--data", str(root), "did not finish", "--overwrite")
    assert not (tmp_path / "run").exists()


def test_writing_no_episodes_leaves_the_dataset_it_would_replace(dataset, tmp_path):
    root, before = dataset
    old = datasets.load(root)
    nothing = datasets.take_episodes(old.record, np.arange(0))
    with pytest.raises(datasets.DatasetError, match=f"{root} still holds the previous dataset"):
        datasets.write(root, plug.NAME, nothing, old.manifest["info"])
    assert_unchanged(root, before)
    assert siblings(root) == ["plug"]  # no staging left
    with pytest.raises(datasets.DatasetError, match="no shard was written"):
        datasets.write(tmp_path / "new", plug.NAME, nothing, old.manifest["info"])
    assert not (tmp_path / "new").exists()


def test_an_overwrite_stopped_while_removing_the_old_set_says_the_new_one_is_complete(
    dataset, monkeypatch
):
    root, _ = dataset
    old = datasets.load(root)
    writer = datasets.DatasetWriter(root, plug.NAME, old.manifest["info"], overwrite=True)
    writer.add(datasets.take_episodes(old.record, [0]))
    swapped_out = writer.staging

    def interrupted(path, *args, **kwargs):
        raise KeyboardInterrupt

    # only the writer's shutil: the module's own rmtree stays for everyone else
    monkeypatch.setattr(datasets, "shutil", types.SimpleNamespace(rmtree=interrupted))
    with pytest.raises(KeyboardInterrupt):
        writer.close()
    assert writer.on_disk() == (
        f"{root} holds the complete new dataset (1 whole shard(s), 1 episodes); "
        f"the previous one is left at {swapped_out}"
    )
    assert len(datasets.load(root)) == 1 and len(datasets.load(swapped_out)) == 2

    def busy(path, *args, **kwargs):
        raise OSError(16, "Device or resource busy")

    shutil.rmtree(swapped_out)
    monkeypatch.setattr(datasets, "shutil", types.SimpleNamespace(rmtree=busy))
    writer = datasets.DatasetWriter(root, plug.NAME, old.manifest["info"], overwrite=True)
    writer.add(datasets.take_episodes(old.record, [0, 1]))
    with pytest.warns(UserWarning, match="previous dataset is left at"):
        writer.close()  # the new set is in place: a leftover is not a failed collection
    assert len(datasets.load(root)) == 2 and writer.leftover is not None


def test_a_shard_counts_only_once_the_manifest_on_disk_lists_it(tmp_path, original, monkeypatch):
    old = datasets.load(original[0])
    writer = datasets.DatasetWriter(tmp_path / "new", plug.NAME, old.manifest["info"])
    writer.add(datasets.take_episodes(old.record, [0]))

    def interrupted(path, value):
        raise KeyboardInterrupt

    monkeypatch.setattr(datasets.io, "atomic_write_json", interrupted)
    with pytest.raises(KeyboardInterrupt):
        writer.add(datasets.take_episodes(old.record, [1]))
    assert writer.on_disk() == f"{tmp_path / 'new'} keeps 1 whole shard(s), 1 episodes " + (
        "(manifest complete: false)"
    )
    assert datasets.read_manifest(tmp_path / "new")["shards"] == writer.manifest["shards"]


def test_an_unfinished_append_leaves_the_old_dataset_complete(dataset):
    root, before = dataset
    old = datasets.load(root)
    writer = datasets.DatasetWriter(root, plug.NAME, old.manifest["info"], append=True)
    # both episodes in one shard: not a copy of either shard (a writer refuses those)
    writer.add(datasets.take_episodes(old.record, [0, 1]))  # then the process dies
    assert_unchanged(root, before)
    staged = datasets.load(writer.dir, allow_incomplete=True)
    assert [s["file"] for s in staged.manifest["shards"]][-1] == "shard-00002.npz"
    assert not staged.manifest["complete"] and len(staged) == 4


def test_append_continues_the_shard_numbering(dataset):
    root, before = dataset
    code, _, err = run(["collect", "--episodes", 1, *TINY, "--append", "--seed", 1, "--out", root])
    assert code == 0, err
    ds = datasets.load(root)
    assert [s["file"] for s in ds.manifest["shards"]] == [f"shard-0000{i}.npz" for i in range(3)]
    assert len(ds) == 3 and ds.manifest["complete"]
    assert {k: v for k, v in files(root).items() if k != "manifest.json"}.items() >= {
        k: v for k, v in before.items() if k != "manifest.json"
    }.items()


def test_append_of_another_task_or_other_paths_is_refused(dataset):
    root, before = dataset
    code, _, err = run(["collect", "--task", "drawer", "--append", "--out", root])
    assert_one_line_error(code, err, "holds a plug dataset", "drawer")
    code, _, err = run(["collect", "--configs", "seen/A/3s", "--append", "--out", root])
    assert_one_line_error(code, err, "paths")
    assert_unchanged(root, before)


@pytest.mark.parametrize("flag", ["--overwrite", "--append"])
def test_a_dataset_directory_holding_other_files_is_refused_for_a_swap(dataset, flag):
    root, _ = dataset
    (root / "NOTES.txt").write_text("mine")
    (root / "export").mkdir()
    before = files(root)
    code, _, err = run(["collect", "--episodes", 1, *TINY, flag, "--seed", 1, "--out", root])
    assert_one_line_error(code, err, str(root), "NOTES.txt", "export/", flag, "move them out")
    assert files(root) == before and (root / "export").is_dir()


def test_an_append_with_a_seed_the_dataset_was_collected_with_is_refused(dataset):
    root, before = dataset
    code, _, err = run(["collect", "--episodes", 2, "--batch", 1, *TINY, "--append", "--out", root])
    assert_one_line_error(code, err, "--seed 0", "repeats its episodes", "another --seed")
    assert_unchanged(root, before)


def test_a_writer_refuses_a_shard_the_dataset_already_holds(dataset):
    root, before = dataset
    ds = datasets.load(root)
    first = datasets.take_episodes(ds.record, np.arange(ds.manifest["shards"][0]["episodes"]))
    writer = datasets.DatasetWriter(
        root, plug.NAME, append=True, paths=ds.manifest["info"]["paths"]
    )
    with pytest.raises(datasets.DatasetError, match="repeats shard-00000.npz byte for byte"):
        writer.add(first)
    writer.abandon()
    assert_unchanged(root, before)


def test_an_output_file_inside_the_dataset_directory_is_refused(tmp_path):
    out = tmp_path / "d"
    code, _, err = run(["collect", *TINY, "--json", out / "manifest.json", "--out", out])
    assert_one_line_error(code, err, "--json", "inside the dataset directory")
    assert not out.exists()


def test_the_manifest_records_the_configurations_collected(original):
    manifest = json.loads((original[0] / "manifest.json").read_text())
    assert manifest["info"]["configs"] == ["seen/A/2s"]


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_files_are_readable_as_the_umask_allows(dataset, tmp_path, umask):
    record = datasets.load(dataset[0]).record
    old = os.umask(umask)
    try:
        datasets.write(tmp_path / "d", plug.NAME, record, {"paths": []})
    finally:
        os.umask(old)
    for p in (tmp_path / "d").iterdir():
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, p
    old = os.umask(umask)
    try:  # an overwrite's directory is made beside it and swapped in
        datasets.write(tmp_path / "d", plug.NAME, record, {"paths": []}, overwrite=True)
    finally:
        os.umask(old)
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o777 & ~umask


# ----------------------------------------------------------------------------- loading


def _edit_manifest(root, change):
    path = root / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))


def test_a_wrong_sha256_is_named_apart_from_the_size(dataset):
    root, _ = dataset
    _edit_manifest(root, lambda m: m["shards"][0].update(sha256="0" * 64))
    with pytest.raises(datasets.DatasetError) as e:
        datasets.load(root)
    assert "shard-00000.npz: corrupt: sha256" in str(e.value) and "size" in str(e.value)
    assert "0" * 64 in str(e.value) and "matches" in str(e.value)
    code, _, err = run(["inspect", root])
    assert code == 1 and "sha256" in err and len(err.strip().splitlines()) == 1


def test_a_wrong_size_is_named_as_the_size(dataset):
    root, before = dataset
    _edit_manifest(root, lambda m: m["shards"][1].update(bytes=7))
    with pytest.raises(
        datasets.DatasetError, match=r"shard-00001.npz: corrupt: \d+ bytes, the manifest says 7"
    ):
        datasets.load(root)


def test_a_truncated_shard_with_a_matching_manifest_is_an_unreadable_archive(dataset):
    root, _ = dataset
    shard = root / "shard-00000.npz"
    data = shard.read_bytes()[:1000]
    shard.write_bytes(data)
    sha = hashlib.sha256(data).hexdigest()
    _edit_manifest(root, lambda m: m["shards"][0].update(bytes=len(data), sha256=sha))
    with pytest.raises(datasets.DatasetError, match="shard-00000.npz: not a readable .npz archive"):
        datasets.load(root)


@pytest.mark.parametrize(
    "drop, add, message",
    [
        ("episodes/cause", None, "lacks the array episodes/cause"),
        (None, "frames/depth", "array frames/depth is not in schema 1"),
    ],
)
def test_a_shard_lacking_an_array_or_holding_another_names_it(dataset, drop, add, message):
    root, _ = dataset
    shard = root / "shard-00000.npz"
    with np.load(shard) as z:
        arrays = {k: z[k] for k in z.files if k != drop}
    if add:
        arrays[add] = np.zeros(len(arrays["frames/obs"]), np.float32)
    np.savez(shard, **arrays)
    data = shard.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    _edit_manifest(root, lambda m: m["shards"][0].update(bytes=len(data), sha256=sha))
    with pytest.raises(datasets.DatasetError, match=f"shard-00000.npz: {message}"):
        datasets.load(root)


@pytest.mark.parametrize("key", ["complete", "shards", "task", "info"])
def test_a_manifest_missing_a_key_names_it(dataset, key):
    root, _ = dataset
    _edit_manifest(root, lambda m: m.pop(key))
    with pytest.raises(datasets.DatasetError, match=f"manifest.json: lacks '{key}'"):
        datasets.load(root)


def test_inspect_verifies_and_prints_the_table_counts_schema_and_provenance(original):
    root, before = original
    code, out, err = run(["inspect", root])
    assert code == 0, err
    assert "per-path success" in out and "2s/" in out
    assert "2 episodes" in out and "schema 1" in out and "complete: 2 shards" in out
    assert "configs: seen/A/2s" in out and "engine: c" in out
    assert files(root) == before


# ----------------------------------------------------------------------------- progress


def test_progress_counts_episodes_within_a_batch_with_meaningful_digits():
    p = pipeline.Progress(total=40, batches=2, batch=2, batch_episodes=20, batch_done=3)
    p.done, p.phase, p.start = 20, "simulating", time.perf_counter() - 10.0
    line = pipeline.format_progress(p)
    assert "23/40 episodes" in line and "batch 2/2" in line and "(3/20 done)" in line
    assert "10 s" in line and "2.30 episodes/s" in line
    first = pipeline.Progress(total=40, batches=2, batch=1, batch_episodes=20)
    assert "0.0" not in pipeline.format_progress(first)
    assert [
        pipeline.significant(x) for x in (3.0, 0.16649, 15.24, 1523.7, 0.0, 9.996, 0.09996)
    ] == ["3.00", "0.166", "15.2", "1524", "0.00", "10.0", "0.100"]  # rounding up: 3 still


def test_the_timing_line_names_the_batches_its_rate_is_over():
    t = dict(rate_basis="steady", lanes=2, batches=5, compile_s=1.0, episodes_per_s=3.0)
    t.update(first_batch_s=2.0, wall_s=9.0, batch_size=8, devices=1, per_device=8)
    assert "3.00 episodes/s after the first 2 batches (5 batches)" in cli._timing_line(t)
    t.update(rate_basis="first batches", batches=2)  # both ran at once: no steady batch
    assert "in its 2 batches, compile excluded" in cli._timing_line(t)


def test_the_step_callback_counts_real_episodes_and_ends_the_loop_on_request():
    p = pipeline.Progress(total=3, batches=1, batch=1, batch_episodes=2)
    counting, listener = pipeline._take_counting(plug.TASK, p)
    assert counting.name == plug.NAME and counting.step is not plug.TASK.step
    done = np.array([True, False, True])  # the third is padding
    np.testing.assert_array_equal(pipeline._report_done(listener.progress, done), done)
    assert p.batch_done == 1
    p.stop = True  # every episode reads as done: the rollout's loop ends at the next step
    np.testing.assert_array_equal(pipeline._report_done(p, done), [True, True, True])
    pipeline._return_counting(plug.TASK, counting, listener)
    assert listener.progress is None  # idle: it reports nowhere and never stops a loop
    again, listener = pipeline._take_counting(plug.TASK, pipeline.Progress(total=1, batches=1))
    assert again is counting  # the next collection reuses it, and so its compiled rollout
    pipeline._return_counting(plug.TASK, again, listener)


def test_a_second_collection_of_the_same_shapes_compiles_nothing(original, tmp_path):
    args = ["collect", "--episodes", 2, "--batch", 1, *TINY, "--out", tmp_path / "again"]
    with jax_events() as events:
        code, out, err = run(args)
    assert code == 0, err
    assert "/jax/core/compile/backend_compile_duration" not in events
    shards = lambda hashes: {k: v for k, v in hashes.items() if k != "manifest.json"}
    assert shards(files(tmp_path / "again")) == shards(original[1])  # the same shards


def test_every_episode_restarts_from_its_collections_seed(original):
    """What the level-2 truth of held-out episodes simulates from (eval/truth.py): the
    states the episodes started from, here of two batches, from the manifest's seed and
    batch size; another seed is refused, naming the episode."""
    ds = datasets.load(original[0])
    params = plug.make_params(engine="c", threads=1)
    states = truth.initial_states(ds, [1, 0], params)
    stored = ds.frames.obs[datasets.frame_start(ds.record)[[1, 0]]]
    np.testing.assert_allclose(np.asarray(states.obs), stored, atol=1e-4)
    assert not np.allclose(stored[0], stored[1])  # two placements: the batch key matters
    info = {**ds.manifest["info"], "seed": 1}
    other = dataclasses.replace(ds, manifest={**ds.manifest, "info": info})
    with pytest.raises(ValueError, match="episode 1 does not start where"):
        truth.initial_states(other, [1, 0], params)


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """Two whole plug episodes (no step cap), for what replays them to their nodes."""
    root = tmp_path_factory.mktemp("cli") / "whole"
    args = ["collect", "--episodes", 2, "--batch", 2, *TINY[:2], *TINY[4:], "--out", root]
    code, out, err = run(args)
    assert code == 0, err
    return datasets.load(root)


def test_a_node_continued_with_its_own_noise_is_the_stored_episode(whole):
    """Level 3 (eval/truth.py) replays each episode to its nodes; continued from there with
    the noise key it had, along its own plan, every node ends as the episode did."""
    params = plug.make_params(engine="c", threads=1)
    episode, k, state, op = truth.node_states(whole, [1, 0], params)
    ep = whole.episodes
    keep = truth.scored_nodes(whole, [1, 0])
    over = ep.node_frame[[1, 0], : keep.shape[1]] >= ep.length[[1, 0], None]
    assert (keep & over).sum() == ep.success.sum()  # a success's <done> node: no state left
    assert len(episode) == (keep & ~over).sum() and (k > 0).any()  # not only the first
    first = episode == 0
    start = truth.initial_states(whole, [0], params)
    np.testing.assert_array_equal(state.obs[first & (k == 0)], np.asarray(start.obs))
    s, o = truth._continue(params, state, op, op.noise_key, op.plan, op.plan_len)
    out, _ = collect.simulate(plug, params, s, o, params.max_steps)
    np.testing.assert_array_equal(np.asarray(out.success), ep.success[episode])
    np.testing.assert_array_equal(np.asarray(out.cause), ep.cause[episode])


def test_level_3_continues_every_node_along_the_paths_that_agree_with_it(whole):
    params = plug.make_params(engine="c", threads=1)
    table = truth.node_table(whole, [0, 1], params, n=2, progress=None)
    ep = whole.episodes
    assert len(table) == truth.scored_nodes(whole, [0, 1]).sum()
    for name, entry in table.items():
        e, k = map(int, name.split("/"))
        over = ep.node_frame[e, k] >= ep.length[e]  # its outcome: one episode, as it went
        for rate in entry.values():
            assert rate["plan"][:k] == ep.plan[e, :k].tolist()
            assert (rate["n"], rate["successes"]) == (
                (1, int(ep.success[e])) if over else (2, rate["successes"])
            )
        p = truth.node_truth(entry, {path: 1.0 for path in entry}, ())[0]
        assert 0.0 <= p <= 1.0
    # the root goes on along both orders of the strip, a node past the first insertion
    # along its own order only
    assert len(table["0/0"]) == 2 and min(len(entry) for entry in table.values()) == 1


def test_one_batch_reports_its_rate_without_claiming_a_first_batch(tmp_path):
    # the compile is announced as it starts, whether it compiles or (the shapes of
    # `original`) loads from the cache
    code, out, err = run(["collect", "--episodes", 1, *TINY, "--out", tmp_path / "one"])
    assert code == 0, err
    timing = [line for line in out.splitlines() if "episodes/s" in line]
    assert len(timing) == 1 and "in its only batch, compile excluded" in timing[0]
    assert "after the first batch" not in out and "0.0 episodes/s" not in out
    assert "compiling the rollout" in err


# ----------------------------------------------------------------------------- processes


def _process(args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "vinejax.cli", *map(str, args)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


def test_the_demo_shows_progress_within_ten_seconds_and_runs_drawer_alone(tmp_path):
    start = time.monotonic()
    proc = _process(
        ["demo", "--task", "drawer", "--per-path", 1, "--steps", 40, "--batch", 3]
        + ["--engine", "c", "--threads", 1, "--out", tmp_path]
    )
    seen, first_progress = [], None
    for line in proc.stdout:
        seen.append(line)
        if first_progress is None and "episodes" in line and line.startswith("["):
            first_progress = time.monotonic() - start
    assert proc.wait(timeout=300) == 0, "".join(seen)
    output = "".join(seen)
    assert first_progress is not None and first_progress < 10.0, (first_progress, output)
    assert "Failed to import" not in output and "Traceback" not in output
    assert "after the first batch (2 batches)" in output
    assert len(datasets.load(tmp_path / "drawer")) == 6


@pytest.mark.parametrize("lanes", [1, 2])
def test_sigint_stops_a_collection_within_seconds_keeping_whole_shards(tmp_path, lanes):
    out = tmp_path / "d"
    proc = _process(
        ["collect", "--episodes", 80, "--batch", 8, "--configs", "seen/A/2s"]
        + ["--engine", "c", "--threads", 1, "--lanes", lanes, "--out", out]
    )
    deadline = time.monotonic() + 240
    while (
        not (out / "manifest.json").exists()
        or not json.loads((out / "manifest.json").read_text())["shards"]
    ):
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()
        time.sleep(0.05)
    time.sleep(0.5)  # well into the next batch's rollout
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    code = proc.wait(timeout=60)
    latency = time.monotonic() - sent
    output = proc.stdout.read()
    assert code == 130, output
    assert latency < 5.0, (latency, output)
    assert "interrupted" in output and "Traceback" not in output
    with pytest.raises(datasets.DatasetError, match="did not finish"):
        datasets.load(out)
    ds = datasets.load(out, allow_incomplete=True)
    shards = ds.manifest["shards"]
    assert not ds.manifest["complete"] and len(ds) == 8 * len(shards) < 80
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"] + [s["file"] for s in shards]


# ----------------------------------------------------------------------------- packaging


def _install_commands(text: str) -> list[str]:
    return [
        line.strip()
        for line in text.splitlines()
        if line.strip().startswith(("pip install", "python -m pip install"))
    ]


def test_the_readme_install_is_the_ci_install_and_the_license_is_spdx():
    readme = (REPO / "README.md").read_text()
    section = readme.split("## Install and run", 1)[1].split("\n## ", 1)[0]
    ci = (REPO / ".ci/run").read_text()
    assert _install_commands(section) == _install_commands(ci) != []
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert project["project"]["license"] == "Apache-2.0"
    assert "setuptools>=77" in project["build-system"]["requires"]


@pytest.mark.parametrize("script", ["train/gpu_system2.sh", ".ci/run"])
def test_shell_scripts_parse(script):
    # a GPU lease is too rare to find a syntax error on the device
    r = subprocess.run(["bash", "-n", str(REPO / script)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_only_commands_that_may_step_mjx_pin_the_process_to_one_core(tmp_path, monkeypatch):
    from vinejax import runtime

    asked = []
    monkeypatch.setattr(runtime, "configure", lambda pin_cpu=None, **_: asked.append(pin_cpu))
    run(["inspect", tmp_path / "none"])
    run(["train-system2", "--data", tmp_path / "none", "--out", tmp_path / "run"])
    run(["collect", "--episodes", "0", "--out", tmp_path / "data"])
    assert asked == [False, False, None]  # None: pinned unless VINEJAX_PIN=0
