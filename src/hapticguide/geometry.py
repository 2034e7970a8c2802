"""Planar (SE(2)) pose helpers shared by the simulator, ingest, features and baselines.

Poses are ``(..., 3)`` arrays of ``(x, y, yaw)`` in metres and radians; every function is
vectorised over leading axes so callers never loop over samples in Python.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Map angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def yaw_to_quaternion(yaw: np.ndarray) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` of a rotation by ``yaw`` about +z."""
    yaw = np.asarray(yaw, dtype=float)
    out = np.zeros((*yaw.shape, 4))
    out[..., 2] = np.sin(yaw / 2)
    out[..., 3] = np.cos(yaw / 2)
    return out


def quaternion_to_yaw(q: np.ndarray) -> np.ndarray:
    """Heading of the body x axis projected on the floor, from the full rotation.

    Uses the rotated x axis rather than assuming a pure z rotation, so a tilted marker
    frame (roll/pitch from a real motion-capture rig) still yields the walking heading.
    """
    q = np.asarray(q, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def relative_pose(ref: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``pose`` expressed in the frame of ``ref`` (both world-frame ``(x, y, yaw)``)."""
    ref = np.asarray(ref, dtype=float)
    pose = np.asarray(pose, dtype=float)
    dx = pose[..., 0] - ref[..., 0]
    dy = pose[..., 1] - ref[..., 1]
    c, s = np.cos(ref[..., 2]), np.sin(ref[..., 2])
    return np.stack(
        [c * dx + s * dy, -s * dx + c * dy, wrap_angle(pose[..., 2] - ref[..., 2])], axis=-1
    )


def compose(ref: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World pose of ``local`` given in the frame of ``ref``; inverse of :func:`relative_pose`."""
    ref = np.asarray(ref, dtype=float)
    local = np.asarray(local, dtype=float)
    c, s = np.cos(ref[..., 2]), np.sin(ref[..., 2])
    return np.stack(
        [
            ref[..., 0] + c * local[..., 0] - s * local[..., 1],
            ref[..., 1] + s * local[..., 0] + c * local[..., 1],
            wrap_angle(ref[..., 2] + local[..., 2]),
        ],
        axis=-1,
    )


def rotate_covariance(cov: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``R cov Rᵀ`` ``(..., 2, 2)``: a position covariance given in a frame rotated by
    ``yaw`` (the robot's, as :func:`compose` reads a local pose) expressed in the world;
    ``yaw`` rotates the other way for the inverse."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return rot @ np.asarray(cov, dtype=float) @ np.swapaxes(rot, -1, -2)
