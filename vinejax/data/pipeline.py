"""Demonstrations to a dataset: rollout -> segmentation -> nodes and edges -> shards.

`collect_dataset` runs a `collect.Schedule` batch by batch on either engine (one shard
per batch, `datasets.DatasetWriter`), on one device or split over a mesh, with a
progress line. The simulation itself is `collect.rollout`; this module only strings
the stages together, keeps time and reports.

Each batch runs in a worker thread while the calling thread reports progress and stays
responsive to Ctrl-C. On the C engine (which returns to the host every control period
anyway) the task's `step` also reports finished episodes to the host, so progress
counts episodes within a batch and an interrupt stops the rollout at the next control
period; on MJX progress counts whole batches and an interrupt abandons the running
batch. Either way the shards already written stay, and the manifest says
`complete: false`.

On the C engine `lanes` batches may run at once, each on its own thread with its own
copy of the one rollout program: while one lane's physics runs on the engine's threads
(one lane at a time), another's jitted task code runs, which is otherwise serial
between physics calls. Every lane runs the batch's shape, so every episode is computed
by the same program as with one lane, and the dataset is the same whatever the lanes.
(Sub-batches would not be: XLA:CPU hands some reductions to YNNPACK by their size, which
sums in another order, so a program of another batch size rounds differently.)
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import hostcall, parallel
from vinejax.data import collect, datasets
from vinejax.data import operators as ops
from vinejax.envs import base, engine, registry
from vinejax.envs.task import Task

REPORT_EVERY_S = 5.0  # progress lines to a file or pipe; a terminal's line updates twice a second
STOP_WAIT_S = 3.0  # how long an interrupt waits for the running batch to stop
# C-engine threads from which two lanes are the default: on 16 cores two made collection
# 1.22-1.47x faster, on 2 cores 0.94-1.14x (bench/results/collect_lanes*.json)
LANES_FROM_THREADS = 16


@dataclasses.dataclass
class Progress:
    """What the running collection has done (written by the worker and the step callback)."""

    total: int  # episodes in the schedule
    batches: int
    batch: int = 0  # 1-based index of the oldest running batch
    batch_episodes: int = 0  # real (not padding) episodes of the running batches
    batch_done: int = 0  # of those, finished
    running: int = 1  # batches running at once (lanes)
    done: int = 0  # episodes in shards written
    phase: str = "starting"
    start: float = dataclasses.field(default_factory=time.perf_counter)
    compile_s: float = 0.0
    stop: bool = False


class Interrupted(Exception):
    """Raised by the worker when an interrupt asked the running batch to stop."""


def _report_done(progress: Progress | None, done) -> np.ndarray:
    """The host side of `_counting`: counts the batch's real episodes that are done, and
    answers all done once asked to stop (the rollout's loop ends; the batch is discarded)."""
    done = np.asarray(done)
    if progress is None:  # a counting task run outside a collection
        return done
    if progress.stop:
        return np.ones_like(done)
    progress.batch_done = int(done.reshape(-1)[: progress.batch_episodes].sum())
    return done


class _Listener:
    """Where a counting task's callback reports: the Progress of the collection holding it
    (or a `_Lane` of it)."""

    progress: Progress | None = None


class _Lane:
    """One lane's view of the collection's Progress, for its counting task: the real
    episodes of the batch the lane runs and how many are done, which add into the running
    batches' totals; stop is the collection's. lanes: every lane's view, this one too;
    lock: theirs, so that a sum taken in one lane's thread never overwrites a newer one."""

    def __init__(self, progress: Progress, lanes: list[_Lane], lock: threading.Lock):
        self._progress, self._lanes, self._lock = progress, lanes, lock
        self._episodes = self._done = 0

    @property
    def stop(self) -> bool:
        return self._progress.stop

    @property
    def batch_episodes(self) -> int:
        return self._episodes

    @batch_episodes.setter
    def batch_episodes(self, n: int) -> None:
        with self._lock:
            self._episodes = n
            self._progress.batch_episodes = sum(lane._episodes for lane in self._lanes)

    @property
    def batch_done(self) -> int:
        return self._done

    @batch_done.setter
    def batch_done(self, n: int) -> None:
        with self._lock:
            self._done = n
            self._progress.batch_done = sum(lane._done for lane in self._lanes)


def _counting(task: Task, listener: _Listener, slot: int) -> Task:
    """The task with a `step` that also reports finished episodes to `listener.progress`.

    Only for the C engine, whose physics already makes a host call every control
    period; the callback returns `done` unchanged (so the results are those of the plain
    task), or all true when asked to stop, which ends the rollout's loop at the next
    control period (an exception in a callback would end it too, but JAX logs it with a
    traceback). slot: which of the process's counting tasks of `task` this is; the host
    call's key names it, so that the first collection of every process compiles the
    same, cacheable, program.
    """
    key = f"vinejax.counting/{task.name}/{slot}"

    def step(params, state, action):
        state = task.step(params, state, action)
        (done,) = hostcall.call(
            key,
            lambda done: [_report_done(listener.progress, done)],
            [jax.ShapeDtypeStruct(state.done.shape, jnp.bool_)],
            state.done,
            vmap_method="expand_dims",
        )
        return dataclasses.replace(state, done=done)

    return dataclasses.replace(task, step=step)


# Counting tasks not in use, per task: kept for the process so that a collection reuses the
# rollout an earlier one compiled (tasks hash by identity: a new counting task would
# trace and compile again).
_idle_counting: dict[Task, list[tuple[Task, _Listener]]] = {}
_made_counting: dict[Task, int] = {}
_idle_lock = threading.Lock()


def _take_counting(task: Task, progress: Progress) -> tuple[Task, _Listener]:
    """A counting task of `task` reporting to `progress`, held by one collection at a time
    (concurrent collections get their own); `_return_counting` gives it back."""
    with _idle_lock:
        idle = _idle_counting.get(task)
        if idle:
            held = idle.pop()
        else:  # building one only wraps `step`: nothing is traced under the lock
            slot = _made_counting.get(task, 0)
            _made_counting[task] = slot + 1
            listener = _Listener()
            held = _counting(task, listener, slot), listener
    held[1].progress = progress
    return held


def _return_counting(task: Task, counting: Task, listener: _Listener) -> None:
    """Only after a collection that finished: an interrupted one's batch may still be
    running, and its callback must go on answering "stop"."""
    listener.progress = None
    with _idle_lock:
        _idle_counting.setdefault(task, []).append((counting, listener))


def significant(x: float, digits: int = 3) -> str:
    """x with `digits` significant digits, trailing zeros kept and no exponent: 3.00,
    0.166, 15.2, 1520."""
    if x == 0 or not math.isfinite(x):
        return f"{x:.{digits - 1}f}"
    decimals = lambda v: max(0, digits - 1 - math.floor(math.log10(abs(v))))
    rounded = round(x, decimals(x))  # may gain a digit (9.996 -> 10.0): count again
    return f"{rounded:.{decimals(rounded)}f}"


def _rate(episodes: int, seconds: float) -> str:
    if episodes <= 0 or seconds <= 0:
        return "rate: after the first episodes finish"
    rate = episodes / seconds
    if rate >= 0.01:
        return f"{significant(rate)} episodes/s"
    return f"{significant(seconds / episodes)} s/episode"


def format_progress(p: Progress) -> str:
    """One progress line: episodes done (within the running batch too), time, rate."""
    elapsed = time.perf_counter() - p.start
    done = p.done + p.batch_done
    bar = "#" * int(20 * done / max(p.total, 1))
    last = min(p.batch + p.running - 1, p.batches)
    batch = (
        f"batch {p.batch}/{p.batches}"
        if last <= p.batch
        else f"batches {p.batch}-{last}/{p.batches}"
    )
    batch += f" {p.phase}"
    if p.phase == "simulating" and p.batch_done:
        batch += f" ({p.batch_done}/{p.batch_episodes} done)"
    return (
        f"[{bar:20}] {done}/{p.total} episodes  {batch}  {elapsed:.0f} s  "
        f"{_rate(done, elapsed - p.compile_s)}"
    )


class _Reporter:
    """Writes progress lines: rewritten in place on a terminal, every REPORT_EVERY_S else.
    The batch's worker thread may report too (a compile starting), hence the lock."""

    def __init__(self, stream):
        self.stream = stream
        self.tty = stream is not None and getattr(stream, "isatty", lambda: False)()
        self.last = -float("inf")
        self.lock = threading.Lock()

    def __call__(self, p: Progress, force: bool = False) -> None:
        if self.stream is None:
            return
        with self.lock:
            now = time.perf_counter()
            if not force and now - self.last < (0.5 if self.tty else REPORT_EVERY_S):
                return
            self.last = now
            line = format_progress(p)
            self.stream.write(f"\r{line:100}" if self.tty else line + "\n")
            self.stream.flush()

    def end(self) -> None:
        if self.stream is not None and self.tty:
            self.stream.write("\n")
            self.stream.flush()


class _Worker:
    """fn() in a daemon thread, started at once; `result` waits for it."""

    def __init__(self, fn):
        self._box = {}

        def work():
            try:
                self._box["out"] = fn()
            except BaseException as e:  # handed to the waiting thread
                self._box["err"] = e

        self._thread = threading.Thread(target=work, name="vinejax-batch", daemon=True)
        self._thread.start()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)

    def result(self, progress: Progress, report: _Reporter):
        """fn's result, reporting while it runs. On Ctrl-C asks every running batch to stop
        (`progress.stop`), waits STOP_WAIT_S at most and re-raises KeyboardInterrupt."""
        try:
            while self._thread.is_alive():
                self._thread.join(0.25)
                report(progress)
        except KeyboardInterrupt:
            _stop(progress, [self])
            raise
        err = self._box.get("err")
        if isinstance(err, Interrupted):  # stopped before the caller saw the signal
            raise KeyboardInterrupt from err
        if err is not None:
            raise err
        return self._box["out"]


def _stop(progress: Progress, workers) -> None:
    """Asks every running batch to stop and waits STOP_WAIT_S at most for them all (a
    batch on MJX runs to its end: its daemon thread is left behind)."""
    progress.stop = True
    deadline = time.perf_counter() + STOP_WAIT_S
    for w in workers:
        w.join(max(0.0, deadline - time.perf_counter()))


def lanes_for(
    params: base.EnvParams, episodes: int, batch_size: int, mesh=None, lanes: int | None = None
) -> int:
    """The batches a collection runs at once: `lanes`, by default two for a C-engine
    collection on one device with LANES_FROM_THREADS threads or more, one otherwise (the
    dataset is the same either way); never more than the collection has batches."""
    if lanes is None:
        many = params.engine == engine.C and params.c_engine.threads >= LANES_FROM_THREADS
        lanes = 2 if many and mesh is None else 1
    return min(lanes, -(-episodes // max(batch_size, 1)))


def batch_key(key: jax.Array, b: int) -> jax.Array:
    """The key of a collection's batch b; its episodes take split(batch_key, batch_size)."""
    return jax.random.fold_in(key, b)


def episode_keys(key: jax.Array, batch_size: int, episodes) -> jax.Array:
    """[len(episodes)] rollout keys that `collect_dataset(key=key, batch_size=batch_size)`
    gave these episodes (indices into its schedule): what reproduces one of them."""
    episodes = np.asarray(episodes, np.int64)
    keys = {b: jax.random.split(batch_key(key, b), batch_size) for b in set(episodes // batch_size)}
    return jnp.stack([keys[i // batch_size][i % batch_size] for i in episodes])


def collect_dataset(
    task,
    schedule: collect.Schedule,
    out,
    key: jax.Array,
    batch_size: int = 256,
    params: base.EnvParams | None = None,
    n_steps: int | None = None,
    mesh=None,
    cfg=None,
    progress=sys.stderr,
    info: dict | None = None,
    overwrite: bool = False,
    append: bool = False,
    lanes: int | None = None,
) -> dict:
    """Runs a schedule batch by batch (rollout -> segment -> nodes/edges) into a dataset
    directory `out` (`datasets.DatasetWriter`, one shard per batch). Returns timings and the
    batch layout. params: default `task.make_params(engine=engine.default_engine())`.
    mesh: split each batch over its "data" axis (`collect.sharded_rollout`). progress: a
    stream for progress lines (None: quiet). overwrite / append: what to do where `out`
    already holds a dataset (`datasets.check_target`; by default it is refused). lanes:
    batches simulated at once (C engine on one device; `lanes_for`), the same
    dataset whatever the number; each lane compiles its own copy of the rollout (its
    counting task is its own) and holds a batch.

    Every batch has the same shape (the last is padded with repeats that are not kept), so
    everything compiles once; on one device the rollout is compiled ahead of the first
    batch and `compile_s` reports it apart. KeyboardInterrupt stops the collection within
    seconds and keeps the shards written (the manifest says `complete: false`).

    The rate (`episodes_per_s`) is steady where it can be: over the batches written after
    the first `lanes` (which hold the compiles and warm-ups), from the write before the
    first of them to the last (with one lane, every batch after the first).
    """
    task = registry.get(task)
    params = task.make_params(engine=engine.default_engine()) if params is None else params
    n_steps = params.max_steps if n_steps is None else n_steps
    cfg = datasets.DatasetConfig() if cfg is None else cfg
    n = len(schedule)
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size}: expected 1 or more")
    batch_size = min(batch_size, n) if mesh is None else batch_size
    if lanes is not None and lanes < 1:
        raise ValueError(f"lanes={lanes}: expected 1 or more")
    if lanes is not None and lanes > 1 and (mesh is not None or params.engine != engine.C):
        where = "a device mesh" if mesh is not None else f"the {params.engine} engine"
        raise ValueError(f"lanes={lanes}: only the C engine on one device has lanes, not {where}")
    lanes = lanes_for(params, n, batch_size, mesh, lanes)  # a lane without a batch: none
    bounds = [(lo, min(lo + batch_size, n)) for lo in range(0, n, batch_size)]
    layout = None
    if mesh is not None:
        layout = parallel.batch_layout(mesh, global_batch=batch_size)
        params = parallel.replicate(params, mesh)
    info = dict(info or {})
    info.update(
        paths=list(schedule.paths),
        # the configurations this schedule actually runs, not every one of the task
        configs=[task.config_names[i] for i in sorted(set(schedule.config_ids.tolist()))],
        profiles=list(ops.PROFILE_NAMES),
        n_steps=n_steps,
        batch_size=batch_size,
        engine=params.engine,
        lanes=lanes,
    )
    state = Progress(total=n, batches=len(bounds), running=lanes)
    report = _Reporter(progress)
    counting = mesh is None and params.engine == engine.C
    views = [state]
    if lanes > 1:
        views, lock = [], threading.Lock()
        views.extend(_Lane(state, views, lock) for _ in range(lanes))
    held = [_take_counting(task, v) for v in views] if counting else [(task, None)] * lanes
    programs = []  # one compiled rollout per lane (each counts into its own view)

    def batch_args(b):
        idx = np.arange(bounds[b][0], bounds[b][0] + batch_size) % n  # pad the last batch
        return idx, schedule.rollout_inputs(batch_key(key, b), idx)

    def compile_rollouts():
        _, args = batch_args(0)
        for sim_task, _ in held:
            lowered = collect.rollout.lower(sim_task, params, *args, n_steps=n_steps, record=True)
            programs.append(lowered.compile())

    def run_batch(b):
        idx, args = batch_args(b)
        if mesh is not None:
            outcome, traj = collect.sharded_rollout(
                task, params, *args, n_steps=n_steps, record=True, mesh=mesh
            )
        else:
            outcome, traj = programs[b % lanes](params, *args)
        jax.block_until_ready(traj)
        if state.stop:
            raise Interrupted(f"batch {b + 1} interrupted")
        if b + 1 == state.batch:  # the oldest running batch: the one the progress line shows
            state.phase = "segmenting" + (" (compiles once)" if b == 0 else "")
        lo, hi = bounds[b]
        views[b % lanes].batch_done = hi - lo
        record = datasets.episodes_from_rollout(task, traj, outcome, schedule.meta(idx), cfg)
        return datasets.take_episodes(record, np.arange(hi - lo))

    running = {}

    def start(b):  # on the lane that ran batch b - lanes, written by now
        lo, hi = bounds[b]
        view = views[b % lanes]
        view.batch_done, view.batch_episodes = 0, hi - lo
        running[b] = _Worker(lambda: run_batch(b))

    writer = datasets.DatasetWriter(out, task.name, info, overwrite=overwrite, append=append)
    written = []  # seconds from the start (compile included) at which each batch was written
    t0 = time.perf_counter()
    try:
        state.batch = 1
        if mesh is None:
            state.phase = "compiling the rollout"
            report(state, force=True)  # at once: a compile can take minutes (MJX)
            _Worker(compile_rollouts).result(state, report)
            state.compile_s = time.perf_counter() - t0
        for b in range(state.running):
            start(b)
        for b, (_, hi) in enumerate(bounds):
            state.batch, state.phase = b + 1, "simulating"
            report(state, force=b == 0)  # at once for the first; then with the reporter's pace
            record = running.pop(b).result(state, report)
            writer.add(record)
            views[b % lanes].batch_episodes = views[b % lanes].batch_done = 0
            state.done = hi
            written.append(time.perf_counter() - t0)
            if b + lanes < len(bounds):
                start(b + lanes)
            state.phase = "written"
            report(state, force=True)
        writer.close()
        if counting:
            for sim_task, listener in held:
                _return_counting(task, sim_task, listener)
    except BaseException as e:
        _stop(state, running.values())
        report.end()
        writer.abandon()
        if progress is not None:
            what = "interrupted" if isinstance(e, KeyboardInterrupt) else "failed"
            progress.write(f"{what}: {writer.on_disk()}\n")
            progress.flush()
        raise
    report.end()
    compile_s = state.compile_s
    first = state.running  # batches of the first wave: the compiles and warm-ups are theirs
    if len(bounds) > first:
        steady_s = written[-1] - written[first - 1]
        steady_episodes, basis = n - bounds[first][0], "steady"
    elif lanes == 1:
        steady_s, steady_episodes, basis = written[0] - compile_s, n, "first batch"
    else:
        steady_s, steady_episodes, basis = written[-1] - compile_s, n, "first batches"
    return {
        "episodes": n,
        "engine": params.engine,
        "batches": len(bounds),
        "batch_size": batch_size,
        "per_device": layout.per_device if layout else batch_size,
        "devices": layout.n_devices if layout else 1,
        "wall_s": float(written[-1]),
        "first_batch_s": float(written[0]),
        "compile_s": float(compile_s) if mesh is None else None,
        "episodes_per_s": float(steady_episodes / max(steady_s, 1e-9)),
        # "steady": batches after the first `lanes`; "first batch(es)": their time less the
        # rollout compile (with a mesh, the compile is not separated and is included)
        "rate_basis": basis,
        "lanes": lanes,
    }
