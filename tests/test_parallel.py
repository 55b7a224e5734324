"""vinejax.parallel: meshes, batch layouts, sharded training / rollouts / search, several hosts.

Argument checks and the environment parsing of `initialize_distributed` run in this
process (one CPU device). Everything that needs several devices runs in a fresh
process with 8 forced CPU devices (tests/parallel_checks.py; JAX fixes its device
count when the backend starts, and this process has started it), or in two processes
of 4 devices joined by `jax.distributed` on localhost.
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import parallel

CHECKS = Path(__file__).with_name("parallel_checks.py")


def _command(check: str, devices: int) -> list[str]:
    return [sys.executable, str(CHECKS), check, "--devices", str(devices)]


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in _LAUNCHER_VARS}
    return {**env, "JAX_PLATFORMS": "cpu", **extra}


def _parse(name: str, proc) -> dict:
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-6000:]}"
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert lines, f"{name} printed no RESULT line:\n{proc.stdout[-2000:]}"
    return json.loads(lines[-1][len("RESULT ") :])


def run_check(check: str, timeout: float, devices: int = 8) -> dict:
    proc = subprocess.run(
        _command(check, devices), env=_env(), capture_output=True, text=True, timeout=timeout
    )
    return _parse(check, proc)


_LAUNCHER_VARS = {
    *(v for names in parallel._EXPLICIT.values() for v in names),
    *parallel._SLURM,
    "OMPI_COMM_WORLD_SIZE",
    "OMPI_COMM_WORLD_RANK",
    parallel._OMPI_URI,
}


# ----------------------------------------------------------------------------- mesh (in process)


def test_make_mesh_spans_every_device_on_the_data_axis_by_default():
    mesh = parallel.make_mesh()
    assert mesh.axis_names == ("data", "model")
    assert dict(mesh.shape) == {"data": len(jax.devices()), "model": 1}


def test_make_mesh_rejects_sizes_that_do_not_match_the_device_count():
    n = len(jax.devices())
    with pytest.raises(ValueError, match=rf"data \* model = {2 * n} devices; there are {n}"):
        parallel.make_mesh(data=2 * n)
    with pytest.raises(ValueError, match=rf"model={n + 1} does not divide the {n} devices"):
        parallel.make_mesh(model=n + 1)


@pytest.mark.parametrize("bad", [{"model": 0}, {"data": -1}, {"data": 1.0}, {"model": True}])
def test_make_mesh_rejects_sizes_that_are_not_positive_ints(bad):
    ((name, value),) = bad.items()
    with pytest.raises(ValueError, match=rf"make_mesh {name}={value!r}; expected an int >= 1"):
        parallel.make_mesh(**bad)


def test_make_mesh_rejects_an_empty_device_list():
    with pytest.raises(ValueError, match="empty device list"):
        parallel.make_mesh(devices=[])


def test_helpers_reject_a_mesh_without_data_and_model_axes():
    other = jax.make_mesh((len(jax.devices()),), ("batch",))
    with pytest.raises(ValueError, match=r"axes \('data', 'model'\).*\('batch',\)"):
        parallel.batch_layout(other, global_batch=4)


# ----------------------------------------------------------------------------- batches (in process)


def test_batch_layout_from_global_or_per_device_size():
    mesh = parallel.make_mesh()
    n = mesh.shape["data"]
    assert parallel.batch_layout(mesh, global_batch=5 * n) == parallel.BatchLayout(
        5 * n, 5, n, 5 * n
    )
    assert parallel.batch_layout(mesh, per_device=3) == parallel.BatchLayout(3 * n, 3, n, 3 * n)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({}, "exactly one of global_batch=None, per_device=None"),
        ({"global_batch": 4, "per_device": 4}, "exactly one of global_batch=4, per_device=4"),
        ({"global_batch": 0}, "global_batch=0; expected an int >= 1"),
        ({"per_device": -2}, "per_device=-2; expected an int >= 1"),
        ({"global_batch": 4.0}, "global_batch=4.0; expected an int >= 1"),
        ({"global_batch": True}, "global_batch=True; expected an int >= 1"),
    ],
)
def test_batch_layout_rejects_bad_sizes(kwargs, message):
    with pytest.raises(ValueError, match=message):
        parallel.batch_layout(parallel.make_mesh(), **kwargs)


def test_batch_size_is_the_common_leading_size():
    assert parallel.batch_size({"a": np.zeros((6, 2)), "b": [np.zeros(6, bool)]}) == 6


def test_batch_size_names_a_scalar_leaf():
    with pytest.raises(ValueError, match=r"batch leaf \['info'\]\['step'\] is a scalar"):
        parallel.batch_size({"obs": np.zeros((4, 3)), "info": {"step": np.int32(0)}})


def test_batch_size_names_leaves_that_disagree():
    with pytest.raises(ValueError, match=r"disagree.*\['action'\]: 5, \['obs'\]: 4"):
        parallel.batch_size({"obs": np.zeros((4, 3)), "action": np.zeros((5, 7))})


def test_batch_size_rejects_a_tree_without_arrays():
    with pytest.raises(ValueError, match="no array leaves"):
        parallel.batch_size({"a": None})


@pytest.mark.parametrize("shard", [parallel.shard_batch, parallel.shard_host_batch])
def test_shard_batch_keeps_values_dtypes_and_keys(shard):
    """On one host, shard_host_batch is shard_batch, typed PRNG keys included."""
    mesh = parallel.make_mesh()
    n = mesh.shape["data"]
    batch = {
        "keys": jax.random.split(jax.random.key(0), 2 * n),
        "obs": jnp.arange(2 * n * 3, dtype=jnp.float32).reshape(2 * n, 3),
        "done": np.arange(2 * n) % 2 == 0,
    }
    out = shard(batch, mesh)
    for name in ("obs", "done"):
        assert out[name].dtype == np.asarray(batch[name]).dtype
        np.testing.assert_array_equal(out[name], batch[name])
        assert out[name].sharding.spec == jax.sharding.PartitionSpec("data")
    assert jax.random.key_impl(out["keys"]) == jax.random.key_impl(batch["keys"])
    np.testing.assert_array_equal(
        jax.random.key_data(out["keys"]), jax.random.key_data(batch["keys"])
    )


def test_param_shardings_replicate_without_a_model_axis():
    mesh = parallel.make_mesh()
    params = {"w": jnp.zeros((64, 64)), "b": jnp.zeros(64)}
    shardings = parallel.param_shardings(params, mesh, model_min_size=1)
    assert all(s.is_fully_replicated for s in jax.tree.leaves(shardings))
    placed = parallel.put_params(params, mesh)
    assert all(x.sharding.is_fully_replicated for x in jax.tree.leaves(placed))


@pytest.mark.parametrize("bad", [0, -5, 2.0, True])
def test_param_shardings_reject_a_bad_threshold(bad):
    with pytest.raises(ValueError, match=rf"model_min_size={bad!r}; expected None or an int >= 1"):
        parallel.param_shardings({"w": jnp.zeros((2, 2))}, parallel.make_mesh(), bad)


# ----------------------------------------------------------------------------- several hosts (in process)

ADDRESS = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234"}
SLURM = {
    "SLURM_JOB_ID": "77",
    "SLURM_STEP_NODELIST": "node[001-004]",
    "SLURM_NTASKS": "4",
    "SLURM_PROCID": "3",
    "SLURM_LOCALID": "0",
}


@pytest.mark.parametrize(
    "env, expected",
    [
        ({}, ("single", 1, 0, None)),
        (
            {**ADDRESS, "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"},
            ("explicit", 2, 1, "10.0.0.1:1234"),
        ),
        (
            {"COORDINATOR_ADDRESS": "h:9", "NUM_PROCESSES": "3", "PROCESS_ID": "0"},
            ("explicit", 3, 0, "h:9"),
        ),
        (SLURM, ("slurm", 4, 3, None)),
        ({**SLURM, **ADDRESS}, ("explicit", 4, 3, "10.0.0.1:1234")),
        ({**SLURM, "SLURM_NTASKS": "1", "SLURM_PROCID": "0"}, ("single", 1, 0, None)),
        ({"SLURM_JOB_ID": "77", "SLURM_NTASKS": "4"}, ("single", 1, 0, None)),  # salloc shell
        (
            {
                "OMPI_COMM_WORLD_SIZE": "2",
                "OMPI_COMM_WORLD_RANK": "1",
                parallel._OMPI_URI: "1;tcp://h:1",
            },
            ("openmpi", 2, 1, None),
        ),
        ({"NUM_PROCESSES": "1", "PROCESS_ID": "0"}, ("single", 1, 0, None)),
    ],
)
def test_distributed_config_reads_the_launcher_variables(env, expected):
    cfg = parallel.distributed_config(env)
    assert (cfg.source, cfg.num_processes, cfg.process_id, cfg.coordinator_address) == expected


@pytest.mark.parametrize(
    "env, message",
    [
        ({"JAX_PROCESS_ID": "0", "PROCESS_ID": "1"}, "conflicting process_id variables"),
        ({"NUM_PROCESSES": "2", "PROCESS_ID": "0"}, "NUM_PROCESSES=2 needs the coordinator"),
        (ADDRESS, "NUM_PROCESSES and JAX_PROCESS_ID / PROCESS_ID not set"),
        ({**ADDRESS, "NUM_PROCESSES": "2", "PROCESS_ID": "2"}, "PROCESS_ID=2 is not below"),
        ({**ADDRESS, "NUM_PROCESSES": "two", "PROCESS_ID": "0"}, "NUM_PROCESSES='two'; expected"),
        ({**ADDRESS, "NUM_PROCESSES": "2", "PROCESS_ID": "-1"}, "PROCESS_ID='-1'; expected"),
        (
            {"JAX_COORDINATOR_ADDRESS": "localhost", "NUM_PROCESSES": "2", "PROCESS_ID": "0"},
            "JAX_COORDINATOR_ADDRESS='localhost'; expected host:port",
        ),
        ({"OMPI_COMM_WORLD_SIZE": "2", "OMPI_COMM_WORLD_RANK": "0"}, "Open MPI >= 5"),
    ],
)
def test_distributed_config_rejects_bad_setups(env, message):
    with pytest.raises(ValueError, match=message):
        parallel.distributed_config(env)


def test_initialize_distributed_is_a_no_op_on_one_host():
    assert parallel.initialize_distributed({}) == parallel.DistributedConfig("single", 1, 0)
    assert jax.process_count() == 1


# ----------------------------------------------------------------------------- 8 devices


@pytest.fixture(scope="module")
def layout_check():
    return run_check("layout", timeout=300)


def test_batch_layout_on_eight_devices(layout_check):
    assert layout_check["n_devices"] == 8
    assert layout_check["layout"] == [24, 3, 8, 24]  # global, per device, data devices, per process
    assert layout_check["layout_model2"] == [12, 3, 4, 12]  # model=2 leaves 4 data devices


def test_batch_layout_errors_name_the_batch_and_a_fix(layout_check):
    errors = layout_check["errors"]
    assert errors["indivisible_batch"] == (
        "global batch 12 does not split over the 8 devices of the 'data' axis; "
        "use a multiple of 8 (e.g. 8 or 16)"
    )
    assert "use a multiple of 8 (e.g. 8)" in errors["small_batch"]
    assert errors["indivisible_shard"].startswith("global batch 6 does not split")
    assert "model=3 does not divide the 8 devices" in errors["bad_model"]
    assert "data * model = 6 devices; there are 8" in errors["bad_product"]


def test_shard_batch_gives_each_device_its_rows(layout_check):
    assert layout_check["shard_spec"] == ["data"]
    assert layout_check["shard_rows"] == list(range(8))
    assert layout_check["to_host"] == np.arange(16.0).reshape(8, 2).tolist()


@pytest.fixture(scope="module")
def train_check():
    return run_check("train", timeout=600)


def test_data_parallel_step_matches_the_single_device_step(train_check):
    run = train_check["data"]
    assert train_check["n_devices"] == 8 and run["batch_rows"] == 2  # 16 examples, 2 per device
    assert run["max_param_diff"] < 1e-5 < 1e-3 < run["update_size"]
    np.testing.assert_allclose(run["losses"], run["ref_losses"], rtol=1e-5)


def test_data_parallel_step_keeps_params_and_opt_state_replicated(train_check):
    assert train_check["data"]["replicated"]


def test_model_axis_splits_large_matrices_and_their_moments(train_check):
    run = train_check["model"]
    assert run["batch_rows"] == 4  # 4 data devices
    assert run["up_spec"] == [None, None, "model"]  # [layers, d_model, d_ff]
    assert run["up_mu_spec"] == run["up_spec"]
    assert run["norm_spec"] == []  # small and 1-D: replicated
    assert run["max_param_diff"] < 1e-5 < 1e-3 < run["update_size"]
    np.testing.assert_allclose(run["losses"], run["ref_losses"], rtol=1e-5)


@pytest.fixture(scope="module")
def search_check():
    return run_check("search", timeout=600)


@pytest.mark.parametrize("variant", ["search", "dfs"])
def test_sharded_search_returns_the_unsharded_plans_and_trees(search_check, variant):
    run = search_check[variant]
    assert run["equal"]  # every field of every plan and tree, exactly
    assert run["plan_spec"] == ["data"] and run["shard_rows"] == 2  # 16 problems, 2 per device
    assert run["distinct_plans"] == 16 and run["max_nodes"] > 1  # not a vacuous comparison


def test_sharded_search_passes_each_problem_its_own_key(search_check):
    assert search_check["keys_matter"]


@pytest.fixture(scope="module")
def rollout_check():
    # Two rollout compiles (8 episodes, and 1 per device) in a fresh process.
    return run_check("rollout", timeout=880)


def test_sharded_rollout_equals_the_unsharded_rollout(rollout_check):
    assert rollout_check["n_devices"] == 8 and rollout_check["episodes"] == 8
    assert rollout_check["outcome_equal"]  # every Outcome field, exactly
    assert rollout_check["max_traj_diff"] <= 1e-5  # obs and actions, record=True
    assert rollout_check["distinct_episodes"] == 8 and rollout_check["moved"]


def test_sharded_rollout_runs_one_episode_per_device(rollout_check):
    assert rollout_check["shard_rows"] == [1] * 8
    assert rollout_check["outcome_spec"] == ["data"]
    assert rollout_check["traj_spec"][0] == "data"


# ----------------------------------------------------------------------------- two hosts


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_train_as_one_device_would():
    """Two 'hosts' of 4 CPU devices each, joined by initialize_distributed on localhost."""
    address = f"localhost:{_free_port()}"
    procs = [
        subprocess.Popen(
            _command("multihost", devices=4),
            env=_env(COORDINATOR_ADDRESS=address, NUM_PROCESSES="2", PROCESS_ID=str(i)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    results = []
    try:
        for i, proc in enumerate(procs):
            out, err = proc.communicate(timeout=600)
            results.append(
                _parse(f"process {i}", subprocess.CompletedProcess([], proc.returncode, out, err))
            )
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    for i, res in enumerate(results):
        assert res["source"] == "explicit" and res["process"] == [i, 2]
        assert res["n_devices"] == 8 and res["n_local"] == 4
        assert res["layout"] == [16, 2, 8, 8]  # global, per device, data devices, per process
        assert res["rows"] == list(range(16))  # process slices assembled in process order
        for feed in ("whole", "sliced"):  # global batch on every process / each its own slice
            assert res[feed]["max_param_diff"] < 1e-5 < 1e-3 < res[feed]["update_size"]
            np.testing.assert_allclose(res[feed]["losses"], res[feed]["ref_losses"], rtol=1e-5)
