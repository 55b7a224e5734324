"""Multi-device checks of vinejax.parallel, run as a script in a fresh process.

JAX fixes its device count when the backend starts, and the pytest process has
already started it with one CPU device, so tests/test_parallel.py runs each check here
with XLA_FLAGS=--xla_force_host_platform_device_count=N and JAX_PLATFORMS=cpu:

    python tests/parallel_checks.py rollout|train|search|layout|multihost [--devices N]

A check asserts what it compares (numpy.testing), then prints one line
`RESULT {json}` with the quantities test_parallel.py asserts on; any failure exits
non-zero with the traceback on stderr. `multihost` is one process of a two-process
run (the launcher variables come from the caller).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

parser = argparse.ArgumentParser()
parser.add_argument("check", choices=["rollout", "train", "search", "layout", "multihost"])
parser.add_argument("--devices", type=int, default=8, help="forced CPU devices of this process")
ARGS = parser.parse_args()

# Before JAX starts its backend: the device count, the platform, and (as conftest.py
# does for the test process) one core, since MJX's vmapped loops can deadlock with two
# XLA CPU threads on a 2-core machine.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ARGS.devices}"
)
os.environ["JAX_PLATFORMS"] = "cpu"
if os.environ.get("VINEJAX_TEST_PIN", "1") != "0" and hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get("VINEJAX_JAX_CACHE", os.path.expanduser("~/.cache/vinejax/jax")),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

from vinejax import nn, optim, parallel  # noqa: E402


def result(**values):
    print("RESULT " + json.dumps(values), flush=True)


def spec_of(x) -> list:
    return [a if a is None or isinstance(a, str) else list(a) for a in x.sharding.spec]


def max_diff(a, b) -> float:
    diffs = jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x) - np.asarray(y)))), a, b)
    return max(jax.tree.leaves(diffs), default=0.0)


def on_device0(tree):
    return jax.device_put(tree, jax.local_devices()[0])


# ----------------------------------------------------------------------------- rollout


def check_rollout():
    from vinejax.data import collect
    from vinejax.data import operators as ops
    from vinejax.envs import plug

    # the C engine: what is checked is the sharding of the rollout (engine-independent), and
    # MJX's compile would cost minutes of CI; one thread keeps each process on its core
    params = plug.make_params(engine="c", threads=1)
    table = plug.config_table()
    config_ids = [0, 2, 4, 5, 7, 8, 10, 11]  # seen and unseen, 2- and 3-socket strips
    plans, plan_lens = zip(
        *(plug.plan(table[c].instructed, table[c].n_sockets) for c in config_ids)
    )
    n = len(config_ids)
    inputs = (
        jax.random.split(jax.random.key(7), n),
        jnp.asarray(config_ids, jnp.int32),
        jnp.arange(n, dtype=jnp.int32) % len(ops.PROFILE_NAMES),
        jnp.stack(plans),
        jnp.asarray(plan_lens, jnp.int32),
    )
    n_steps = 3
    mesh = parallel.make_mesh()
    want_out, want_traj = collect.rollout(plug, params, *on_device0(inputs), n_steps, record=True)
    got_out, got_traj = collect.sharded_rollout(
        plug, params, *inputs, n_steps, record=True, mesh=mesh
    )
    jax.tree.map(np.testing.assert_array_equal, got_out, want_out)
    for name in ("edge", "done", "success", "failure"):
        np.testing.assert_array_equal(getattr(got_traj, name), getattr(want_traj, name))
    for name in ("obs", "action"):
        np.testing.assert_allclose(
            getattr(got_traj, name), getattr(want_traj, name), rtol=1e-5, atol=1e-6
        )
    obs = np.asarray(want_traj.obs)
    result(
        n_devices=len(jax.devices()),
        episodes=n,
        shard_rows=[s.data.shape[0] for s in got_out.success.addressable_shards],
        outcome_spec=spec_of(got_out.success),
        traj_spec=spec_of(got_traj.obs),
        max_traj_diff=max_diff((got_traj.obs, got_traj.action), (want_traj.obs, want_traj.action)),
        outcome_equal=True,
        distinct_episodes=len({obs[i].tobytes() for i in range(n)}),
        moved=bool(np.any(obs[:, -1] != obs[:, 0])),
    )


# ----------------------------------------------------------------------------- train


VOCAB, SEQ, GLOBAL_BATCH, STEPS = 32, 9, 16, 3
LM = nn.TransformerConfig(
    vocab_size=VOCAB, d_model=32, n_layers=2, n_heads=4, n_kv_heads=2, d_ff=64
)
ADAMW = optim.AdamWConfig()


def lm_loss(params, tokens):
    """Mean next-token cross-entropy over the batch: tokens int[B, T]."""
    hidden, _ = nn.apply_transformer(params, LM, tokens[:, :-1])
    logp = jax.nn.log_softmax(nn.lm_logits(params, LM, hidden))
    return -jnp.mean(jnp.take_along_axis(logp, tokens[:, 1:, None], axis=-1))


def train_step(params, opt_state, batch):
    loss, grads = jax.value_and_grad(lm_loss)(params, batch["tokens"])
    lr = optim.warmup_cosine(opt_state.count, 3e-3, 1, STEPS)
    params, opt_state, gnorm = optim.adamw_update(params, grads, opt_state, lr, ADAMW)
    return params, opt_state, {"loss": loss, "grad_norm": gnorm}


def lm_batches(key):
    keys = jax.random.split(key, STEPS)
    return [
        {"tokens": jax.random.randint(k, (GLOBAL_BATCH, SEQ), 0, VOCAB, jnp.int32)} for k in keys
    ]


def run_steps(step, params, opt_state, batches):
    metrics = []
    for batch in batches:
        params, opt_state, m = step(params, opt_state, batch)
        metrics.append(m)
    return params, opt_state, metrics


def train_reference(params, batches):
    """The single-device run every data-parallel run must match."""
    single = jax.jit(train_step)
    params = on_device0(params)
    return run_steps(single, params, optim.init_adamw(params), [on_device0(b) for b in batches])


def compare_runs(got, want, initial):
    """Asserts a data-parallel run matches the reference run; summarises both."""
    (p, o, m), (p_ref, o_ref, m_ref) = got, want
    for a, b in ((p, p_ref), (o.mu, o_ref.mu), (o.nu, o_ref.nu)):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=2e-4, atol=2e-6), a, b)
    for mi, mr in zip(m, m_ref):
        np.testing.assert_allclose(mi["loss"], mr["loss"], rtol=1e-5)
        np.testing.assert_allclose(mi["grad_norm"], mr["grad_norm"], rtol=1e-4)
    return {
        "max_param_diff": max_diff(p, p_ref),
        "losses": [float(x["loss"]) for x in m],
        "ref_losses": [float(x["loss"]) for x in m_ref],
        "update_size": max_diff(p_ref, initial),
    }


def check_train():
    params = nn.init_transformer(jax.random.key(0), LM)
    batches = lm_batches(jax.random.key(1))
    want = train_reference(params, batches)
    out = {"n_devices": len(jax.devices())}

    # Pure data parallelism: 8 x 2 examples, params replicated.
    mesh = parallel.make_mesh()
    got = run_steps(
        parallel.data_parallel_step(train_step, mesh), params, optim.init_adamw(params), batches
    )
    out["data"] = compare_runs(got, want, params)
    out["data"]["replicated"] = all(
        x.sharding.is_fully_replicated for x in jax.tree.leaves(got[:2])
    )
    out["data"]["batch_rows"] = (
        parallel.shard_batch(batches[0], mesh)["tokens"].addressable_shards[0].data.shape[0]
    )

    # 4-way data x 2-way model: large matrices (and their moments) split over "model".
    mesh = parallel.make_mesh(data=4, model=2)
    step = parallel.data_parallel_step(train_step, mesh, model_min_size=1024)
    got = run_steps(step, params, optim.init_adamw(params), batches)
    out["model"] = compare_runs(got, want, params)
    p, o, _ = got
    out["model"]["up_spec"] = spec_of(p["layers"]["mlp"]["up"]["w"])
    out["model"]["up_mu_spec"] = spec_of(o.mu["layers"]["mlp"]["up"]["w"])
    out["model"]["norm_spec"] = spec_of(p["final_norm"]["scale"])
    out["model"]["batch_rows"] = (
        parallel.shard_batch(batches[0], mesh)["tokens"].addressable_shards[0].data.shape[0]
    )
    result(**out)


# ----------------------------------------------------------------------------- search


NODE_LEN, EDGE_LEN, SEARCH_VOCAB, PROPOSALS = 4, 3, 61, 3


def _last_node(path):
    return jnp.take_along_axis(path.nodes, path.length[:, None, None], axis=1)[:, 0]


def _propose(params, key, root, path):
    """Deterministic in the tokens, the params and the key (so a mis-sharded key shows)."""
    h = jnp.sum(_last_node(path), -1) + path.length + jnp.sum(root.instruction) + params["salt"]
    j = jnp.arange(PROPOSALS)
    edges = (h[:, None, None] + 7 * j[:, None] + jnp.arange(EDGE_LEN)) % (SEARCH_VOCAB - 3) + 3
    noise = jax.random.uniform(key, (h.shape[0], PROPOSALS))
    prob = 0.5 * ((h[:, None] * 31 + j) % 97 + 1).astype(jnp.float32) / 98.0 + 0.5 * noise
    return edges, prob, (h[:, None] + j) % 11 == 0


def _predict(params, root, path, edge):
    h = jnp.sum(_last_node(path), -1) * 17 + jnp.sum(edge, -1)
    node = (h[:, None] + 13 * jnp.arange(NODE_LEN)) % (SEARCH_VOCAB - 3) + 3
    return node, h % 13 == 0


def _value(params, root, path):
    return params["scale"] * (jnp.sum(_last_node(path), -1) % 101).astype(jnp.float32) / 100.0


def check_search():
    from vinejax.system2 import SearchConfig, SearchModels, SearchRoot, search_batch, sharded_search

    models = SearchModels(
        _propose, _predict, _value, params={"salt": jnp.int32(5), "scale": jnp.float32(0.9)}
    )
    n = 16
    kn, ki, ks = jax.random.split(jax.random.key(3), 3)
    roots = SearchRoot(
        node=jax.random.randint(kn, (n, NODE_LEN), 3, SEARCH_VOCAB, jnp.int32),
        instruction=jax.random.randint(ki, (n, 2), 3, SEARCH_VOCAB, jnp.int32),
        state=jnp.zeros((n, 1), jnp.float32),
    )
    keys = jax.random.split(ks, n)
    cfg = SearchConfig(
        iterations=4,
        frontier=2,
        width=2,
        node_len=NODE_LEN,
        edge_len=EDGE_LEN,
        proposals=PROPOSALS,
        max_depth=3,
    )
    mesh = parallel.make_mesh()
    single = jax.jit(search_batch, static_argnames=("cfg", "dfs"))
    out = {"n_devices": len(jax.devices()), "problems": n}
    for dfs in (False, True):
        want_plan, want_tree = single(models, *on_device0((roots, keys)), cfg, dfs=dfs)
        got_plan, got_tree = sharded_search(models, roots, keys, cfg, dfs=dfs, mesh=mesh)
        jax.tree.map(np.testing.assert_array_equal, (got_plan, got_tree), (want_plan, want_tree))
        out["dfs" if dfs else "search"] = {
            "equal": True,
            "plan_spec": spec_of(got_plan.node_ids),
            "shard_rows": got_plan.length.addressable_shards[0].data.shape[0],
            "distinct_plans": len({np.asarray(x).tobytes() for x in want_plan.edges}),
            "max_nodes": int(np.max(want_tree.cursor)),
        }
    # The noise in propose makes plans depend on the keys: other keys, other plans.
    other, _ = sharded_search(models, roots, jax.random.split(jax.random.key(4), n), cfg, mesh=mesh)
    out["keys_matter"] = bool(np.any(np.asarray(other.edges) != np.asarray(want_plan.edges)))
    result(**out)


# ----------------------------------------------------------------------------- layout


def check_layout():
    mesh = parallel.make_mesh()
    out = {"n_devices": len(jax.devices())}
    layout = parallel.batch_layout(mesh, global_batch=24)
    out["layout"] = [layout.global_batch, layout.per_device, layout.n_devices, layout.per_process]
    layout = parallel.batch_layout(parallel.make_mesh(model=2), per_device=3)
    out["layout_model2"] = [
        layout.global_batch,
        layout.per_device,
        layout.n_devices,
        layout.per_process,
    ]
    errors = {}
    for name, fn in {
        "indivisible_batch": lambda: parallel.batch_layout(mesh, global_batch=12),
        "small_batch": lambda: parallel.batch_layout(mesh, global_batch=3),
        "indivisible_shard": lambda: parallel.shard_batch({"x": jnp.zeros((6, 2))}, mesh),
        "bad_model": lambda: parallel.make_mesh(model=3),
        "bad_product": lambda: parallel.make_mesh(data=3, model=2),
    }.items():
        try:
            fn()
            errors[name] = None
        except ValueError as e:
            errors[name] = str(e)
    out["errors"] = errors
    x = parallel.shard_batch({"x": jnp.arange(16.0).reshape(8, 2)}, mesh)["x"]
    out["shard_spec"] = spec_of(x)
    out["shard_rows"] = sorted(s.index[0].start for s in x.addressable_shards)
    out["to_host"] = parallel.to_host(x).tolist()
    result(**out)


# ----------------------------------------------------------------------------- two hosts


def check_multihost():
    """One of two processes (4 CPU devices each) on a localhost coordinator."""
    setup = parallel.initialize_distributed()
    mesh = parallel.make_mesh()
    layout = parallel.batch_layout(mesh, global_batch=GLOBAL_BATCH)
    params = nn.init_transformer(jax.random.key(0), LM)
    batches = lm_batches(jax.random.key(1))
    want = train_reference(params, batches)  # on this process's first device only

    step = parallel.data_parallel_step(train_step, mesh)
    # Every process holds the whole global batch ...
    whole = run_steps(step, params, optim.init_adamw(params), batches)
    # ... or only its own slice of it, as a sharded data loader would.
    lo = jax.process_index() * layout.per_process
    local = [
        jax.tree.map(lambda x: np.asarray(x)[lo : lo + layout.per_process], b) for b in batches
    ]
    sliced = run_steps(
        step,
        params,
        optim.init_adamw(params),
        [parallel.shard_host_batch(b, mesh) for b in local],
    )
    rows = parallel.shard_host_batch({"row": np.arange(lo, lo + layout.per_process)}, mesh)
    out = {
        "rows": parallel.to_host(rows["row"]).tolist(),
        "source": setup.source,
        "process": [jax.process_index(), jax.process_count()],
        "n_devices": len(jax.devices()),
        "n_local": len(jax.local_devices()),
        "layout": [layout.global_batch, layout.per_device, layout.n_devices, layout.per_process],
    }
    host = lambda run: (
        parallel.to_host(run[0]),
        parallel.to_host(run[1]),
        parallel.to_host(run[2]),
    )
    out["whole"] = compare_runs(host(whole), want, params)
    out["sliced"] = compare_runs(host(sliced), want, params)
    result(**out)


if __name__ == "__main__":
    {
        "rollout": check_rollout,
        "train": check_train,
        "search": check_search,
        "layout": check_layout,
        "multihost": check_multihost,
    }[ARGS.check]()
    sys.stdout.flush()
