"""Small file and pytree utilities shared by checkpoints and datasets."""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import hashlib
import importlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

_TEMP_SUFFIX = ".tmp"


def is_temporary(name: str) -> bool:
    """Whether a file name is one of `atomic_write_bytes`'s temporary files (a write that
    was interrupted leaves one)."""
    return name.startswith(".") and name.endswith(_TEMP_SUFFIX)


def atomic_write_bytes(path: str | os.PathLike, chunks) -> None:
    """Writes `chunks` (bytes or an iterable of bytes) to path via temp file + fsync + rename.

    A reader sees either the old file or the complete new one, never a partial write. The
    file is readable as the umask allows (mkstemp alone would leave it 0600, unreadable to
    a group sharing a dataset or checkpoint).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(chunks, (bytes, bytearray, memoryview)):
        chunks = [chunks]
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=_TEMP_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            for chunk in chunks:
                f.write(chunk)
            f.flush()
            os.fchmod(f.fileno(), 0o666 & ~umask())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def fsync_dir(path: str | os.PathLike) -> None:
    """Makes renames inside a directory durable."""
    dir_fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def umask() -> int:
    """The process umask, read without changing it where /proc allows (os.umask can only
    be read by setting it, which races with other threads creating files)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_AT_FDCWD, _RENAME_EXCHANGE = -100, 2


def exchange(a: str | os.PathLike, b: str | os.PathLike) -> None:
    """Swaps two existing paths (directories or files) in one step.

    On Linux this is renameat2(RENAME_EXCHANGE): there is no moment at which either name
    is missing. Elsewhere (or on a file system without it) three renames, so a crash
    between them leaves `a`'s old contents under a `.swap-` name beside it.
    """
    a, b = Path(a), Path(b)
    rename2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if rename2 is not None:
        rename2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p]
        rename2.argtypes += [ctypes.c_uint]
        if rename2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
            fsync_dir(a.parent)
            return
        err = ctypes.get_errno()
        if err not in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
            raise OSError(err, os.strerror(err), str(a), None, str(b))
    aside = a.with_name(f".{a.name}.swap-{os.getpid()}")
    os.rename(a, aside)
    os.rename(b, a)
    os.rename(aside, b)
    fsync_dir(a.parent)


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    atomic_write_bytes(path, json.dumps(obj, indent=2, sort_keys=True).encode())


def sha256(data: bytes | memoryview) -> str:
    return hashlib.sha256(data).hexdigest()


def flatten_dict(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dict of arrays -> {"a/b/c": array}. Only dicts nest; anything else is a leaf."""
    out = {}
    for key in sorted(tree):
        if "/" in str(key):
            raise ValueError(f"key {key!r} under {prefix or 'the root'!r} may not contain '/'")
        name = f"{prefix}/{key}" if prefix else str(key)
        value = tree[key]
        if isinstance(value, dict):
            out.update(flatten_dict(value, name))
        else:
            out[name] = value
    return out


def unflatten_dict(flat: dict[str, np.ndarray]) -> dict:
    out: dict = {}
    for name, value in flat.items():
        *parents, leaf = name.split("/")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


# ----------------------------------------------------------------------------- configs as JSON

_DATACLASS_KEY = "__dataclass__"


def config_to_json(cfg):
    """Frozen dataclasses (nested) -> JSON-able dicts tagged with their class."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        out = {_DATACLASS_KEY: f"{type(cfg).__module__}:{type(cfg).__qualname__}"}
        for f in dataclasses.fields(cfg):
            out[f.name] = config_to_json(getattr(cfg, f.name))
        return out
    if isinstance(cfg, (list, tuple)):
        return [config_to_json(x) for x in cfg]
    if isinstance(cfg, dict):
        return {str(k): config_to_json(v) for k, v in cfg.items()}
    if isinstance(cfg, (np.generic,)):
        return cfg.item()
    return cfg


def config_from_json(obj):
    """Inverse of `config_to_json`; rebuilds vinejax dataclasses (lists become tuples in them)."""
    if isinstance(obj, dict) and _DATACLASS_KEY in obj:
        module, _, name = obj[_DATACLASS_KEY].partition(":")
        if not module.startswith("vinejax"):
            raise ValueError(
                f"refusing to rebuild config class {obj[_DATACLASS_KEY]!r} outside vinejax"
            )
        cls = getattr(importlib.import_module(module), name)
        kwargs = {}
        for k, v in obj.items():
            if k == _DATACLASS_KEY:
                continue
            v = config_from_json(v)
            kwargs[k] = tuple(v) if isinstance(v, list) else v
        return cls(**kwargs)
    if isinstance(obj, list):
        return [config_from_json(x) for x in obj]
    if isinstance(obj, dict):
        return {k: config_from_json(v) for k, v in obj.items()}
    return obj
