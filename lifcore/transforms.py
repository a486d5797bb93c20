"""Rigid transforms as 4x4 homogeneous matrices, named ``dst_from_src``.

``p_dst = apply(dst_from_src, p_src)`` and ``a_from_c = a_from_b @ b_from_c``: a chain
reads right to left, and the inner frame names cancel.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


def make_transform(R: ArrayLike, t: ArrayLike) -> F64:
    """4x4 transform from a 3x3 rotation and a translation (the child origin in the parent)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T: ArrayLike) -> F64:
    """Inverse of a rigid transform (exact for orthonormal rotations)."""
    m = np.asarray(T, dtype=np.float64)
    R, t = m[:3, :3], m[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def apply_transform(T: ArrayLike, xyz: ArrayLike) -> F64:
    """Apply a 4x4 transform to points (..., 3)."""
    m = np.asarray(T, dtype=np.float64)
    p = np.asarray(xyz, dtype=np.float64)
    return p @ m[:3, :3].T + m[:3, 3]
