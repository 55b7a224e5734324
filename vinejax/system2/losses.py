"""System 2 losses: token cross-entropy on edges and next nodes, expectile TD on the value
with first-exit targets, and binary cross-entropy on the failure head.

For a D_sys2 tuple (n_k, e_k, n_k+1, z, l, s0, r_k, terminal) (paper, Node Evaluation):

    y_k = 1                      e_k is `<done>` of a successful episode (r_k = 1, terminal)
          0                      n_k+1 is in F (terminal, r_k = 0)
          gamma V_target(n_k+1)  otherwise
    i.e. y_k = r_k + gamma (1 - terminal_k) V_target(n_k+1)      (appendix, Bellman target)

    L_val = E[ |tau_e - 1(u < 0)| u^2 ],  u = y_k - V(n_k | z_0:k-1, l, s0)

With `td_lambda` > 0 (episode rows only) the target mixes in the episode's own
continuation: y_k = gamma ((1 - lambda) V_target(n_k+1) + lambda y_k+1) before a terminal
tuple (`lambda_targets`); 0, the default, is the paper's one-step target above.
V_target is the value head under an EMA of the parameters (`optim.ema_update`). With
u = y - V, tau_e > 0.5 weighs under-estimates more (optimistic), tau_e < 0.5
over-estimates (conservative); tau_e = 0.5 is mean regression, and with gamma = 1 V is
then the success probability under the data's own continuations (appendix,
Proposition 1). The minimiser over Bernoulli(p) targets is the tau-expectile
tau p / (tau p + (1 - tau)(1 - p)).

A tuple row is one D_sys2 tuple: the episode's history up to n_k+1 (compacted, see
`model.py`), with the LM loss on the tokens of e_k and n_k+1 (of e_k alone after
`<done>`), V read at the `</node>` of n_k, V_target at that of n_k+1 and the failure head
at the `</edge>` of e_k.
An episode row holds every tuple of one episode in one pass: the model is causal past the
prefix, so each tuple's tokens, V and V_target come out as in its own tuple row, and the
shared history is run once instead of once per tuple (`test_system2` checks the losses
agree).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.data.datasets import Sys2Batch, Sys2Table
from vinejax.scene import text
from vinejax.system2 import model as M
from vinejax.types import pytree_dataclass


@dataclasses.dataclass(frozen=True)
class LossConfig:
    tau: float = 0.5  # tau_e; the paper's main text uses 0.7, its appendix argues for < 0.5
    gamma: float = 1.0  # 1: V is the first-exit success probability (appendix)
    # TD(lambda) over an episode row's tuples: 0 is the one-step target above; lambda > 0
    # mixes in the episode's own continuation (1: its outcome), which does not wait for
    # V_target to carry success back one edge at a time
    td_lambda: float = 0.0
    ema: float = 0.995  # per-step decay of the target parameters
    lm_weight: float = 1.0
    value_weight: float = 1.0  # 0 for variants that never read V (Tree, Chain)
    failure_weight: float = 0.1

    def __post_init__(self):
        if not 0.0 < self.tau < 1.0:
            raise ValueError(f"LossConfig.tau={self.tau!r}; expected a number in (0, 1)")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"LossConfig.gamma={self.gamma!r}; expected a number in (0, 1]")
        if not 0.0 <= self.td_lambda <= 1.0:
            raise ValueError(
                f"LossConfig.td_lambda={self.td_lambda!r}; expected a number in [0, 1]"
            )
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"LossConfig.ema={self.ema!r}; expected a number in [0, 1)")
        for name in ("lm_weight", "value_weight", "failure_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"LossConfig.{name}={getattr(self, name)!r}; expected >= 0")


def expectile(u: jax.Array, tau: float) -> jax.Array:
    """|tau - 1(u < 0)| u^2, elementwise."""
    return jnp.abs(tau - (u < 0).astype(u.dtype)) * jnp.square(u)


def td_targets(reward, terminal, next_value, gamma: float) -> jax.Array:
    """First-exit targets y = r + gamma (1 - terminal) V_target(n_k+1), all [B]."""
    return jnp.where(terminal, reward.astype(jnp.float32), gamma * next_value)


def lambda_targets(reward, terminal, next_value, valid, gamma: float, lam: float) -> jax.Array:
    """First-exit TD(lambda) targets over the tuples of episode rows, all [B, J]:

        y_j = r_j                                                  terminal_j
              gamma ((1 - lam) V_target(n_j+1) + lam y_j+1)        tuple j+1 in the row
              gamma V_target(n_j+1)                                otherwise

    lam = 0 gives `td_targets`; lam = 1 the discounted outcome of the episode."""
    reward = reward.astype(jnp.float32)
    has_next = jnp.concatenate([valid[:, 1:], jnp.zeros_like(valid[:, :1])], axis=1)

    def back(y_next, x):
        r, term, v_next, more = x
        boot = jnp.where(more, (1.0 - lam) * v_next + lam * y_next, v_next)
        y = td_targets(r, term, boot, gamma)
        return y, y

    columns = (reward.T, terminal.T, next_value.T, has_next.T)
    _, y = jax.lax.scan(back, jnp.zeros_like(reward[:, 0]), columns, reverse=True)
    return y.T


# ----------------------------------------------------------------------------- training rows


@pytree_dataclass
class Rows:
    """D_sys2 tuples as model inputs, J of them per row: J = 1 for a tuple row (the history
    up to n_k+1), J = MAX_TUPLES for an episode row (the whole episode: every tuple j <= k
    of its last tuple k). body: int[B, T] compacted history; target: bool[B, T] tokens the
    LM loss predicts (those of e_j and n_j+1 of every tuple the row holds);
    node_end / next_end: int[B, J] positions of the `</node>` of n_j and of n_j+1 (n_j
    again after `<done>`); edge_end: int[B, J] that of the `</edge>` of e_j; done:
    bool[B, J] e_j is `<done>`; valid: bool[B, J] the row holds tuple j; overflow: bool[B]
    the history did not fit in T (its loss would be wrong: `history_len` checks a table
    beforehand)."""

    body: jax.Array
    target: jax.Array
    node_end: jax.Array
    next_end: jax.Array
    edge_end: jax.Array
    done: jax.Array
    valid: jax.Array
    overflow: jax.Array


def _rows(batch: Sys2Batch, length: int, whole: bool) -> Rows:
    b, n, node_len = batch.nodes.shape
    e = batch.edges.shape[-1]
    stride = node_len + e
    k = batch.k
    body = M.fixed_body(batch.nodes, batch.edges)  # [B, N L + (N - 1) E]
    slot = jnp.arange(body.shape[1])[None, :]
    edge_start = (k * stride + node_len)[:, None]
    done_k = batch.edge[:, 1] == text.DONE_TOKEN
    cut = edge_start + e + jnp.where(done_k, 0, node_len)[:, None]  # history ends after n_k+1
    body = jnp.where(slot < cut, body, text.PAD)
    first = node_len if whole else edge_start  # whole episodes: every edge and node after n_0
    target = (slot >= first) & (slot < cut) & (body != text.PAD)

    j = jnp.arange(batch.edges.shape[1])[None, :] if whole else k[:, None]  # [B or 1, J]
    j = jnp.broadcast_to(j, (b, j.shape[1]))
    rows = jnp.arange(b)[:, None]
    done = batch.edges[rows, j, 1] == text.DONE_TOKEN

    def end_of(node_index):  # [B, J] fixed-slot position of the `</node>` of a node
        tokens = batch.nodes[rows, node_index]  # [B, J, L]
        return node_index * stride + jnp.argmax(tokens == text.END_NODE, -1)

    fixed_node_end = end_of(jnp.minimum(j, n - 1))
    fixed_next_end = jnp.where(done, fixed_node_end, end_of(jnp.minimum(j + 1, n - 1)))
    fixed_edge_end = M.fixed_edge_ends(batch.edges, node_len)[rows, j]
    fixed_edge_end = jnp.minimum(fixed_edge_end, body.shape[1] - 1)  # slots past the body
    compacted, where = M.compact(body, length)
    target_c = (
        jnp.zeros((b, length), bool).at[rows, jnp.maximum(where, 0)].max(target & (where >= 0))
    )
    return Rows(
        body=compacted,
        target=target_c,
        node_end=jnp.maximum(where[rows, fixed_node_end], 0),
        next_end=jnp.maximum(where[rows, fixed_next_end], 0),
        edge_end=jnp.maximum(where[rows, fixed_edge_end], 0),
        done=done,
        valid=j <= k[:, None],
        overflow=jnp.any((body != text.PAD) & (where < 0), 1),
    )


def training_rows(batch: Sys2Batch, length: int) -> Rows:
    """The tuple rows (J = 1) of a D_sys2 batch, compacted to `length` body tokens."""
    return _rows(batch, length, whole=False)


def episode_rows(batch: Sys2Batch, length: int) -> Rows:
    """The episode rows (J = MAX_TUPLES) of a batch of each episode's last tuple."""
    return _rows(batch, length, whole=True)


def history_lengths(table: Sys2Table) -> np.ndarray:
    """Host-side: int[N] compacted body tokens of each row's history, n_0 e_0 ... e_k n_k+1
    as `_rows` builds it (n_k+1 is n_k itself after `<done>`; node slots past an episode's
    chain are not read, whatever they hold)."""
    e, k = np.asarray(table.episode), np.asarray(table.k)
    nodes = np.cumsum(np.sum(np.asarray(table.node_tokens) != text.PAD, -1), 1)
    edges = np.cumsum(np.sum(np.asarray(table.edge_tokens) != text.PAD, -1), 1)
    return nodes[e, np.asarray(table.next_node)[e, k]] + edges[e, k]


def history_len(table: Sys2Table) -> int:
    """Host-side: the longest compacted history (body tokens) of any row of the table."""
    return int(history_lengths(table).max())


# ----------------------------------------------------------------------------- the loss


def loss_sums(
    params,
    target_params,
    batch: Sys2Batch,
    weight: jax.Array,
    model_cfg: M.Config,
    cfg: LossConfig,
    state_stats: dict | None = None,
    reward: jax.Array | None = None,
    terminal: jax.Array | None = None,
) -> dict:
    """The loss of a batch as weighted sums (weight float[B], 0 for padding rows), each
    with what it is divided by: lm / lm_n (target tokens), value, failure, v, y / n
    (tuples), tokens. `reduce_sums` makes them the mean loss; sums of several batches,
    added leaf by leaf, reduce to the loss of the batches as one.

    With reward and terminal float/bool[B, MAX_TUPLES] (each row's episode), the rows are
    episode rows (`episode_rows`: batch holds each episode's last tuple) and every tuple of
    an episode counts once, as it would as a row of its own; without, tuple rows. Both
    weigh each LM target token and each tuple's value and failure terms alike."""
    whole = reward is not None
    if whole:
        rows = episode_rows(batch, model_cfg.max_len)
    elif cfg.td_lambda > 0:
        raise ValueError("LossConfig.td_lambda > 0 needs episode rows (reward and terminal)")
    else:
        rows = training_rows(batch, model_cfg.max_len)
        reward, terminal = batch.reward[:, None], batch.terminal[:, None]
    s0 = M.normalise_state(state_stats, batch.s0)
    heads = M.apply_model(params, model_cfg, batch.instruction, s0, rows.body)
    r = jnp.arange(rows.body.shape[0])[:, None]
    w = weight.astype(jnp.float32)

    # Tokens of e_k and n_k+1, each predicted from the visible token before it.
    logp = jax.nn.log_softmax(heads.logits[:, :-1])
    nll = -jnp.take_along_axis(logp, rows.body[:, 1:, None], -1)[..., 0]
    tmask = rows.target[:, 1:] * w[:, None]

    wt = w[:, None] * rows.valid  # [B, J] weight of each tuple
    v = heads.value[r, rows.node_end]
    if cfg.value_weight > 0:
        target_heads = M.apply_model(
            jax.lax.stop_gradient(target_params), model_cfg, batch.instruction, s0, rows.body
        )
        v_next = target_heads.value[r, rows.next_end]
        y = lambda_targets(reward, terminal, v_next, rows.valid, cfg.gamma, cfg.td_lambda)
        value = jnp.sum(wt * expectile(y - v, cfg.tau))
    else:
        y, value = jnp.zeros_like(v), jnp.zeros(())

    # The failure head reads the edge, not the node it leads to: the world model decodes
    # the likeliest next node, and the search needs the chance that it is a failure.
    failed = terminal & (reward == 0) & ~rows.done
    logit = heads.failure[r, rows.edge_end]
    failure = jnp.logaddexp(0.0, logit) - failed * logit  # -log sigmoid(+-logit)
    return {
        "lm": jnp.sum(nll * tmask),
        "lm_n": jnp.sum(tmask),
        "value": value,
        "failure": jnp.sum(wt * failure),
        "v": jnp.sum(wt * v),
        "y": jnp.sum(wt * y),
        "n": jnp.sum(wt),
        "tokens": jnp.sum((rows.body != text.PAD) * w[:, None]),  # visible body tokens
    }


def reduce_sums(sums: dict, cfg: LossConfig):
    """(loss, metrics dict of scalars: loss, lm, value, failure, v_mean, y_mean, tokens)
    from `loss_sums` (of one batch, or added over several)."""
    lm = sums["lm"] / jnp.maximum(sums["lm_n"], 1.0)
    per_tuple = lambda x: x / jnp.maximum(sums["n"], 1.0)
    value, failure = per_tuple(sums["value"]), per_tuple(sums["failure"])
    loss = cfg.lm_weight * lm + cfg.value_weight * value + cfg.failure_weight * failure
    metrics = {
        "loss": loss,
        "lm": lm,
        "value": value,
        "failure": failure,
        "v_mean": per_tuple(sums["v"]),
        "y_mean": per_tuple(sums["y"]),
        "tokens": sums["tokens"],
    }
    return loss, metrics
