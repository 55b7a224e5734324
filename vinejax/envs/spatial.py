"""Small rotation helpers (quaternions are MuJoCo's w, x, y, z)."""

from __future__ import annotations

import jax.numpy as jnp


def yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)], axis=-1)


def yaw_matrix(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = 0.0 * yaw, 1.0 + 0.0 * yaw
    return jnp.stack(
        [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2
    )


def matrix_yaw(rot):
    """Heading of the x axis of rot [..., 3, 3] in the world xy plane."""
    return jnp.arctan2(rot[..., 1, 0], rot[..., 0, 0])


def tilt(rot):
    """Angle between the body z axis and world z (rad)."""
    return jnp.arccos(jnp.clip(rot[..., 2, 2], -1.0, 1.0))


def wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def quat_matrix(q):
    """Rotation matrices [..., 3, 3] of unit quaternions [..., 4] (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_mul(a, b):
    """Hamilton product a * b of quaternions [4] (w, x, y, z): rotate by b, then by a."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )
