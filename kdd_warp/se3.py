"""SE(3) and SO(3) on 4×4 / 3×3 float64 numpy arrays: the exponential and logarithm maps and the rotation angle.

Twists are ordered ``ξ = (ρ translation, φ rotation)``; ``exp(ξ)`` is the transform whose log is ``ξ``.
"""

from __future__ import annotations

import numpy as np


def hat(v: np.ndarray) -> np.ndarray:
    """The skew matrix ``[v]×``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation ``exp([φ]×)``."""
    theta = float(np.linalg.norm(phi))
    S = hat(phi)
    if theta < 1e-8:
        return np.eye(3) + S + 0.5 * S @ S
    return np.eye(3) + np.sin(theta) / theta * S + (1.0 - np.cos(theta)) / theta**2 * S @ S


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """The 4×4 transform ``exp(ξ)`` of a twist ``ξ = (ρ, φ)``."""
    rho, phi = np.asarray(xi[:3], dtype=np.float64), np.asarray(xi[3:], dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    S = hat(phi)
    if theta < 1e-8:
        V = np.eye(3) + 0.5 * S + S @ S / 6.0
    else:
        V = np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * S + (theta - np.sin(theta)) / theta**3 * S @ S
    T = np.eye(4)
    T[:3, :3] = so3_exp(phi)
    T[:3, 3] = V @ rho
    return T


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """The angles (radians, in [0, π]) of rotation matrices ``[..., 3, 3]``: ``acos(clip((tr R − 1) / 2))``."""
    return np.arccos(np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0))


def rotation_angle(R: np.ndarray) -> float:
    """The angle (radians, in [0, π]) of one rotation matrix: :func:`rotation_angles`' arithmetic on scalars (the
    trace summed in the same order, the clip as ``min``/``max``), without its array calls' overhead."""
    c = 0.5 * ((R[0, 0] + R[1, 1] + R[2, 2]) - 1.0)
    return float(np.arccos(min(max(c, -1.0), 1.0)))


def se3_log(T: np.ndarray) -> np.ndarray:
    """The twist ``(ρ, φ)`` with ``exp(ξ) = T`` (rotation angle below π)."""
    R = T[:3, :3]
    theta = rotation_angle(R)
    W = (R - R.T) / 2.0
    if theta < 1e-8:
        phi = np.array([W[2, 1], W[0, 2], W[1, 0]])
        S = hat(phi)
        V_inv = np.eye(3) - 0.5 * S + S @ S / 12.0
    else:
        phi = theta / np.sin(theta) * np.array([W[2, 1], W[0, 2], W[1, 0]])
        S = hat(phi)
        c = (1.0 - theta * np.sin(theta) / (2.0 * (1.0 - np.cos(theta)))) / theta**2
        V_inv = np.eye(3) - 0.5 * S + c * S @ S
    return np.concatenate([V_inv @ T[:3, 3], phi])
