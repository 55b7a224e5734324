"""Scale-out on JAX's own machinery: one device mesh, batches sharded on "data", params replicated.

The same program runs on 1 CPU, 1 GPU, all GPUs of a host and several hosts:

    initialize_distributed()             # several hosts: reads the launcher's variables; else a no-op
    mesh = make_mesh()                   # ("data", "model") over every device of every host
    layout = batch_layout(mesh, global_batch=256)   # 256 over the data axis: per_device, per_process
    train_step = data_parallel_step(step, mesh)     # step(params, opt_state, batch) as written for one device
    params, opt_state, metrics = train_step(params, opt_state, batch)

    run = sharded_jit(local, mesh, replicated=1, sharded=5)   # e.g. collect.sharded_rollout

Why these choices:
- Arrays with a leading batch axis (environment states and rollout inputs, dataset
  batches, search problems: all pytrees) are split along that axis over "data"
  (`shard_batch`); parameters and optimizer state are replicated (`put_params`), or with
  `model_min_size` their large matrices are split over "model" along the last axis (a
  memory layout for weights too big to copy to every device, not a tuned tensor-parallel
  plan; XLA inserts the collectives either way).
- Training is GSPMD: the step is jitted with its batch sharded and its params
  replicated, so the mean loss over the global batch differentiates into per-device
  gradients plus an all-reduce that XLA inserts; nothing in the step changes.
- Rollouts and searches are embarrassingly parallel (episodes and problems are
  independent), so they run under `jax.shard_map`: each device runs the unchanged
  single-device function on its own slice, with no communication and no reliance on
  sharding propagation through MJX's solver loops. Devices along "model" (if any) repeat
  their data slice's work.
- The mesh uses `AxisType.Auto` axes (jax.make_mesh's default is Explicit since JAX 0.7),
  the classic GSPMD semantics that arbitrary model and physics code compiles under.
- Several hosts (multi-controller JAX): every process runs the same script; arrays
  handed to `shard_batch` / `put_params` must hold the same global value on every
  process (JAX checks), or use `shard_host_batch` for a process's own slice of a batch.
  `to_host` gathers a global result back to numpy on every process.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Mapping

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA = "data"
MODEL = "model"

# ----------------------------------------------------------------------------- mesh


def make_mesh(data: int | None = None, model: int = 1, devices=None) -> Mesh:
    """A ("data", "model") mesh over `devices` (default: every device of every process).

    data: devices along the batch axis; None means all devices not used by `model`.
    model: devices along the parameter axis (1: parameters are replicated).
    data * model must equal the number of devices; pass `devices` to use a subset.
    """
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if n == 0:
        raise ValueError("make_mesh got an empty device list")
    for name, value in (("model", model), ("data", data)):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"make_mesh {name}={value!r}; expected an int >= 1")
    if data is None:
        if n % model:
            raise ValueError(
                f"make_mesh model={model} does not divide the {n} devices; "
                f"use a divisor of {n} or pass devices=..."
            )
        data = n // model
    if data * model != n:
        raise ValueError(
            f"make_mesh data={data}, model={model} needs data * model = {data * model} "
            f"devices; there are {n} (pass devices=... to use a subset)"
        )
    return jax.make_mesh((data, model), (DATA, MODEL), (AxisType.Auto,) * 2, devices=devices)


def _check_mesh(mesh) -> Mesh:
    if not isinstance(mesh, Mesh) or set(mesh.axis_names) != {DATA, MODEL}:
        names = getattr(mesh, "axis_names", type(mesh).__name__)
        raise ValueError(f"expected a mesh with axes ('data', 'model') from make_mesh; got {names}")
    return mesh


# ----------------------------------------------------------------------------- batch layout


@dataclasses.dataclass(frozen=True)
class BatchLayout:
    """How one global batch divides over the mesh.

    global_batch: examples (episodes, problems) per step over all devices and hosts.
    per_device: examples each device holds (devices along "model" hold the same ones).
    n_devices: devices along the "data" axis, global_batch = per_device * n_devices.
    per_process: examples this process feeds (its devices' data slices).
    """

    global_batch: int
    per_device: int
    n_devices: int
    per_process: int


def batch_layout(
    mesh: Mesh, *, global_batch: int | None = None, per_device: int | None = None
) -> BatchLayout:
    """The layout of a batch given by its global size or by its size per device (one of them).

    Raises ValueError if the global batch does not split evenly over the "data" axis.
    """
    mesh = _check_mesh(mesh)
    n = mesh.shape[DATA]
    if (global_batch is None) == (per_device is None):
        raise ValueError(
            f"batch_layout needs exactly one of global_batch={global_batch!r}, "
            f"per_device={per_device!r}"
        )
    name, value = (
        ("global_batch", global_batch) if per_device is None else ("per_device", per_device)
    )
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"batch_layout {name}={value!r}; expected an int >= 1")
    global_batch = int(value) if per_device is None else int(value) * n
    if global_batch % n:
        lower, upper = (global_batch // n) * n, (global_batch // n + 1) * n
        hint = f"{lower} or {upper}" if lower else f"{upper}"
        raise ValueError(
            f"global batch {global_batch} does not split over the {n} devices of the "
            f"'data' axis; use a multiple of {n} (e.g. {hint})"
        )
    me = jax.process_index()
    rows = {i for (i, _), d in np.ndenumerate(mesh.devices) if d.process_index == me}
    per = global_batch // n
    return BatchLayout(global_batch, per, n, per * len(rows))


def batch_size(tree) -> int:
    """The common leading size of every leaf of a batch pytree; ValueError naming a bad leaf."""
    sizes = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        name = jax.tree_util.keystr(path) or "the batch"
        if np.ndim(leaf) == 0:
            raise ValueError(
                f"batch leaf {name} is a scalar; every leaf needs a leading batch axis"
            )
        sizes.setdefault(int(np.shape(leaf)[0]), name)
    if not sizes:
        raise ValueError("the batch has no array leaves")
    if len(sizes) > 1:
        listed = ", ".join(f"{name}: {size}" for size, name in sizes.items())
        raise ValueError(f"batch leaves disagree on the leading batch size ({listed})")
    return next(iter(sizes))


# ----------------------------------------------------------------------------- placement


def _put(x, sharding: NamedSharding):
    if jax.process_count() > 1 and isinstance(x, jax.Array) and x.is_fully_addressable:
        # A process-local array: device_put takes a host value (and checks every process
        # passed the same one) but not a committed array living on this host only.
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = _put(jax.random.key_data(x), sharding)
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        x = np.asarray(x)
    return jax.device_put(x, sharding)


def shard_batch(tree, mesh: Mesh):
    """Splits every leaf of a batch pytree along its leading axis over "data".

    For anything with a leading batch axis: environment states (`EnvState` from a vmapped
    reset) and rollout inputs, dataset batches, search problems (`SearchRoot` with a
    leading problem axis) and their keys. Arrays already laid out so are returned as
    they are. Raises ValueError if the leaves disagree on the batch size or it does not
    split over the data axis.
    """
    mesh = _check_mesh(mesh)
    batch_layout(mesh, global_batch=batch_size(tree))
    sharding = NamedSharding(mesh, P(DATA))
    return jax.tree.map(lambda x: _put(x, sharding), tree)


def shard_host_batch(tree, mesh: Mesh):
    """Assembles a global batch from each process's own slice (multi-host data loading).

    Every process passes its `per_process` examples (see `batch_layout`), in the order
    of its devices along "data"; the result is one global array per leaf, split over
    "data". On one host this is `shard_batch`.
    """
    mesh = _check_mesh(mesh)
    local = batch_size(tree)
    me = jax.process_index()
    rows = sum(any(d.process_index == me for d in row) for row in mesh.devices)
    if rows == 0:
        raise ValueError(f"process {me} holds no device of the mesh; it cannot feed a batch")
    if local % rows:
        raise ValueError(
            f"a process batch of {local} does not split over this process's {rows} "
            f"data-axis devices; use a multiple of {rows}"
        )
    layout = batch_layout(mesh, per_device=local // rows)
    sharding = NamedSharding(mesh, P(DATA))

    def assemble(x):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            # keys travel as their data (numpy holds no key type), typed again after
            return jax.random.wrap_key_data(
                assemble(jax.random.key_data(x)), impl=jax.random.key_impl(x)
            )
        shape = (layout.global_batch,) + tuple(np.shape(x)[1:])
        return jax.make_array_from_process_local_data(sharding, np.asarray(x), shape)

    return jax.tree.map(assemble, tree)


def param_shardings(tree, mesh: Mesh, model_min_size: int | None = None):
    """A NamedSharding per leaf: replicated, or split over "model" if large.

    With model_min_size, a leaf with ndim >= 2 and at least that many elements whose
    last axis divides over "model" is split along that axis (matrices [d_in, d_out],
    layer-stacked [L, d_in, d_out], embedding tables [V, D]); every other leaf is
    replicated. The rule reads shapes only, so the AdamW moments of a weight get the
    weight's sharding.
    """
    mesh = _check_mesh(mesh)
    if model_min_size is not None and (
        isinstance(model_min_size, bool)
        or not isinstance(model_min_size, int)
        or model_min_size < 1
    ):
        raise ValueError(f"model_min_size={model_min_size!r}; expected None or an int >= 1")
    m = mesh.shape[MODEL]

    def spec(x):
        shape = np.shape(x)
        split = (
            model_min_size is not None
            and m > 1
            and len(shape) >= 2
            and int(np.prod(shape)) >= model_min_size
            and shape[-1] % m == 0
        )
        return NamedSharding(mesh, P(*([None] * (len(shape) - 1)), MODEL) if split else P())

    return jax.tree.map(spec, tree)


def put_params(tree, mesh: Mesh, model_min_size: int | None = None):
    """Places parameters (or optimizer state) by `param_shardings`: replicated by default."""
    return jax.tree.map(_put, tree, param_shardings(tree, mesh, model_min_size))


def replicate(tree, mesh: Mesh):
    """A full copy of every leaf on every device of the mesh."""
    return put_params(tree, mesh)


def to_host(tree):
    """numpy copies of (possibly multi-host) global arrays, whole on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)


# ----------------------------------------------------------------------------- training


def data_parallel_step(
    step: Callable,
    mesh: Mesh | None = None,
    *,
    model_min_size: int | None = None,
    donate: bool = False,
) -> Callable:
    """Jits a pure step(params, opt_state, batch) -> (params, opt_state, metrics) for the mesh.

    The batch (a pytree with a leading batch axis) is split over "data"; params and
    optimizer state are replicated (or split by `param_shardings` with model_min_size)
    and come back laid out the same way, metrics replicated. A step whose loss is the
    mean over its batch computes the same update as on one device over the whole global
    batch: XLA turns the gradient of the sharded mean into per-device gradients and an
    all-reduce. mesh=None means `make_mesh()` over all devices. donate=True donates
    params and optimizer state (saves their memory on GPU; the inputs are invalid
    afterwards).

    Returns train(params, opt_state, batch), which first places its arguments (a no-op
    for arrays already placed, e.g. the previous step's results).
    """
    mesh = _check_mesh(make_mesh() if mesh is None else mesh)
    replicated = NamedSharding(mesh, P())

    def laid_out(params, opt_state, batch):
        params, opt_state, metrics = step(params, opt_state, batch)
        constrain = jax.lax.with_sharding_constraint
        return (
            constrain(params, param_shardings(params, mesh, model_min_size)),
            constrain(opt_state, param_shardings(opt_state, mesh, model_min_size)),
            constrain(metrics, replicated),
        )

    jitted = jax.jit(laid_out, donate_argnums=(0, 1) if donate else ())

    @functools.wraps(step)
    def train(params, opt_state, batch):
        return jitted(
            put_params(params, mesh, model_min_size),
            put_params(opt_state, mesh, model_min_size),
            shard_batch(batch, mesh),
        )

    return train


# ----------------------------------------------------------------------------- rollouts and search


def sharded_jit(local: Callable, mesh: Mesh, replicated: int, sharded: int):
    """jit(shard_map(local)): the first `replicated` arguments are replicated, the next
    `sharded` split along their leading axis over "data"; every output is per-example.

    For embarrassingly parallel batch functions (rollouts, searches): each device runs
    the unchanged single-device `local` on its slice, with no communication. Callers
    cache the program per static configuration (a new `local` is a new compile).
    """
    # check_vma=False: MJX's internals need not be written for shard_map's replication
    # checker; outputs are per-example, so P("data") is right by construction.
    mapped = jax.shard_map(
        local,
        mesh=_check_mesh(mesh),
        in_specs=(P(),) * replicated + (P(DATA),) * sharded,
        out_specs=P(DATA),
        check_vma=False,
    )
    return jax.jit(mapped)


# ----------------------------------------------------------------------------- several hosts


@dataclasses.dataclass(frozen=True)
class DistributedConfig:
    """Where this process sits in a multi-process run, as read from the environment.

    source: "single" (one process: nothing to initialise), "explicit" (the coordinator
      variables), "slurm" (srun), "openmpi" (mpirun).
    coordinator_address: host:port of process 0; None lets JAX derive it from the
      cluster environment (SLURM's node list, Open MPI's launcher URI).
    """

    source: str
    num_processes: int
    process_id: int
    coordinator_address: str | None = None


# JAX's own variable first, then the common unprefixed one.
_EXPLICIT = {
    "coordinator_address": ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS"),
    "num_processes": ("JAX_NUM_PROCESSES", "NUM_PROCESSES"),
    "process_id": ("JAX_PROCESS_ID", "PROCESS_ID"),
}
# The variables JAX's cluster detection requires (jax/_src/clusters/slurm_cluster.py).
_SLURM = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
_OMPI_URI = "OMPI_MCA_orte_hnp_uri"  # Open MPI <= 4 (mpirun); JAX parses the launcher from it


def distributed_config(env: Mapping[str, str] | None = None) -> DistributedConfig:
    """Reads the process layout from environment variables (default: os.environ).

    In order of precedence:
    - explicit: JAX_COORDINATOR_ADDRESS / COORDINATOR_ADDRESS (host:port of process 0),
      JAX_NUM_PROCESSES / NUM_PROCESSES, JAX_PROCESS_ID / PROCESS_ID; a count or id left
      unset (or the address, under a launcher) is taken from SLURM or Open MPI;
    - SLURM (srun): SLURM_NTASKS, SLURM_PROCID, the coordinator on the first node;
    - Open MPI (mpirun): OMPI_COMM_WORLD_SIZE, OMPI_COMM_WORLD_RANK;
    - otherwise one process.
    Raises ValueError on malformed, conflicting or incomplete values.
    """
    env = os.environ if env is None else env

    def explicit(field):
        """(variable, value) of an explicit setting, or (None, None)."""
        values = {n: env[n] for n in _EXPLICIT[field] if env.get(n, "") != ""}
        if len(set(values.values())) > 1:
            listed = ", ".join(f"{n}={v!r}" for n, v in values.items())
            raise ValueError(f"conflicting {field} variables: {listed}")
        return next(iter(values.items()), (None, None))

    launcher, count, pid = None, (None, None), (None, None)
    if all(v in env for v in _SLURM):
        launcher = "slurm"
        count, pid = ("SLURM_NTASKS", env["SLURM_NTASKS"]), ("SLURM_PROCID", env["SLURM_PROCID"])
    elif "OMPI_COMM_WORLD_SIZE" in env and "OMPI_COMM_WORLD_RANK" in env:
        launcher = "openmpi"
        count = ("OMPI_COMM_WORLD_SIZE", env["OMPI_COMM_WORLD_SIZE"])
        pid = ("OMPI_COMM_WORLD_RANK", env["OMPI_COMM_WORLD_RANK"])

    address_var, address = explicit("coordinator_address")
    given = [explicit("num_processes"), explicit("process_id")]
    source = "explicit" if address or any(v for _, v in given) else launcher
    if source is None:
        return DistributedConfig("single", 1, 0)
    count = given[0] if given[0][1] is not None else count
    pid = given[1] if given[1][1] is not None else pid
    missing = [
        " / ".join(_EXPLICIT[f])
        for f, (_, v) in (("num_processes", count), ("process_id", pid))
        if v is None
    ]
    if missing:
        raise ValueError(f"incomplete distributed setup: {' and '.join(missing)} not set")
    n, i = _int_var(*count, floor=1), _int_var(*pid, floor=0)
    if i >= n:
        raise ValueError(f"{pid[0]}={i} is not below {count[0]}={n}")
    if n == 1:
        return DistributedConfig("single", 1, 0, address)
    if address is None:
        if launcher is None:
            raise ValueError(
                f"{count[0]}={n} needs the coordinator: set COORDINATOR_ADDRESS=host:port of process 0"
            )
        if launcher == "openmpi" and _OMPI_URI not in env:
            # Open MPI 5 launches through PMIx, which JAX's cluster detection does not read.
            raise ValueError(
                f"Open MPI run of {n} processes without {_OMPI_URI} (Open MPI >= 5): "
                "set COORDINATOR_ADDRESS=host:port of rank 0"
            )
    elif ":" not in address or not address.rsplit(":", 1)[1].isdigit():
        raise ValueError(f"{address_var}={address!r}; expected host:port")
    return DistributedConfig(source, n, i, address)


def _int_var(name: str, value: str, floor: int) -> int:
    try:
        out = int(value)
    except ValueError:
        out = None
    if out is None or out < floor:
        raise ValueError(f"{name}={value!r}; expected an int >= {floor}")
    return out


def initialize_distributed(env: Mapping[str, str] | None = None) -> DistributedConfig:
    """Joins a multi-process run (`jax.distributed.initialize`); a no-op for one process.

    Call once, first thing in a script, before any other JAX call: afterwards
    `jax.devices()` lists the devices of every host and `make_mesh()` spans them all.
    See `distributed_config` for the variables read. Returns the layout it used.
    """
    cfg = distributed_config(env)
    if cfg.num_processes > 1:
        jax.distributed.initialize(
            coordinator_address=cfg.coordinator_address,
            num_processes=cfg.num_processes,
            process_id=cfg.process_id,
        )
    return cfg
