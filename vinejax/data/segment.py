"""Keyframes from gripper events, and the edge each segment between them executes.

A demonstration is cut where the gripper does something a person watching would call
the end of a subgoal (as the paper's annotators did):

- open -> closed: a grasp (plug) / pick (drawer) ends once the fingers have stopped;
- closed -> open: an insert / place / put ends once the fingers have stopped;
- open -> open: a push / close ends when the tool, having gone down with the gripper
  open and stayed open, rises again (`SegmentConfig.drop`, `rise`).

An episode that ends (success or failure) with an event still pending gets that event
at its final frame. Each event is labelled from the observations alone, never from the
operator's plan: the object nearest the tool when the gripper command changes, the
socket nearest the released charger, whether a can was released beside a distractor
left in the drawer or in the tray's middle, and whether a pass went down inside the
tray (a push of what lies in it) or in front of it (a close). So `segment` is what one would run on teleoperation logs, and comparing
its edges with the commanded plan measures it.

Pure JAX (a `lax.scan` over time); vmap over episodes.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from vinejax.envs import registry, robot
from vinejax.envs import task as task_protocol
from vinejax.types import pytree_dataclass, replace

MAX_SEGMENTS = task_protocol.MAX_EDGES + 1  # a plan's edges and a trailing, failed one
CLOSE_EVENT, OPEN_EVENT, PASS_EVENT = range(3)
UNLABELLED = task_protocol.UNLABELLED


@dataclasses.dataclass(frozen=True)
class SegmentConfig:
    finger_still: float = 2e-4  # m per control step: fingers this slow have stopped
    min_settle: int = 2  # control steps after a gripper command before it can settle
    max_settle: int = 20  # ... and after which it counts as settled anyway (1 s)
    drop: float = 0.04  # m the tool must go down for an open -> open excursion
    rise: float = 0.04  # m it must come back up to end one


@pytree_dataclass
class Segmentation:
    """Keyframes and edges of one episode (batch dimensions in front under vmap).

    keyframe[0] = 0 and keyframe[k + 1] ends segment k (padding: `end`); segment k spans
    frames [keyframe[k], keyframe[k + 1]) and executes edge[k] (verb, object, target).
    """

    keyframe: jax.Array  # int32[MAX_SEGMENTS + 1]
    edge: jax.Array  # int32[MAX_SEGMENTS, 3] (padding: -1)
    kind: jax.Array  # int32[MAX_SEGMENTS] CLOSE_EVENT | OPEN_EVENT | PASS_EVENT (padding: -1)
    n_edges: jax.Array  # int32[] events found (at most MAX_SEGMENTS)
    end: jax.Array  # int32[] final frame: the state after the last action
    overflow: jax.Array  # bool[] more events than MAX_SEGMENTS (the rest are dropped)


def episode_length(done: jax.Array) -> jax.Array:
    """int32[...] frames with an action that counts: up to and including the first done."""
    t = done.shape[-1]
    return jnp.where(jnp.any(done, -1), jnp.argmax(done, -1) + 1, t).astype(jnp.int32)


# ----------------------------------------------------------------------------- events


@pytree_dataclass
class _Carry:
    """What the scan over frames remembers."""

    g: jax.Array  # bool[] gripper commanded closed
    pending: jax.Array  # bool[] a gripper event waits for the fingers to settle
    t0: jax.Array  # int32[] frame of the last gripper command change
    kind: jax.Array  # int32[] CLOSE_EVENT | OPEN_EVENT of the pending event
    edge: jax.Array  # int32[3] its edge
    clean: jax.Array  # bool[] the gripper stayed open since the last event
    peak: jax.Array  # float32[] highest tool z since the last event
    down: jax.Array  # bool[] an open -> open excursion has gone down
    zmin: jax.Array  # float32[] its lowest tool z
    down_x: jax.Array  # float32[] the task's pass coordinate where it went down


def _events(task, obs, action, length, succeeded, cfg: SegmentConfig):
    """Per frame, three event slots (a settled gripper event, one begun at the episode's end,
    an open -> open pass): flags [T, 3], keyframes, kinds, edges."""
    n_frames = obs.shape[0]
    labels = jax.vmap(task.event_labels)(obs)
    z = robot.tool_position(obs)[:, 2]
    closed = action[:, robot.N_ARM] > 0.5
    finger_speed = jnp.max(jnp.abs(jnp.diff(obs[:, 12:14], axis=0, prepend=obs[:1, 12:14])), -1)
    final = jnp.minimum(length, n_frames - 1)

    def step(c: _Carry, x):
        t, g, zt, speed, close_edge, open_edge, pass_x = x
        live, last = t < length, t == length - 1
        # gripper: a command change starts a pending event; it fires once the fingers stop
        change = live & (g != c.g) & (t > 0)
        waited = t - c.t0
        settled = (waited >= cfg.min_settle) & (
            (speed < cfg.finger_still) | (waited >= cfg.max_settle)
        )
        fire = live & c.pending & (settled | change | last)
        g_key = jnp.where(~settled & ~change & last, final, t)
        g_event = (fire, g_key, c.kind, c.edge)
        new_kind = jnp.where(g, CLOSE_EVENT, OPEN_EVENT)
        pending = jnp.where(change, ~last, c.pending & ~fire)
        # the episode ends as the gripper changes, or succeeds holding (a plug seated in hand)
        end_fire = last & (change | (succeeded & g))
        end_event = (
            end_fire,
            final,
            jnp.where(change, new_kind, OPEN_EVENT),
            jnp.where(change & g, close_edge, open_edge),
        )
        # open -> open: down with the gripper open, still open, back up
        clean = jnp.where(change, ~g, c.clean & ~g)
        peak = jnp.where(change, zt, c.peak)  # highest point since the last event
        peak = jnp.where(c.down & ~change, peak, jnp.maximum(peak, zt))
        down = ~change & (c.down | (zt < peak - cfg.drop))
        start_down = down & ~c.down
        zmin = jnp.where(start_down, zt, jnp.minimum(c.zmin, zt))
        down_x = jnp.where(start_down, pass_x, c.down_x)
        up = down & (zt > zmin + cfg.rise)
        p_fire = live & clean & down & (up | last)
        p_event = (p_fire, jnp.where(up, t, final), jnp.int32(PASS_EVENT), task.pass_edge(down_x))
        ended = up | p_fire
        c = replace(
            c,
            g=jnp.where(live, g, c.g),
            pending=pending & live,
            t0=jnp.where(change, t, c.t0),
            kind=jnp.where(change, new_kind, c.kind),
            edge=jnp.where(change, jnp.where(g, close_edge, open_edge), c.edge),
            clean=clean,
            peak=jnp.where(ended, zt, peak),
            down=down & ~ended,
            zmin=zmin,
            down_x=down_x,
        )
        return c, tuple(jnp.stack(e) for e in zip(g_event, end_event, p_event))

    init = _Carry(
        g=closed[0],
        pending=jnp.zeros((), bool),
        t0=jnp.zeros((), jnp.int32),
        kind=jnp.int32(-1),
        edge=jnp.full(3, UNLABELLED, jnp.int32),
        clean=~closed[0],
        peak=z[0],
        down=jnp.zeros((), bool),
        zmin=z[0],
        down_x=jnp.zeros(()),
    )
    xs = (
        jnp.arange(n_frames, dtype=jnp.int32),
        closed,
        z,
        finger_speed,
        labels.close,
        labels.open,
        labels.pass_x,
    )
    _, (flag, key, kind, edge) = jax.lax.scan(step, init, xs)
    return flag, key, kind, edge, final


def segment(task, obs, action, done, success, cfg: SegmentConfig = SegmentConfig()) -> Segmentation:
    """Segmentation of one episode of task (Task, module or name): obs [T, OBS_DIM] (before
    each action), action [T, 7], done bool[T] (episode over after action t), success bool[]
    (how it ended). vmap for a batch."""
    return _segment(registry.get(task), obs, action, done, success, cfg)


@functools.partial(jax.jit, static_argnames=("task", "cfg"))
def _segment(task, obs, action, done, success, cfg: SegmentConfig) -> Segmentation:
    if obs.ndim != 2 or action.shape != (obs.shape[0], robot.N_ARM + 1):
        raise ValueError(
            f"segment takes one episode: obs [T, D] and action [T, {robot.N_ARM + 1}]; "
            f"got {obs.shape} and {action.shape} (vmap for a batch)"
        )
    length = episode_length(done)
    flag, key, kind, edge, final = _events(task, obs, action, length, success, cfg)
    flag, key, kind, edge = (a.reshape((-1,) + a.shape[2:]) for a in (flag, key, kind, edge))
    # events in time order (at one frame: slot order)
    slots = 3
    order = jnp.argsort(
        jnp.where(flag, key * slots + jnp.arange(key.shape[0]) % slots, jnp.iinfo(jnp.int32).max)
    )
    pick = order[:MAX_SEGMENTS]
    n = jnp.minimum(jnp.sum(flag), MAX_SEGMENTS).astype(jnp.int32)
    real = jnp.arange(MAX_SEGMENTS) < n
    keyframes = jnp.where(real, key[pick], final)
    return Segmentation(
        keyframe=jnp.concatenate([jnp.zeros(1, jnp.int32), keyframes.astype(jnp.int32)]),
        edge=jnp.where(real[:, None], edge[pick], -1),
        kind=jnp.where(real, kind[pick], -1),
        n_edges=n,
        end=final.astype(jnp.int32),
        overflow=jnp.sum(flag) > MAX_SEGMENTS,
    )


def segment_batch(
    task, obs, action, done, success, cfg: SegmentConfig = SegmentConfig()
) -> Segmentation:
    """`segment` vmapped over episodes: obs [B, T, D], action [B, T, 7], done [B, T],
    success [B]."""
    return jax.vmap(lambda o, a, d, s: segment(task, o, a, d, s, cfg))(obs, action, done, success)


def recovers_plan(seg: Segmentation, plans, plan_lens) -> jax.Array:
    """bool[B]: the segmented edges are exactly the commanded plan (plans [B, K, 3])."""
    k = plans.shape[1]
    idx = jnp.arange(MAX_SEGMENTS)
    expected = jnp.where(
        (idx < plan_lens[:, None])[..., None],
        jnp.pad(plans, ((0, 0), (0, MAX_SEGMENTS - k), (0, 0))),
        -1,
    )
    return (seg.n_edges == plan_lens) & jnp.all(seg.edge == expected, axis=(1, 2)) & ~seg.overflow
