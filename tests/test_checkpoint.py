"""Checkpoints: exact round trip, atomic writes, and a clear error for each corruption."""

import dataclasses
import json
import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import checkpoint as ckpt
from vinejax import nn

CFG = nn.TransformerConfig(vocab_size=13, d_model=8, n_layers=2, n_heads=2, n_kv_heads=1, d_ff=16)


def _like(cfg):
    """The params template a config implies, without allocating it."""
    return jax.eval_shape(lambda key: nn.init_transformer(key, cfg), jax.random.key(0))


@pytest.fixture(scope="module")
def params():
    return jax.jit(nn.init_transformer, static_argnums=1)(jax.random.key(0), CFG)


@pytest.fixture
def saved(tmp_path, params):
    stats = {"state": {"mean": np.arange(3.0), "std": np.ones(3)}, "count": np.array(7, np.int64)}
    return ckpt.save_checkpoint(tmp_path / "model.safetensors", params, CFG, stats, step=42)


def test_round_trip_is_exact(saved, params):
    like = _like(CFG)
    out = ckpt.load_checkpoint(saved, like=like)
    assert out.config == CFG and out.step == 42 and out.schema_version == ckpt.SCHEMA_VERSION
    assert jax.tree.structure(out.params) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(out.params), jax.tree.leaves(params)):
        np.testing.assert_array_equal(a, np.asarray(b))
    np.testing.assert_array_equal(out.norm_stats["state"]["mean"], np.arange(3.0))
    assert out.norm_stats["count"].dtype == np.int64


def test_round_trip_keeps_bf16_and_int_leaves(tmp_path):
    tree = {
        "h": jnp.arange(6, dtype=jnp.bfloat16).reshape(2, 3) / 3,
        "i": jnp.arange(4, dtype=jnp.int32),
    }
    path = ckpt.save_checkpoint(tmp_path / "x.safetensors", tree, {"name": "raw"})
    out = ckpt.load_checkpoint(path)
    assert out.params["h"].dtype == jnp.bfloat16
    np.testing.assert_array_equal(out.params["h"], np.asarray(tree["h"]))
    np.testing.assert_array_equal(out.params["i"], np.arange(4))
    assert out.config == {"name": "raw"} and out.norm_stats is None


def test_truncated_file_names_the_file(saved):
    raw = saved.read_bytes()
    for cut in (4, 20, len(raw) - 3):
        saved.write_bytes(raw[:cut])
        with pytest.raises(ckpt.CheckpointError, match=f"{saved.name}.*truncated"):
            ckpt.load_checkpoint(saved)


def test_flipped_byte_names_the_corrupted_leaf(saved):
    raw = bytearray(saved.read_bytes())
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    begin, _ = header["params/layers/attn/q/w"]["data_offsets"]
    raw[8 + n + begin + 5] ^= 0xFF
    saved.write_bytes(bytes(raw))
    with pytest.raises(ckpt.CheckpointError, match="'params/layers/attn/q/w' is corrupted"):
        ckpt.load_checkpoint(saved)


def test_garbled_header_is_reported(saved):
    raw = bytearray(saved.read_bytes())
    raw[10] = ord("{")
    saved.write_bytes(bytes(raw))
    with pytest.raises(ckpt.CheckpointError, match="corrupted header"):
        ckpt.load_checkpoint(saved)


def _edit_header(path, edit) -> None:
    """Rewrites a checkpoint's JSON header through edit(header) (the tensors kept)."""
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    edit(header)
    head = json.dumps(header).encode()
    head += b" " * (-len(head) % 8)
    path.write_bytes(struct.pack("<Q", len(head)) + head + raw[8 + n :])


def test_an_edited_tensor_table_is_caught_without_a_template(saved):
    # float32 read as int32: the same bytes, so only the table's own hash can tell
    _edit_header(saved, lambda h: h["params/embed/table"].update(dtype="I32"))
    with pytest.raises(ckpt.CheckpointError, match=f"{saved}: corrupted header.*table"):
        ckpt.load_checkpoint(saved)


@pytest.mark.parametrize(
    "edit",
    [
        lambda h: h["__metadata__"].update(step="forty-two"),
        lambda h: h["__metadata__"].update(schema_version="one"),
        lambda h: h["__metadata__"].pop("sha256"),
        lambda h: h["__metadata__"].update(config="{not json"),
    ],
)
def test_a_header_that_parses_but_is_not_a_checkpoints_names_the_file(saved, edit):
    _edit_header(saved, edit)
    with pytest.raises(ckpt.CheckpointError, match=f"{saved}: malformed header"):
        ckpt.load_checkpoint(saved)


def test_extra_facts_round_trip_as_strings(tmp_path, params):
    path = ckpt.save_checkpoint(tmp_path / "x.safetensors", params, CFG, extra={"data": "ab12"})
    assert ckpt.load_checkpoint(path).extra == {"data": "ab12"}


def test_shape_mismatch_with_the_config_names_the_leaf(saved):
    wider = dataclasses.replace(CFG, d_ff=24)
    like = _like(wider)
    with pytest.raises(
        ckpt.CheckpointError, match=r"'params/layers/mlp/down/w' has shape \(2, 16, 8\)"
    ):
        ckpt.load_checkpoint(saved, like=like)


def test_missing_leaf_is_named(saved):
    like = {**_like(CFG), "value_head": {"w": jax.ShapeDtypeStruct((8, 1), jnp.float32)}}
    with pytest.raises(ckpt.CheckpointError, match="'params/value_head/w' is missing"):
        ckpt.load_checkpoint(saved, like=like)


def test_wrong_schema_version_is_reported(saved, monkeypatch):
    monkeypatch.setattr(ckpt, "SCHEMA_VERSION", ckpt.SCHEMA_VERSION + 1)
    with pytest.raises(ckpt.CheckpointError, match="schema version 1"):
        ckpt.load_checkpoint(saved)


def test_missing_file_is_reported(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="no such checkpoint"):
        ckpt.load_checkpoint(tmp_path / "nope.safetensors")


def test_interrupted_save_keeps_the_previous_checkpoint(saved, params, monkeypatch):
    before = saved.read_bytes()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt  # as if the process were stopped mid-write

    monkeypatch.setattr(ckpt.io.os, "fsync", crash)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save_checkpoint(saved, params, CFG, step=43)
    assert saved.read_bytes() == before
    assert [p.name for p in saved.parent.iterdir()] == [saved.name]  # no temp file left
