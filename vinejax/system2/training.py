"""Training System 2 on D_sys2: one jitted step, validation, checkpoints, resumption, metrics.

    cfg = TrainConfig(steps=2000)
    result = train(cfg, datasets.load("runs/data/plug"), "runs/sys2/plug")

A batch row is a whole episode (`whole_episodes`, the default: every tuple of the episode
trained in one pass) or a single D_sys2 tuple. Batches are a pure function of (seed,
step) (`rows_at`: epoch e is a permutation of the training rows drawn from
fold_in(key, e), cut into full batches; with length buckets, `bucketed_rows_at`: the
same within each bucket of history lengths, every step taking a share from each bucket),
and the whole training state (params, AdamW moments, EMA target, step) goes into the
checkpoint, so a run resumed from its checkpoint at step s takes exactly the steps an
uninterrupted run would: the same parameters, bit for bit. Checkpoints are written atomically (`checkpoint.py`)
every `save_every` steps, at the end, and on Ctrl-C.

A step whose gradient is not finite is skipped by the optimizer (`optim.adamw_update`),
so the weights stay finite and a checkpoint never saves a NaN; each metrics row counts
the skipped steps so far (`skipped_steps`). A run whose last `DIVERGED_AFTER` or more
steps were all skipped (as the metrics rows see it: every step since some row) stops with
`TrainingDiverged`, the last checkpoint kept.

Files in the run directory: `checkpoint.safetensors` (the latest state, the TrainConfig,
s0 statistics), `metrics.json` (training and validation curves, timings, hardware).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import checkpoint, io, optim
from vinejax.data import datasets
from vinejax.system2 import losses, variants
from vinejax.system2 import model as M
from vinejax.types import pytree_dataclass

CHECKPOINT = "checkpoint.safetensors"
METRICS = "metrics.json"


# skipped steps in a row after which a run stops: one bad batch is skipped, a run whose
# weights no longer give a finite loss is not trained on for nothing
DIVERGED_AFTER = 10


class TrainingDiverged(RuntimeError):
    """The last DIVERGED_AFTER or more steps all had non-finite gradients (all skipped)."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    model: M.Config = M.TINY
    loss: losses.LossConfig = losses.LossConfig()
    optim: optim.AdamWConfig = optim.AdamWConfig()
    variant: str = "full"
    steps: int = 1000
    batch_size: int = 8
    lr: float = 3e-4
    warmup: int = 50
    val_fraction: float = 0.1
    log_every: int = 10
    eval_every: int = 100
    save_every: int = 100
    seed: int = 0
    # Upper bounds (body tokens, ascending) of history-length buckets: each step draws from
    # every bucket in proportion to its size (`bucket_counts`) and runs each bucket's rows
    # at its bound. Attention costs the square of the row length and histories range from
    # ~150 to ~800 tokens, so one length for all (the default, () meaning model.max_len)
    # spends most of a CPU step on padding. Batches of one bucket each would be cheaper to
    # compile but are not a sample of the data: length follows outcome (failures end
    # early), and batches all of one outcome bias V at the nodes every episode shares.
    length_buckets: tuple[int, ...] = ()
    # A batch row is a whole episode (its last tuple's history holds every tuple: one pass
    # trains them all, `losses.episode_rows`) rather than one D_sys2 tuple: the same loss
    # per tuple at a fraction of the compute (histories are shared by 4-8 tuples).
    whole_episodes: bool = True

    def __post_init__(self):
        variants.variant(self.variant)
        b = self.length_buckets
        if any(not isinstance(x, int) or x < 1 for x in b) or list(b) != sorted(set(b)):
            raise ValueError(
                f"TrainConfig.length_buckets={b!r}; expected ascending distinct ints >= 1"
            )
        if b and b[-1] > self.model.max_len:
            raise ValueError(
                f"TrainConfig.length_buckets={b!r} exceed Config.max_len={self.model.max_len}"
            )
        for name in ("steps", "batch_size", "log_every", "eval_every", "save_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"TrainConfig.{name}={value!r}; expected an int >= 1")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"TrainConfig.val_fraction={self.val_fraction!r}; expected (0, 1)")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr={self.lr!r}; expected > 0")
        if self.loss.td_lambda > 0 and not self.whole_episodes:  # caught here, not at step 1
            raise ValueError(
                f"LossConfig.td_lambda={self.loss.td_lambda!r} needs whole-episode rows "
                "(TrainConfig.whole_episodes=True)"
            )


@pytree_dataclass
class TrainState:
    params: dict
    opt: optim.AdamWState
    target: dict  # EMA of params: V_target
    step: jax.Array  # int32[]


def init_train_state(key: jax.Array, cfg: TrainConfig) -> TrainState:
    params = M.init_model(key, cfg.model)
    return TrainState(params, optim.init_adamw(params), params, jnp.zeros((), jnp.int32))


def _as_tree(state: TrainState) -> dict:
    opt = {"count": state.opt.count, "mu": state.opt.mu, "nu": state.opt.nu}
    return {"params": state.params, "target": state.target, "opt": opt, "step": state.step}


def _from_tree(tree: dict) -> TrainState:
    o = tree["opt"]
    as_j = lambda t: jax.tree.map(jnp.asarray, t)
    opt = optim.AdamWState(jnp.asarray(o["count"]), as_j(o["mu"]), as_j(o["nu"]))
    return TrainState(as_j(tree["params"]), opt, as_j(tree["target"]), jnp.asarray(tree["step"]))


# ----------------------------------------------------------------------------- steps


def rows_at(step: int, n_rows: int, batch_size: int, key: jax.Array) -> jax.Array:
    """int32[batch_size] training rows of a step: `datasets.batches` order, by index."""
    per_epoch = n_rows // batch_size
    if per_epoch < 1:
        raise ValueError(f"batch size {batch_size} exceeds the {n_rows} training rows")
    epoch, i = divmod(step, per_epoch)
    perm = jax.random.permutation(jax.random.fold_in(key, epoch), n_rows)
    return perm[i * batch_size : (i + 1) * batch_size].astype(jnp.int32)


def bucket_members(lengths: np.ndarray, buckets) -> list[np.ndarray]:
    """Row indices of each length bucket (a row goes to the first bound that holds it;
    rows longer than every bound raise ValueError)."""
    lengths = np.asarray(lengths)
    which = np.searchsorted(np.asarray(buckets), lengths)
    if (which >= len(buckets)).any():
        raise ValueError(
            f"a history of {int(lengths.max())} tokens exceeds the largest length bucket "
            f"{buckets[-1]}"
        )
    return [np.nonzero(which == b)[0] for b in range(len(buckets))]


def bucket_counts(sizes, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(int[K] rows a step draws from each of K non-empty buckets, float[K] the weight of
    each such row). Counts follow the buckets' sizes (largest remainders, at least one
    each); the weights undo the rounding, so every training row weighs the same in
    expectation and a step's weights sum to batch_size."""
    sizes = np.asarray(sizes, np.int64)
    if (sizes < 1).any():
        raise ValueError(f"bucket sizes {sizes.tolist()}: every bucket needs a row")
    if batch_size < len(sizes):
        raise ValueError(
            f"batch size {batch_size} is smaller than the {len(sizes)} non-empty length "
            f"buckets; every step draws from each"
        )
    quota = batch_size * sizes / sizes.sum()
    counts = np.maximum(np.floor(quota).astype(np.int64), 1)
    while counts.sum() > batch_size:  # the minimum of one took rows: give back the most over
        counts[np.argmax(np.where(counts > 1, counts - quota, -np.inf))] -= 1
    while counts.sum() < batch_size:
        counts[np.argmax(quota - counts)] += 1
    return counts, quota / counts


def bucketed_rows_at(step: int, members, counts, key: jax.Array) -> tuple[jax.Array, ...]:
    """int32[counts[b]] training rows of each bucket b at a step: bucket b's epoch e (of
    len(members[b]) // counts[b] steps) permutes its rows (fold_in(fold_in(key, e), b)),
    cut into slices of counts[b] (leftover rows wait for a later epoch's permutation)."""
    out = []
    for b, (m, n) in enumerate(zip(members, counts)):
        epoch, i = divmod(step, max(len(m) // n, 1))
        k = jax.random.fold_in(jax.random.fold_in(key, epoch), b)
        perm = np.asarray(jax.random.permutation(k, len(m)))
        out.append(jnp.asarray(np.asarray(m)[perm[(i * n + np.arange(n)) % len(m)]], jnp.int32))
    return tuple(out)


def sample_rows(table: datasets.Sys2Table, cfg: TrainConfig) -> np.ndarray:
    """Host-side: the table rows batches are drawn from: every tuple, or with
    whole_episodes each episode's last tuple (its row holds the whole episode)."""
    e, k = np.asarray(table.episode), np.asarray(table.k)
    if not cfg.whole_episodes:
        return np.arange(len(e))
    last = np.zeros(e.max() + 1, k.dtype)
    np.maximum.at(last, e, k)
    return np.nonzero(k == last[e])[0]


def _sums(params, target, table, parts, stats, cfg: TrainConfig, lengths) -> dict:
    """`losses.loss_sums` over the rows of every part ((rows int32[n], weight float[n]),
    ...), part i compacted to lengths[i] tokens, added up."""
    sums = []
    for (rows, weight), length in zip(parts, lengths):
        batch = datasets.sys2_batch(table, rows)
        episode = {}
        if cfg.whole_episodes:
            e = table.episode[rows]
            episode = {"reward": table.reward[e], "terminal": table.terminal[e]}
        model = dataclasses.replace(cfg.model, max_len=length)
        sums.append(
            losses.loss_sums(params, target, batch, weight, model, cfg.loss, stats, **episode)
        )
    return jax.tree.map(lambda *x: sum(x), *sums)


def _loss(params, target, table, parts, stats, cfg: TrainConfig, lengths):
    """Loss and metrics over the rows of every part: as if they were one batch."""
    return losses.reduce_sums(_sums(params, target, table, parts, stats, cfg, lengths), cfg.loss)


def _step(state: TrainState, table, parts, stats, cfg: TrainConfig, lengths):
    grad = jax.value_and_grad(_loss, has_aux=True)
    (_, metrics), grads = grad(state.params, state.target, table, parts, stats, cfg, lengths)
    lr = optim.warmup_cosine(state.step, cfg.lr, cfg.warmup, cfg.steps)
    params, opt, gnorm = optim.adamw_update(state.params, grads, state.opt, lr, cfg.optim)
    target = optim.ema_update(state.target, params, cfg.loss.ema)
    metrics = {**metrics, "grad_norm": gnorm, "lr": lr}
    return TrainState(params, opt, target, state.step + 1), metrics


train_step = jax.jit(_step, static_argnames=("cfg", "lengths"))


@functools.partial(jax.jit, static_argnames="cfg")
def eval_sums(params, target, table, rows, weight, stats, cfg: TrainConfig) -> dict:
    """`losses.loss_sums` of one batch of rows at the model's max_len."""
    return _sums(params, target, table, ((rows, weight),), stats, cfg, (cfg.model.max_len,))


def eval_step(params, target, table, rows, weight, stats, cfg: TrainConfig) -> dict:
    """Metrics of one batch of rows at the model's max_len."""
    sums = eval_sums(params, target, table, rows, weight, stats, cfg=cfg)
    return losses.reduce_sums(sums, cfg.loss)[1]


def validation(state: TrainState, table, stats, cfg: TrainConfig) -> dict:
    """Validation metrics over every row (`sample_rows`), in full batches (padding rows
    weigh 0): the sums of all batches reduced once, so each is a mean over the whole set
    (per token, per tuple) whatever the batch size; tokens: of the whole set."""
    pool = jnp.asarray(sample_rows(table, cfg), jnp.int32)
    n, b = int(pool.shape[0]), cfg.batch_size
    sums = None
    for lo in range(0, n, b):
        rows = pool[jnp.arange(lo, lo + b) % n]
        weight = (jnp.arange(lo, lo + b) < n).astype(jnp.float32)
        part = eval_sums(state.params, state.target, table, rows, weight, stats, cfg=cfg)
        sums = part if sums is None else jax.tree.map(jnp.add, sums, part)
    return {k: float(v) for k, v in losses.reduce_sums(sums, cfg.loss)[1].items()}


# ----------------------------------------------------------------------------- data


@dataclasses.dataclass(frozen=True)
class Data:
    train: datasets.Sys2Table
    val: datasets.Sys2Table
    stats: dict  # s0 mean / std over the training episodes
    digest: str  # identifies the dataset (its shard hashes) and the split
    source: str  # where it came from (a dataset directory), for messages and metrics


def split_episodes(ds: datasets.Dataset, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(training, held-out) episode indices of a dataset under cfg's seed and
    val_fraction, before the variant's filter: the same for every variant."""
    key = jax.random.fold_in(jax.random.key(cfg.seed), 1)
    return datasets.split(len(ds), cfg.val_fraction, key)


def variant_episodes(ds: datasets.Dataset, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(training, validation) episode indices of cfg's split that cfg's variant keeps."""
    train_eps, val_eps = split_episodes(ds, cfg)
    success = ds.episodes.success
    return tuple(variants.select_episodes(cfg.variant, success, e) for e in (train_eps, val_eps))


def data_digest(ds: datasets.Dataset, cfg: TrainConfig) -> str:
    """What a run was trained on: its dataset's shards and its episodes (`Data.digest`)."""
    return _digest(ds, *variant_episodes(ds, cfg))


def _digest(ds: datasets.Dataset, train_eps: np.ndarray, val_eps: np.ndarray) -> str:
    return io.sha256(repr((ds.shard_hashes, train_eps.tolist(), val_eps.tolist())).encode())


def prepare_data(ds: datasets.Dataset, cfg: TrainConfig) -> Data:
    """Split by episode (seeded), keep the variant's episodes, build D_sys2 tables."""
    train_eps, val_eps = variant_episodes(ds, cfg)
    success = ds.episodes.success
    for name, eps in (("training", train_eps), ("validation", val_eps)):
        if len(eps) == 0:
            raise ValueError(
                f"{ds.root}: no {name} episodes for variant {cfg.variant!r} "
                f"({len(ds)} episodes, {int(success.sum())} successful)"
            )
    train, val = datasets.sys2_table(ds, train_eps), datasets.sys2_table(ds, val_eps)
    s0 = np.asarray(ds.frames.obs[datasets.frame_start(ds.record)[train_eps]], np.float64)
    stats = {
        "mean": jnp.asarray(s0.mean(0), jnp.float32),
        "std": jnp.asarray(np.maximum(s0.std(0), 1e-3), jnp.float32),
    }
    digest = _digest(ds, train_eps, val_eps)  # the episodes above: split and selected once
    return Data(train, val, stats, digest, f"{ds.root} ({ds.manifest['task']})")


def check_data(data: Data, cfg: TrainConfig) -> None:
    """Raises ValueError naming the data when it does not fit cfg (context, batch size)."""
    need = max(losses.history_len(data.train), losses.history_len(data.val))
    if need > cfg.model.max_len:
        raise ValueError(
            f"{data.source}: an episode's history holds {need} tokens; Config.max_len is "
            f"{cfg.model.max_len} (raise it to at least {need})"
        )
    rows = len(sample_rows(data.train, cfg))
    if rows < cfg.batch_size:
        what = "episodes" if cfg.whole_episodes else "tuples"
        raise ValueError(
            f"{data.source}: {rows} training {what}, fewer than the batch size {cfg.batch_size}"
        )


# ----------------------------------------------------------------------------- checkpoints


def save(path, state: TrainState, cfg: TrainConfig, stats: dict, data: str) -> None:
    """data: the training data's digest (`Data.digest`), checked on resume."""
    checkpoint.save_checkpoint(
        path,
        _as_tree(state),
        cfg,
        norm_stats={"s0": stats},
        step=int(state.step),
        extra={"data": data},
    )


def load(path, cfg: TrainConfig, data: str | None = None) -> tuple[TrainState, dict]:
    """The training state of a checkpoint written for cfg (and, given its digest, the
    data); CheckpointError names the file and what differs (another config or data, a
    missing or misshapen leaf, corrupt bytes)."""
    like = jax.eval_shape(lambda: _as_tree(init_train_state(jax.random.key(0), cfg)))
    ck = checkpoint.load_checkpoint(path, like=like)
    if ck.config != cfg:
        diff = _config_diff(ck.config, cfg)
        raise checkpoint.CheckpointError(f"{path}: written for another config ({diff})")
    if ck.norm_stats is None or "s0" not in ck.norm_stats:
        raise checkpoint.CheckpointError(f"{path}: no s0 statistics (norm_stats/s0)")
    saved = ck.extra.get("data")
    if data is not None and saved is not None and saved != data:  # older files hold none
        raise checkpoint.CheckpointError(f"{path}: was trained on another dataset or split")
    return _from_tree(ck.params), jax.tree.map(jnp.asarray, ck.norm_stats["s0"])


def _config_diff(saved, wanted, prefix="") -> str:
    if not (dataclasses.is_dataclass(saved) and type(saved) is type(wanted)):
        return f"{prefix or 'config'}: checkpoint {saved!r}, requested {wanted!r}"
    out = []
    for f in dataclasses.fields(wanted):
        a, b = getattr(saved, f.name), getattr(wanted, f.name)
        if a != b:
            out.append(
                _config_diff(a, b, f"{prefix}{f.name}.")
                if dataclasses.is_dataclass(b)
                else f"{prefix}{f.name}: checkpoint {a!r}, requested {b!r}"
            )
    return "; ".join(out)


# ----------------------------------------------------------------------------- the loop


def _read_metrics(path: Path) -> dict | None:
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise checkpoint.CheckpointError(f"{path}: unreadable metrics file ({e})") from None


def _line(step, total, m, rate, tokens, skipped) -> str:
    bar = "#" * int(20 * step / total)
    speed = "compiling" if rate is None else f"{rate:.1f} rows/s {tokens:.0f} tokens/s"
    return (
        f"[{bar:20}] step {step}/{total}  loss {m['loss']:.4f} (lm {m['lm']:.4f} value "
        f"{m['value']:.4f} failure {m['failure']:.4f})  {speed}"
        + (f"  {skipped} steps skipped (non-finite gradients)" if skipped else "")
    )


def _usable_cores() -> int:
    """Cores this process may run on (XLA sizes its CPU thread pool from them)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def train(
    cfg: TrainConfig,
    data: Data,
    out,
    resume: bool = False,
    progress=sys.stderr,
    stop_at: int | None = None,
) -> dict:
    """Trains (or resumes) into directory `out`; returns the metrics written there.

    data: `prepare_data(dataset, cfg)`. resume: continue from out/checkpoint.safetensors
    (it must exist and match cfg and the data). stop_at: end after this step as if
    interrupted (checkpoint written).
    """
    out = Path(out)
    ck_path, metrics_path = out / CHECKPOINT, out / METRICS
    check_data(data, cfg)
    key = jax.random.key(cfg.seed)
    data_key = jax.random.fold_in(key, 2)
    if resume:
        metrics = _read_metrics(metrics_path)
        if metrics is not None and metrics.get("data") != data.digest:
            raise checkpoint.CheckpointError(
                f"{ck_path}: was trained on another dataset or split than {data.source}"
            )
        state, stats = load(ck_path, cfg, data.digest)
        start = int(state.step)
        metrics = metrics or {}
        metrics["train"] = [r for r in metrics.get("train", []) if r["step"] <= start]
        metrics["val"] = [r for r in metrics.get("val", []) if r["step"] <= start]
    else:
        if ck_path.exists():
            raise checkpoint.CheckpointError(f"{ck_path}: exists; resume it or choose another out")
        state, stats, start = init_train_state(jax.random.fold_in(key, 0), cfg), data.stats, 0
        metrics = {"train": [], "val": []}
    pool = sample_rows(data.train, cfg)
    metrics.update(
        config=io.config_to_json(cfg),
        data=data.digest,
        dataset=data.source,
        rows={"train": len(pool), "val": len(sample_rows(data.val, cfg))},
        tuples={"train": int(data.train.episode.shape[0]), "val": int(data.val.episode.shape[0])},
        device=f"{jax.device_count()} x {jax.devices()[0].device_kind}",
        host_cpus=_usable_cores(),
    )
    if cfg.length_buckets:  # every step draws from every bucket (see TrainConfig)
        members = bucket_members(losses.history_lengths(data.train)[pool], cfg.length_buckets)
        used = [b for b, m in enumerate(members) if len(m)]
        members = [pool[members[b]] for b in used]
        step_lengths = tuple(cfg.length_buckets[b] for b in used)
        counts, weights = bucket_counts([len(m) for m in members], cfg.batch_size)
        part_weights = [jnp.full(n, w, jnp.float32) for n, w in zip(counts, weights)]
    else:
        step_lengths, part_weights = (cfg.model.max_len,), [jnp.ones(cfg.batch_size)]
    end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    clock = {"run": time.perf_counter(), "window": None, "window_step": start, "paused": 0.0}
    # the last metrics row's step and skipped steps so far, and since which step every
    # step was skipped (as far as the rows tell); the step the checkpoint holds
    logged = {"step": start, "skipped": start - int(state.opt.count), "streak_from": start}
    saved = {"step": start if resume else None}

    def write(state):
        # metrics first: rows past the checkpoint's step are dropped on resume and made
        # again, while a checkpoint ahead of its rows would lose them for good
        t = time.perf_counter()
        metrics["train_time_s"] = metrics.get("train_time_s", 0.0) + t - clock["run"]
        clock["run"] = t
        io.atomic_write_json(metrics_path, metrics)
        save(ck_path, state, cfg, stats, data.digest)
        saved["step"] = int(state.step)
        clock["paused"] += time.perf_counter() - t

    step = start
    try:
        while step < end:
            if cfg.length_buckets:
                rows = bucketed_rows_at(step, members, counts, data_key)
            else:
                rows = (jnp.asarray(pool)[rows_at(step, len(pool), cfg.batch_size, data_key)],)
            parts = tuple(zip(rows, part_weights))
            taken, m = train_step(state, data.train, parts, stats, cfg=cfg, lengths=step_lengths)
            step += 1
            if clock["window"] is None:  # the first step compiles: rates count from after it
                jax.block_until_ready(taken.step)
                clock.update(window=time.perf_counter(), window_step=step, paused=0.0)
            # a step stopped at the end of a run (stop_at) logs nothing the whole run would not
            if step % cfg.log_every == 0 or step == cfg.steps:
                m = {k: float(v) for k, v in m.items()}
                skipped = step - int(taken.opt.count)  # the optimizer counts the steps it took
                if skipped - logged["skipped"] < step - logged["step"]:
                    logged["streak_from"] = step  # a step since the last row was taken
                if step - logged["streak_from"] >= DIVERGED_AFTER:
                    kept = f"{ck_path} keeps step {saved['step']}"
                    if saved["step"] is None:
                        kept = "nothing was saved"
                    raise TrainingDiverged(
                        f"steps {logged['streak_from'] + 1}-{step} all had non-finite gradients "
                        f"(loss {m['loss']}, gradient norm {m['grad_norm']}); stopped, {kept}"
                    )
                logged.update(step=step, skipped=skipped)
                now = time.perf_counter()
                # rows/s over the steps since the last line, validation and saving excluded
                busy = now - clock["window"] - clock["paused"]
                steps = step - clock["window_step"]
                rate = steps * cfg.batch_size / busy if steps and busy > 0 else None
                # visible history tokens (None: no timed step yet, only the compiling one)
                tokens = None if rate is None else rate * m["tokens"] / cfg.batch_size
                clock.update(window=now, window_step=step, paused=0.0)
                metrics["train"].append(
                    {
                        "step": step,
                        **m,
                        "skipped_steps": skipped,
                        "rows_per_s": rate,
                        "tokens_per_s": tokens,
                    }
                )
                if progress is not None:
                    progress.write(_line(step, cfg.steps, m, rate, tokens, skipped) + "\n")
                    progress.flush()
            if step % cfg.eval_every == 0 or step == cfg.steps:
                t = time.perf_counter()
                v = validation(taken, data.val, stats, cfg)
                metrics["val"].append({"step": step, **v})
                if progress is not None:
                    progress.write(f"  validation at step {step}: loss {v['loss']:.4f}\n")
                clock["paused"] += time.perf_counter() - t
            state = taken  # the step and its rows are whole: from here an interrupt keeps it
            if step % cfg.save_every == 0 or step == end:
                write(state)
    except KeyboardInterrupt:
        write(state)  # the last whole step: one cut short is taken again on resume
        raise
    return metrics
