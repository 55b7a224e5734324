"""Checkpoints: params + config + normalisation statistics + schema version, in one file.

The file is a safetensors container (readable by any safetensors tool): tensors
`params/...` and `norm_stats/...`, and string metadata holding the schema version,
the config as JSON, the step, string facts of the caller's (`extra`), a sha256 per
tensor and one of the tensor table (names, dtypes, shapes, offsets). Writes are
atomic, so an interrupted save leaves the previous checkpoint intact. Loading checks,
in order: the file is complete, the header parses, the tensor table and every tensor's
bytes match their hashes, the schema version is known, and (given a template) every
leaf has the expected shape and dtype. Each failure raises `CheckpointError` naming the
file (and the leaf where there is one); so does any header that does not parse as one.
Files written before the table's hash load without that check.
"""

from __future__ import annotations

import dataclasses
import json
import struct
from pathlib import Path

import jax
import numpy as np

from vinejax import io

SCHEMA_VERSION = 1
_FORMAT = "vinejax-checkpoint"

# safetensors dtype codes
_DTYPES = {
    "F64": np.dtype("float64"),
    "F32": np.dtype("float32"),
    "F16": np.dtype("float16"),
    "BF16": np.dtype(jax.numpy.bfloat16),
    "I64": np.dtype("int64"),
    "I32": np.dtype("int32"),
    "I16": np.dtype("int16"),
    "I8": np.dtype("int8"),
    "U8": np.dtype("uint8"),
    "U32": np.dtype("uint32"),
    "BOOL": np.dtype("bool"),
}
_CODES = {v: k for k, v in _DTYPES.items()}


class CheckpointError(ValueError):
    """A checkpoint file that cannot be trusted: truncated, corrupted, or not matching."""


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    params: dict
    config: object  # the config dataclass it was saved with (or its JSON dict)
    norm_stats: dict | None
    step: int
    schema_version: int
    extra: dict = dataclasses.field(default_factory=dict)  # str -> str, as saved


def _table_hash(header: dict) -> str:
    """sha256 of the tensor table (every entry but the metadata), canonical JSON."""
    table = {k: v for k, v in header.items() if k != "__metadata__"}
    return io.sha256(json.dumps(table, sort_keys=True, separators=(",", ":")).encode())


def save_checkpoint(
    path, params, config, norm_stats=None, step: int = 0, extra: dict | None = None
) -> Path:
    """Writes params (nested dict of arrays), config (dataclass), norm_stats and extra
    (str -> str: facts to check on load, e.g. the training data's digest) atomically."""
    path = Path(path)
    tensors = {f"params/{k}": v for k, v in io.flatten_dict(params).items()}
    if norm_stats is not None:
        tensors.update({f"norm_stats/{k}": v for k, v in io.flatten_dict(norm_stats).items()})
    header, blobs, hashes, offset = {}, [], {}, 0
    for name, value in tensors.items():
        arr = np.asarray(jax.device_get(value))
        arr = np.ascontiguousarray(arr).reshape(arr.shape)  # ascontiguousarray makes 0-d 1-d
        if arr.dtype not in _CODES:
            raise CheckpointError(f"leaf {name!r} has unsupported dtype {arr.dtype} for {path}")
        blob = arr.tobytes()
        header[name] = {
            "dtype": _CODES[arr.dtype],
            "shape": list(arr.shape),
            "data_offsets": [offset, offset + len(blob)],
        }
        hashes[name] = io.sha256(blob)
        blobs.append(blob)
        offset += len(blob)
    header["__metadata__"] = {
        "format": _FORMAT,
        "schema_version": str(SCHEMA_VERSION),
        "config": json.dumps(io.config_to_json(config)),
        "step": str(int(step)),
        "sha256": json.dumps(hashes),
        "table_sha256": _table_hash(header),
        "extra": json.dumps({str(k): str(v) for k, v in (extra or {}).items()}),
    }
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)  # safetensors aligns the data section to 8 bytes
    io.atomic_write_bytes(path, [struct.pack("<Q", len(head)), head, *blobs])
    return path


def _read_header(path: Path, raw: bytes) -> tuple[dict, dict, int]:
    if len(raw) < 8:
        raise CheckpointError(f"{path}: truncated ({len(raw)} bytes; no header)")
    (n,) = struct.unpack("<Q", raw[:8])
    if 8 + n > len(raw):
        raise CheckpointError(f"{path}: truncated (header of {n} bytes, file of {len(raw)})")
    try:
        header = json.loads(raw[8 : 8 + n])
        meta = header.pop("__metadata__")
    except (ValueError, KeyError) as e:
        raise CheckpointError(f"{path}: corrupted header ({e})") from None
    if meta.get("format") != _FORMAT:
        raise CheckpointError(f"{path}: not a vinejax checkpoint (format {meta.get('format')!r})")
    return header, meta, 8 + n


def load_checkpoint(path, like=None) -> Checkpoint:
    """Reads and verifies a checkpoint.

    like: optional params template (arrays or jax.ShapeDtypeStruct, e.g. from
    `jax.eval_shape(init_fn, key, cfg)`); every leaf must exist with its shape and dtype.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        return _load(path, path.read_bytes(), like)
    except CheckpointError:
        raise
    except (ValueError, KeyError, TypeError, AttributeError, IndexError) as e:
        # a header that parses as JSON but not as a checkpoint's (an edited or damaged one)
        raise CheckpointError(f"{path}: malformed header ({type(e).__name__}: {e})") from None


def _load(path: Path, raw: bytes, like) -> Checkpoint:
    header, meta, start = _read_header(path, raw)
    if "table_sha256" in meta and _table_hash(header) != meta["table_sha256"]:
        raise CheckpointError(f"{path}: corrupted header (tensor table sha256 mismatch)")
    version = int(meta.get("schema_version", -1))
    if version != SCHEMA_VERSION:
        raise CheckpointError(
            f"{path}: schema version {version}, this vinejax reads version {SCHEMA_VERSION}"
        )
    hashes = json.loads(meta["sha256"])
    if set(hashes) != set(header):
        missing = sorted(set(hashes) ^ set(header))
        raise CheckpointError(f"{path}: corrupted header; tensors and hashes differ at {missing}")
    tensors = {}
    for name, spec in header.items():
        begin, end = spec["data_offsets"]
        if start + end > len(raw):
            raise CheckpointError(f"{path}: truncated inside leaf {name!r}")
        blob = raw[start + begin : start + end]
        if io.sha256(blob) != hashes[name]:
            raise CheckpointError(f"{path}: leaf {name!r} is corrupted (sha256 mismatch)")
        dtype = _DTYPES[spec["dtype"]]
        tensors[name] = np.frombuffer(blob, dtype).reshape(spec["shape"])
    params = io.unflatten_dict(
        {k.removeprefix("params/"): v for k, v in tensors.items() if k.startswith("params/")}
    )
    stats = {
        k.removeprefix("norm_stats/"): v for k, v in tensors.items() if k.startswith("norm_stats/")
    }
    if like is not None:
        check_like(path, params, like)
    try:
        config = io.config_from_json(json.loads(meta["config"]))
    except (ImportError, AttributeError, TypeError) as e:
        raise CheckpointError(f"{path}: config cannot be rebuilt ({e})") from None
    return Checkpoint(
        params=params,
        config=config,
        norm_stats=io.unflatten_dict(stats) if stats else None,
        step=int(meta["step"]),
        schema_version=version,
        extra=json.loads(meta.get("extra", "{}")),
    )


def check_like(path, params, like) -> None:
    """Raises CheckpointError naming the first leaf whose presence, shape or dtype differs."""
    got, want = io.flatten_dict(params), io.flatten_dict(like)
    for name in sorted(set(want) | set(got)):
        if name not in got:
            raise CheckpointError(f"{path}: leaf 'params/{name}' is missing")
        if name not in want:
            raise CheckpointError(f"{path}: leaf 'params/{name}' is not in the model")
        g, w = got[name], want[name]
        if tuple(g.shape) != tuple(w.shape) or np.dtype(g.dtype) != np.dtype(w.dtype):
            raise CheckpointError(
                f"{path}: leaf 'params/{name}' has shape {tuple(g.shape)} {g.dtype}, "
                f"the config expects {tuple(w.shape)} {np.dtype(w.dtype)}"
            )
