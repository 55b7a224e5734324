"""Host calls that the persistent compilation cache can keep.

`jax.pure_callback` embeds a reference to a live Python object in the compiled program,
so JAX never writes such a program to its persistent cache: every process compiles the
C engine's rollouts again (12-20 s each on a CPU). `call` instead lowers to an XLA FFI
custom call of one target, `vinejax_host_call`, whose only attribute is a string key;
the handler (a ctypes function, registered once per process) looks the key up among
the functions bound with `bind` and runs it on the call's buffers. The program then
names no Python object, and a cached program finds the function its key names in any
process that bound it before calling (tracing a call binds it).

The handler reads XLA's FFI call frame (xla/ffi/api/c_api.h, API version 0.x: the
struct layouts below are that header's, which XLA keeps binary-compatible within a
major version).
"""

from __future__ import annotations

import ctypes
import math
import threading
from collections.abc import Callable

import jax
import numpy as np

TARGET = "vinejax_host_call"
_FFI_API = (0, 1)  # the version the handler declares: XLA takes an older minor of its major

_functions: dict[str, Callable] = {}  # key -> host function (process-wide, like JAX's own)
_registered = False
_register_lock = threading.Lock()

# XLA_FFI_DataType -> numpy dtype (the types host calls here exchange)
_DTYPES = {
    1: np.dtype(np.bool_),
    2: np.dtype(np.int8),
    4: np.dtype(np.int32),
    5: np.dtype(np.int64),
    6: np.dtype(np.uint8),
    8: np.dtype(np.uint32),
    11: np.dtype(np.float32),
    12: np.dtype(np.float64),
}
_METADATA_EXTENSION, _EXECUTE, _STRING_ATTR = 1, 3, 4
_INTERNAL_ERROR = 13


class _Extension(ctypes.Structure):
    pass


_Extension._fields_ = [
    ("struct_size", ctypes.c_size_t),
    ("type", ctypes.c_int),
    ("next", ctypes.POINTER(_Extension)),
]


class _Version(ctypes.Structure):
    _fields_ = [
        ("struct_size", ctypes.c_size_t),
        ("extension_start", ctypes.c_void_p),
        ("major", ctypes.c_int),
        ("minor", ctypes.c_int),
    ]


class _Metadata(ctypes.Structure):
    _fields_ = [
        ("struct_size", ctypes.c_size_t),
        ("api_version", _Version),
        ("traits", ctypes.c_uint32),
        ("state_type_id", ctypes.c_int64),
    ]


class _MetadataExtension(ctypes.Structure):
    _fields_ = [("base", _Extension), ("metadata", ctypes.POINTER(_Metadata))]


class _Buffer(ctypes.Structure):
    _fields_ = [
        ("struct_size", ctypes.c_size_t),
        ("extension_start", ctypes.c_void_p),
        ("dtype", ctypes.c_int),
        ("data", ctypes.c_void_p),
        ("rank", ctypes.c_int64),
        ("dims", ctypes.POINTER(ctypes.c_int64)),
    ]


class _Buffers(ctypes.Structure):  # XLA_FFI_Args and XLA_FFI_Rets share this layout
    _fields_ = [
        ("struct_size", ctypes.c_size_t),
        ("extension_start", ctypes.c_void_p),
        ("size", ctypes.c_int64),
        ("types", ctypes.POINTER(ctypes.c_int)),
        ("items", ctypes.POINTER(ctypes.c_void_p)),
    ]


class _ByteSpan(ctypes.Structure):
    _fields_ = [("ptr", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class _Attrs(ctypes.Structure):
    _fields_ = [
        ("struct_size", ctypes.c_size_t),
        ("extension_start", ctypes.c_void_p),
        ("size", ctypes.c_int64),
        ("types", ctypes.POINTER(ctypes.c_int)),
        ("names", ctypes.POINTER(ctypes.POINTER(_ByteSpan))),
        ("attrs", ctypes.POINTER(ctypes.c_void_p)),
    ]


class _CallFrame(ctypes.Structure):
    _fields_ = [
        ("struct_size", ctypes.c_size_t),
        ("extension_start", ctypes.POINTER(_Extension)),
        ("api", ctypes.c_void_p),
        ("ctx", ctypes.c_void_p),
        ("stage", ctypes.c_int),
        ("args", _Buffers),
        ("rets", _Buffers),
        ("attrs", _Attrs),
        ("future", ctypes.c_void_p),
    ]


class _ErrorCreateArgs(ctypes.Structure):
    _fields_ = [
        ("struct_size", ctypes.c_size_t),
        ("extension_start", ctypes.c_void_p),
        ("message", ctypes.c_char_p),
        ("errc", ctypes.c_int),
    ]


_ErrorCreate = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_ErrorCreateArgs))


class _Api(ctypes.Structure):  # the head of XLA_FFI_Api: what the handler calls
    _fields_ = [
        ("struct_size", ctypes.c_size_t),
        ("extension_start", ctypes.c_void_p),
        ("api_version", _Version),
        ("internal_api", ctypes.c_void_p),
        ("error_create", _ErrorCreate),
    ]


def _string(span: _ByteSpan) -> str:
    return ctypes.string_at(span.ptr, span.len).decode()


def _array(address: int) -> np.ndarray:
    """A numpy view of one XLA_FFI_Buffer (no copy)."""
    b = _Buffer.from_address(address)
    dtype = _DTYPES.get(b.dtype)
    if dtype is None:
        raise TypeError(f"host call: unsupported XLA_FFI_DataType {b.dtype}")
    shape = tuple(b.dims[i] for i in range(b.rank))
    size = math.prod(shape)
    if size == 0:
        return np.zeros(shape, dtype)
    raw = (ctypes.c_char * (size * dtype.itemsize)).from_address(b.data)
    return np.frombuffer(raw, dtype).reshape(shape)


def _key(frame: _CallFrame) -> str:
    attrs = frame.attrs
    for i in range(attrs.size):
        if _string(attrs.names[i].contents) == "key" and attrs.types[i] == _STRING_ATTR:
            return _string(_ByteSpan.from_address(attrs.attrs[i]))
    raise ValueError(f"{TARGET}: the call has no string attribute 'key'")


def _run(frame: _CallFrame) -> None:
    key = _key(frame)
    fn = _functions.get(key)
    if fn is None:
        raise LookupError(f"{TARGET}: no host function is bound to {key!r} in this process")
    args = [_array(frame.args.items[i]) for i in range(frame.args.size)]
    rets = [_array(frame.rets.items[i]) for i in range(frame.rets.size)]
    results = fn(*args)
    if len(results) != len(rets):
        raise ValueError(f"{key}: returned {len(results)} arrays, the call expects {len(rets)}")
    for i, (ret, value) in enumerate(zip(rets, results)):
        value = np.asarray(value)
        if value.shape != ret.shape:
            raise ValueError(f"{key}: result {i} has shape {value.shape}, expected {ret.shape}")
        if value.dtype != ret.dtype:  # a silent cast would hide a host function's bug
            raise TypeError(f"{key}: result {i} has dtype {value.dtype}, expected {ret.dtype}")
        ret[...] = value


def _error(frame: _CallFrame, message: str) -> int:
    api = _Api.from_address(frame.api)
    args = _ErrorCreateArgs(
        ctypes.sizeof(_ErrorCreateArgs), None, message.encode(), _INTERNAL_ERROR
    )
    return api.error_create(ctypes.byref(args))


@ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_CallFrame))
def _handler(frame_ptr):
    frame = frame_ptr.contents
    ext = frame.extension_start
    if ext and ext.contents.type == _METADATA_EXTENSION:  # XLA asks which API we speak
        metadata = ctypes.cast(ext, ctypes.POINTER(_MetadataExtension)).contents.metadata
        metadata.contents.api_version = _Version(ctypes.sizeof(_Version), None, *_FFI_API)
        metadata.contents.traits = 0
        return None
    if frame.stage != _EXECUTE:
        return None
    try:
        _run(frame)
    except BaseException as e:  # an exception must not cross the C boundary
        return _error(frame, f"{type(e).__name__}: {e}")
    return None


def _register() -> None:
    global _registered
    with _register_lock:
        if not _registered:
            jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(_handler), platform="cpu")
            _registered = True


def bind(key: str, fn: Callable) -> None:
    """Makes `key` name `fn` in this process: fn(*numpy arrays) -> sequence of arrays."""
    _register()
    _functions[key] = fn


def call(key: str, fn: Callable, result_shapes, *args, vmap_method: str = "broadcast_all"):
    """fn(*args) on the host, inside a jitted program: like `jax.pure_callback` with a
    flat list of array arguments and results, but the program names only `key`, so it
    is cacheable. The key must identify fn's behaviour (equal keys, the same results
    for the same inputs): a program cached by another process calls whatever fn this
    process bound to its key. fn's arguments are views of XLA's buffers, valid during
    the call. Programs for an accelerator (the default device is not a CPU) fall back
    to `jax.pure_callback`, which moves the arrays to the host and back. Returns a list
    of arrays shaped as result_shapes."""
    result_shapes = list(result_shapes)
    if _default_platform() != "cpu":
        return list(
            jax.pure_callback(
                lambda *a: tuple(fn(*a)), result_shapes, *args, vmap_method=vmap_method
            )
        )
    bind(key, fn)
    return jax.ffi.ffi_call(TARGET, result_shapes, vmap_method=vmap_method)(*args, key=key)


def _default_platform() -> str:
    device = jax.config.jax_default_device  # a Device, a platform name or None
    if device is None:
        return jax.default_backend()
    return device if isinstance(device, str) else device.platform
