"""Float64 central finite differences as an independent reference for gradients."""

import jax
import jax.numpy as jnp
import numpy as np


def to_f64(tree):
    return jax.tree.map(
        lambda x: (
            jnp.asarray(x, jnp.float64) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x
        ),
        tree,
    )


def assert_grads_match_fd(f, args, *, directions=3, h=1e-5, rtol=1e-6, seed=0):
    """Checks jax.grad(f) against central differences along random directions.

    f: scalar function of `args` (a pytree of float64 arrays). For each random unit
    direction v: (f(a + h v) - f(a - h v)) / 2h must equal <grad f(a), v>.
    """
    grad = jax.jit(jax.grad(f))(args)
    # the differences in one program: op by op they compile a few programs per leaf shape
    central = jax.jit(lambda a, v: (f(_shift(a, v, h)) - f(_shift(a, v, -h))) / (2 * h))
    along = jax.jit(
        lambda g, v: sum(jnp.vdot(x, d) for x, d in zip(jax.tree.leaves(g), jax.tree.leaves(v)))
    )
    leaves, treedef = jax.tree.flatten(args)
    rng = np.random.default_rng(seed)
    for _ in range(directions):
        v = [rng.standard_normal(np.shape(x)) for x in leaves]
        norm = np.sqrt(sum(np.sum(x**2) for x in v))
        v = jax.tree.unflatten(treedef, [jnp.asarray(x / norm) for x in v])
        numeric, analytic = central(args, v), along(grad, v)
        scale = max(abs(float(analytic)), abs(float(numeric)), 1e-3)
        assert abs(float(numeric - analytic)) <= rtol * scale, (float(numeric), float(analytic))


def _shift(args, v, step):
    return jax.tree.map(lambda a, d: a + step * d, args, v)
