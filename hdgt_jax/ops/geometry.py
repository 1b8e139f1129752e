"""2-D rigid-frame geometry: angle wrapping, frame changes and DeltaPose.

Every function works on numpy (float64 preprocessing) and jax.numpy (inside jit) arrays alike;
``xp`` is picked from the input. Poses are ``(..., 3)`` arrays ``(x, y, theta)``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def _xp(*arrays):
    return np if all(isinstance(a, np.ndarray | np.generic | float | int) for a in arrays) else jnp


def wrap_angle(theta):
    """Wraps angles to [-pi, pi)."""
    xp = _xp(theta)
    wrapped = (theta + xp.pi) % (2 * xp.pi) - xp.pi
    # Float round-off of the modulo can land exactly on +pi (e.g. for theta just below -pi).
    return xp.where(wrapped >= xp.pi, wrapped - 2 * xp.pi, wrapped)


def rotate(xy, theta):
    """Rotates points ``xy [..., 2]`` counter-clockwise by ``theta [...]`` (broadcast)."""
    xp = _xp(xy, theta)
    c, s = xp.cos(theta), xp.sin(theta)
    x, y = xy[..., 0], xy[..., 1]
    return xp.stack([c * x - s * y, s * x + c * y], axis=-1)


def to_local(xy, ref):
    """Expresses global points ``xy [..., 2]`` in the frame ``ref [..., 3]`` (broadcast)."""
    return rotate(xy - ref[..., :2], -ref[..., 2])


def to_global(xy, ref):
    """Inverse of ``to_local``: frame-``ref`` points back to the global frame."""
    return rotate(xy, ref[..., 2]) + ref[..., :2]


def delta_pose(src_ref, dst_ref):
    """DeltaPose(u -> v) = (dx, dy, cos dth, sin dth) for ``src_ref`` u and ``dst_ref`` v.

    (dx, dy) is u's reference point in v's frame; dth = th_u - th_v. Shapes broadcast;
    returns ``[..., 4]``.
    """
    xp = _xp(src_ref, dst_ref)
    dxy = to_local(src_ref[..., :2], dst_ref)
    dth = src_ref[..., 2] - dst_ref[..., 2]
    return xp.concatenate([dxy, xp.stack([xp.cos(dth), xp.sin(dth)], axis=-1)], axis=-1)


def transform_poses(poses, rotation: float, translation):
    """Applies one rigid transform (rotate by ``rotation``, then translate) to poses [..., 3]."""
    xp = _xp(poses)
    xy = rotate(poses[..., :2], xp.asarray(rotation)) + xp.asarray(translation)
    return xp.concatenate([xy, (poses[..., 2] + rotation)[..., None]], axis=-1)
