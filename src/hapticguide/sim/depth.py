"""Simulated backward-facing depth camera on the robotic guide.

The robot carries a wide-angle structured-light depth camera (640x480, 16UC1 millimetres) on a
mast, looking back and down at the blindfolded person who follows it while holding the
haptic handle. The paper's Xtion 2 framed the torso; this camera frames the whole body, feet
included, because where the next foot lands is what depth can tell that motion capture of
the torso cannot (the feet are visible at the pipeline's 64x48 VAE input, measured by
``bench/bench_depth_visibility.py``).
This module renders what that camera reports: the person (torso, head, pelvis, legs and arms
as ellipsoids) in front of the floor, the four walls and the ceiling of a square room, with
the sensor's characteristic artefacts (depth-dependent noise, out-of-range, grazing-angle,
projector-shadow and speckle dropouts, all reported as 0).

Speed matters because the recorder renders every frame of every synthetic session, so
everything is vectorised numpy in float32:

* the per-pixel ray directions are fixed per camera, so they are computed once; a ray is
  written as ``R @ (xn[u], yn[v], 1)`` with ``R`` the camera-to-world rotation, so its ray
  parameter *is* the z-depth and every linear function of the ray is a sum of a per-column
  and a per-row term (cheap broadcasting instead of full (H, W, 3) arrays);
* the room is an axis-aligned box containing the camera, so the floor, walls and ceiling
  reduce to a ray-box *exit* distance (three reciprocals, no branching);
* each ellipsoid is intersected only inside the pixel bounding box of its projection, and its
  ray quadratic reduces to per-ellipsoid coefficients (the constant term does not depend on
  the pixel at all).

Frames: world is x, y on the floor, z up.  The robot frame is x forward, y left, z up.  The
camera frame is OpenCV's (x right in the image, y down, z along the optical axis).  Because
the camera looks backward, the image's right-hand side (larger column u) is the *robot's
left*: a person who steps to the robot's left moves to the right in the image.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "BodyShape",
    "BodyState",
    "CameraModel",
    "CameraOutsideRoomError",
    "DepthCamera",
    "Ellipsoid",
    "body_ellipsoids",
    "depth_noise_sigma",
]

# Anthropometric constants that BodyShape does not carry (metres).  They only shape the
# secondary parts of the silhouette, so per-participant values are not worth the parameters.
_UPPER_ARM_M = 0.29  # shoulder -> elbow; sets how far the elbow sags below the straight line
_MAX_ELBOW_SAG_M = 0.12
_MIN_ELBOW_SAG_M = 0.02
_FREE_ARM_LENGTH_M = 0.58  # the non-holding arm hangs straight down along the torso
_LEG_RADIUS_M = 0.065  # thigh; the shank is thinner
_SHANK_RADIUS_M = 0.05
_LEG_SEGMENT_M = 0.43  # thigh and shank length, times the body scale (torso height 0.60)
_ANKLE_HEIGHT_M = 0.08
_FOOT_HALF_LENGTH_M = 0.12
_FOOT_HALF_WIDTH_M = 0.045
_FOOT_HALF_HEIGHT_M = 0.035
_HIP_OVERLAP = 0.4  # fraction of hip_half_height the pelvis overlaps the torso bottom

# Structured-light noise model (metres): sigma(z) = a + b * (z - z0)^2.
_NOISE_A = 0.0012
_NOISE_B = 0.0019
_NOISE_Z0 = 0.4


class CameraOutsideRoomError(ValueError):
    """The camera is not inside the room: the renderer has no scene to show there (a ray
    from outside the box would exit no wall), so it refuses rather than return zeros."""


def depth_noise_sigma(z: np.ndarray | float) -> np.ndarray | float:
    """Standard deviation (m) of the depth noise at z-depth ``z`` (m).

    Structured-light error grows roughly with the square of the distance (disparity
    quantisation); exposed so that estimators downstream can weight measurements consistently
    with the simulation.
    """
    return _NOISE_A + _NOISE_B * (z - _NOISE_Z0) ** 2


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics and mounting of the backward-facing depth camera.

    The defaults are a wide-angle lens (104 x 88 degrees at VGA) on a mast 1.3 m high near
    the robot's centre, pitched down so that the follower is in view from the head to the
    feet (about 0.9 m behind the robot: torso at the image centre, feet in the lower third).
    """

    width: int = 640
    height: int = 480
    fx: float = 250.0
    fy: float = 250.0
    cx: float = 319.5
    cy: float = 239.5
    mount_x_m: float = 0.10  # camera x in the robot frame (on a mast)
    mount_z_m: float = 1.30  # height of the optical centre above the floor
    tilt_deg: float = -25.0  # pitch of the optical axis, up positive
    min_range_m: float = 0.35  # closer than this -> 0 (invalid)
    max_range_m: float = 4.5  # farther than this -> 0 (invalid)


@dataclass(frozen=True)
class BodyShape:
    """Per-participant body dimensions (metres) of the ellipsoid body model."""

    torso_half_width: float = 0.18
    torso_half_depth: float = 0.11
    torso_half_height: float = 0.30
    torso_center_height: float = 1.25
    head_radius: float = 0.095
    neck_gap: float = 0.06  # gap between torso top and head bottom
    arm_radius: float = 0.045
    hip_half_width: float = 0.17  # pelvis/upper-legs ellipsoid below the torso
    hip_half_height: float = 0.25


@dataclass(frozen=True)
class BodyState:
    """The follower's pose at one instant, world frame (z up), metres / radians."""

    x: float  # torso centre projected on the floor
    y: float
    yaw: float  # torso facing direction
    lean_m: float  # forward displacement of the torso top / head along yaw (forward lean)
    shoulder: tuple[float, float, float]  # 3-D shoulder of the holding arm
    hand: tuple[float, float, float]  # 3-D hand position (on the haptic handle)
    #: left and right foot on the floor (x, y, lift); None: standing under the hips
    feet: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None


class Ellipsoid(NamedTuple):
    """One body primitive: ``{p : |diag(1/radii) axes^T (p - center)| <= 1}``."""

    name: str
    center: np.ndarray  # (3,) world
    axes: np.ndarray  # (3, 3) orthonormal, columns are the principal axes in the world
    radii: np.ndarray  # (3,) semi-axis lengths along those columns


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _segment_ellipsoid(name: str, a: np.ndarray, b: np.ndarray, radius: float) -> Ellipsoid:
    """Capsule-like ellipsoid from ``a`` to ``b``; slightly overlong so that chained limb
    segments overlap at the joint instead of showing a pinched gap."""
    seg = b - a
    length = float(np.linalg.norm(seg))
    center = 0.5 * (a + b)
    if length < 1e-6:
        return Ellipsoid(name, center, np.eye(3), np.full(3, radius))
    e1 = seg / length
    helper = np.array([0.0, 0.0, 1.0]) if abs(e1[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e2 = _unit(np.cross(e1, helper))
    e3 = np.cross(e1, e2)
    radii = np.array([0.5 * length + 0.5 * radius, radius, radius])
    return Ellipsoid(name, center, np.column_stack([e1, e2, e3]), radii)


def _leg(side: str, hip: np.ndarray, ankle: np.ndarray, fwd: np.ndarray,
         segment: float) -> list[Ellipsoid]:
    """Thigh, shank and foot of one leg: the knee bends forward in the plane of the leg."""
    span = ankle - hip
    d = float(np.linalg.norm(span))
    bend = math.sqrt(max(segment**2 - (0.5 * d) ** 2, 0.0))
    axis = span / max(d, 1e-9)
    ahead = fwd - float(np.dot(fwd, axis)) * axis
    ahead = ahead / max(float(np.linalg.norm(ahead)), 1e-9)
    knee = 0.5 * (hip + ankle) + bend * ahead
    up = np.array([0.0, 0.0, 1.0])
    foot_center = ankle + 0.4 * _FOOT_HALF_LENGTH_M * fwd - 0.5 * _ANKLE_HEIGHT_M * up
    foot = Ellipsoid(f"foot_{side}", foot_center, np.column_stack([fwd, np.cross(up, fwd), up]),
                     np.array([_FOOT_HALF_LENGTH_M, _FOOT_HALF_WIDTH_M, _FOOT_HALF_HEIGHT_M]))
    return [_segment_ellipsoid(f"thigh_{side}", hip, knee, _LEG_RADIUS_M),
            _segment_ellipsoid(f"shank_{side}", knee, ankle, _SHANK_RADIUS_M), foot]


def body_ellipsoids(
    body: BodyState, shape: BodyShape, *, legs: bool = True, free_arm: bool = True
) -> list[Ellipsoid]:
    """Decompose the follower into world-frame ellipsoids.

    The torso pivots at its bottom (the hips stay over ``(x, y)``) so that its top, and the
    head above it, are displaced by exactly ``lean_m`` along the facing direction.  The
    holding arm is shoulder -> elbow -> hand with the elbow sagging below the straight line
    as a real arm of fixed length would; the free arm hangs on the opposite side.  Each leg
    is hip -> knee -> ankle with a foot, the knee bending forward as a leg of two fixed
    segments must to reach the foot where the gait put it (swing or stance), so the image
    shows the step.
    """
    cy, sy = math.cos(body.yaw), math.sin(body.yaw)
    fwd = np.array([cy, sy, 0.0])
    left = np.array([-sy, cy, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    h = shape.torso_half_height
    bottom = np.array([body.x, body.y, shape.torso_center_height - h])

    sin_lean = float(np.clip(body.lean_m / (2.0 * h), -0.9, 0.9))
    cos_lean = math.sqrt(1.0 - sin_lean * sin_lean)
    torso_up = sin_lean * fwd + cos_lean * up
    torso_fwd = cos_lean * fwd - sin_lean * up
    out = [
        Ellipsoid(
            "torso",
            bottom + h * torso_up,
            np.column_stack([torso_fwd, left, torso_up]),
            np.array([shape.torso_half_depth, shape.torso_half_width, h]),
        )
    ]
    top = bottom + 2.0 * h * torso_up
    out.append(
        Ellipsoid(
            "head",
            top + (shape.neck_gap + shape.head_radius) * up,
            np.eye(3),
            np.full(3, shape.head_radius),
        )
    )
    hip_center = bottom - (1.0 - _HIP_OVERLAP) * shape.hip_half_height * up
    out.append(
        Ellipsoid(
            "hips",
            hip_center,
            np.column_stack([fwd, left, up]),
            np.array([shape.torso_half_depth * 1.05, shape.hip_half_width, shape.hip_half_height]),
        )
    )
    if legs:
        feet = body.feet or tuple(
            (body.x + sign * 0.5 * shape.hip_half_width * left[0],
             body.y + sign * 0.5 * shape.hip_half_width * left[1], 0.0) for sign in (1.0, -1.0))
        segment = _LEG_SEGMENT_M * shape.torso_half_height / 0.30
        for side, sign, foot in zip(("left", "right"), (1.0, -1.0), feet, strict=True):
            hip = hip_center + sign * 0.5 * shape.hip_half_width * left
            ankle = np.array([foot[0], foot[1], foot[2] + _ANKLE_HEIGHT_M])
            out.extend(_leg(side, hip, ankle, fwd, segment))

    shoulder = np.asarray(body.shoulder, dtype=np.float64)
    hand = np.asarray(body.hand, dtype=np.float64)
    span = hand - shoulder
    length = float(np.linalg.norm(span))
    if length > 1e-6:
        e = span / length
        down = -up - float(np.dot(-up, e)) * e
        down_norm = float(np.linalg.norm(down))
        down = down / down_norm if down_norm > 1e-6 else _unit(np.cross(e, left + 1e-3 * fwd))
        sag = math.sqrt(max(_UPPER_ARM_M**2 - (0.5 * length) ** 2, 0.0))
        sag = min(max(sag, _MIN_ELBOW_SAG_M), _MAX_ELBOW_SAG_M)
        elbow = 0.5 * (shoulder + hand) + sag * down
        out.append(_segment_ellipsoid("upper_arm", shoulder, elbow, shape.arm_radius))
        out.append(_segment_ellipsoid("forearm", elbow, hand, shape.arm_radius))
    else:
        out.append(_segment_ellipsoid("forearm", shoulder, hand, shape.arm_radius))

    if free_arm:
        torso_xy = np.array([body.x, body.y, 0.0])
        lateral = float(np.dot(shoulder - torso_xy, left))
        side = -1.0 if lateral >= 0.0 else 1.0  # opposite the holding arm
        offset = max(abs(lateral), shape.torso_half_width + 0.8 * shape.arm_radius)
        free_shoulder = torso_xy + side * offset * left + 0.5 * body.lean_m * fwd
        free_shoulder[2] = shoulder[2]
        free_hand = free_shoulder - _FREE_ARM_LENGTH_M * up + 0.04 * fwd
        out.append(_segment_ellipsoid("free_arm", free_shoulder, free_hand, shape.arm_radius))
    return out


class DepthCamera:
    """Renders the backward-facing depth camera's frames for one camera model and room.

    The room spans ``[0, room_size_m]^2`` in x and y with walls ``wall_height_m`` high and a
    ceiling on top, so every ray inside the room hits something; the camera (robot) must be
    inside the room.  Construct once and call :meth:`render` per frame: the ray table and
    the work buffers are kept here (so one instance must not render from two threads at
    once; returned arrays are always fresh).

    Keyword options (defaults model the real sensor):

    * ``grazing_deg``: surfaces seen at a larger angle between ray and normal return nothing
      (the projected pattern is too stretched to decode).
    * ``speckle_fraction``: random isolated dropouts.
    * ``shadow_baseline_m``: projector-camera baseline; the projector sits on the camera's
      right, so background just *left* (in the image) of a nearer object is in the
      projector's shadow and invalid.  0 disables shadows.
    * ``legs`` / ``free_arm``: render the legs and the hanging non-holding arm.
    """

    _N_WORK = 6  # float32 image-sized scratch buffers

    def __init__(
        self,
        camera: CameraModel,
        room_size_m: float,
        *,
        wall_height_m: float = 2.5,
        grazing_deg: float = 78.0,
        speckle_fraction: float = 0.003,
        shadow_baseline_m: float = 0.075,
        legs: bool = True,
        free_arm: bool = True,
    ) -> None:
        if room_size_m <= 0 or wall_height_m <= 0:
            raise ValueError("room_size_m and wall_height_m must be positive")
        self.camera = camera
        self.room_size_m = float(room_size_m)
        self.wall_height_m = float(wall_height_m)
        self.cos_grazing = float(math.cos(math.radians(grazing_deg)))
        self.speckle_fraction = float(speckle_fraction)
        self.shadow_baseline_m = float(shadow_baseline_m)
        self.legs = legs
        self.free_arm = free_arm
        self._lo = np.zeros(3)
        self._hi = np.array([self.room_size_m, self.room_size_m, self.wall_height_m])

        w, h = camera.width, camera.height
        self._shape = (h, w)
        self._xn = ((np.arange(w, dtype=np.float64) - camera.cx) / camera.fx).astype(np.float32)
        self._yn = ((np.arange(h, dtype=np.float64) - camera.cy) / camera.fy).astype(np.float32)
        # 1 / |(xn, yn, 1)|: turns dot products with the unnormalised rays into cosines.
        self._inv_norm = (
            1.0 / np.sqrt(1.0 + self._xn[None, :] ** 2 + self._yn[:, None] ** 2)
        ).astype(np.float32)
        self._cols = np.arange(w, dtype=np.float32)[None, :]
        # Reused buffers: allocating fresh 1.2 MB temporaries costs page faults that took
        # more time than the arithmetic itself.
        self._depth = np.empty(self._shape, dtype=np.float32)
        self._cos = np.empty(self._shape, dtype=np.float32)
        self._work = [np.empty(h * w, dtype=np.float32) for _ in range(self._N_WORK)]
        self._mask = [np.empty(h * w, dtype=bool) for _ in range(2)]
        self._valid = np.empty(self._shape, dtype=bool)

    def _ws(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        """Contiguous ``shape`` view of float32 scratch buffer ``i``."""
        return self._work[i][: shape[0] * shape[1]].reshape(shape)

    def _wm(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        """Contiguous ``shape`` view of boolean scratch buffer ``i``."""
        return self._mask[i][: shape[0] * shape[1]].reshape(shape)

    # ------------------------------------------------------------------ geometry helpers
    def camera_pose(self, robot_pose: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) of the optical centre and camera-to-world rotation (3, 3).

        Columns of the rotation are the camera's x (image right = robot left), y (image
        down) and z (optical axis: robot backward, pitched up by ``tilt_deg``, down if negative).
        """
        rx, ry, ryaw = robot_pose
        c, s = math.cos(ryaw), math.sin(ryaw)
        cam = self.camera
        pos = np.array([rx + c * cam.mount_x_m, ry + s * cam.mount_x_m, cam.mount_z_m])
        tilt = math.radians(cam.tilt_deg)
        back = np.array([-c, -s, 0.0])
        optical = math.cos(tilt) * back + np.array([0.0, 0.0, math.sin(tilt)])
        right = np.array([-s, c, 0.0])  # back x up
        down = np.cross(optical, right)
        return pos, np.column_stack([right, down, optical])

    def project(
        self, robot_pose: tuple[float, float, float], points_world: np.ndarray
    ) -> np.ndarray:
        """Project world points (N, 3) to (N, 3) of ``(u, v, z_depth)``; z <= 0 is behind.

        Lets callers label frames (e.g. where the person's head is in the image) with
        exactly the geometry the renderer uses.
        """
        pos, rot = self.camera_pose(robot_pose)
        p = (np.atleast_2d(np.asarray(points_world, dtype=np.float64)) - pos) @ rot
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.camera.fx * p[:, 0] / z + self.camera.cx
            v = self.camera.fy * p[:, 1] / z + self.camera.cy
        return np.column_stack([u, v, z])

    def _trace_room(self, pos: np.ndarray, rot: np.ndarray) -> None:
        """Z-depth and |cos incidence| of the room box (floor, walls, ceiling) per pixel,
        into ``self._depth`` / ``self._cos``.

        With the camera inside the box the exit distance along each axis is the larger of the
        two slab distances, and the box exit is the smallest over the axes.
        """
        f32 = np.float32
        shape = self._shape
        depth, abs_dir = self._depth, self._cos
        xn = self._xn[None, :]
        yn = self._yn[:, None]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for k in range(3):
                row = yn * f32(rot[k, 1]) + f32(rot[k, 2])
                if abs(rot[k, 0]) > 1e-12:
                    d_k = self._ws(0, shape)
                    np.add(row, xn * f32(rot[k, 0]), out=d_k)
                    inv = np.reciprocal(d_k, out=self._ws(1, shape))
                    t_k = self._ws(2, shape)
                    tmp = self._ws(3, shape)
                else:  # the vertical component: no roll, so it only varies per row
                    d_k = row
                    inv = np.reciprocal(d_k)
                    t_k = np.empty_like(d_k)
                    tmp = np.empty_like(d_k)
                # Clamped slab offsets keep a camera exactly on a wall from producing 0 * inf.
                near = f32(min(self._lo[k] - pos[k], -1e-6))
                far = f32(max(self._hi[k] - pos[k], 1e-6))
                np.multiply(inv, near, out=t_k)
                np.multiply(inv, far, out=tmp)
                np.maximum(t_k, tmp, out=t_k)
                a_k = np.abs(d_k, out=d_k)
                if k == 0:
                    depth[...] = t_k
                    abs_dir[...] = a_k
                else:
                    closer = np.less(t_k, depth, out=self._wm(0, shape))
                    np.copyto(abs_dir, a_k, where=closer)
                    np.minimum(depth, t_k, out=depth)
        abs_dir *= self._inv_norm

    def _trace_ellipsoid(self, pos: np.ndarray, rot: np.ndarray, ell: Ellipsoid) -> None:
        """Z-buffer one ellipsoid into ``self._depth`` / ``self._cos``, within its crop.

        In the ellipsoid's unit-sphere space the ray is ``o + t * M r`` with
        ``r = (xn, yn, 1)``, so ``|.|^2 = 1`` is ``A t^2 + 2 B t + C = 0`` with A a quadratic
        form in r, B linear and C constant over the pixels.  For the gradient normal ``n`` at
        the near root, ``n . ray = -sqrt(B^2 - A C)`` and ``|n|^2`` is again a quadratic in t
        with separable coefficients, which makes the incidence angle nearly free.
        """
        f32 = np.float32
        inv_r = 1.0 / ell.radii
        scaled_t = inv_r[:, None] * ell.axes.T
        m = scaled_t @ rot
        o = scaled_t @ (pos - ell.center)
        c0 = float(o @ o - 1.0)
        if c0 <= 0.0:  # camera inside the body: nothing sensible to render
            return
        bbox = self._crop(pos, rot, ell)
        if bbox is None:
            return
        v0, v1, u0, u1 = bbox
        shape = (v1 - v0, u1 - u0)
        x = self._xn[u0:u1]
        y = self._yn[v0:v1]
        a = _quad_form(m.T @ m, x, y, self._ws(0, shape))
        bb = _lin_form(m.T @ o, x, y, self._ws(1, shape))
        disc = np.multiply(bb, bb, out=self._ws(2, shape))
        tmp = np.multiply(a, f32(c0), out=self._ws(3, shape))
        disc -= tmp
        hit = np.greater(disc, f32(0.0), out=self._wm(0, shape))
        if not hit.any():
            return
        np.maximum(disc, f32(0.0), out=disc)
        sq = np.sqrt(disc, out=disc)
        t = np.negative(bb, out=bb)
        t -= sq
        t /= a
        sub = self._depth[v0:v1, u0:u1]
        closer = hit
        closer &= np.greater(t, f32(0.0), out=self._wm(1, shape))
        closer &= np.less(t, sub, out=self._wm(1, shape))
        if not closer.any():
            return
        # |n|^2 = |W p|^2 with p = o + t M r, W = diag(1/radii).
        mw = inv_r[:, None] * m
        ow = inv_r * o
        n2 = _quad_form(mw.T @ mw, x, y, self._ws(4, shape))
        n2 *= t
        n2 += _lin_form(2.0 * (mw.T @ ow), x, y, tmp)
        n2 *= t
        n2 += f32(ow @ ow)
        np.maximum(n2, f32(1e-12), out=n2)
        np.sqrt(n2, out=n2)
        cos = np.multiply(sq, self._inv_norm[v0:v1, u0:u1], out=sq)
        cos /= n2
        np.copyto(sub, t, where=closer)
        np.copyto(self._cos[v0:v1, u0:u1], cos, where=closer)

    def _crop(
        self, pos: np.ndarray, rot: np.ndarray, ell: Ellipsoid
    ) -> tuple[int, int, int, int] | None:
        """Pixel bounding box (v0, v1, u0, u1) of the ellipsoid's projection, or None.

        Exact: the outline of an ellipsoid is a conic whose dual is ``P Q* P^T`` (Q* the
        dual quadric); its vertical/horizontal tangent lines give the box.  Falls back to the
        whole image when part of the ellipsoid is behind the camera (outline not an ellipse).
        """
        cam = self.camera
        corners = ell.center + (_CUBE_SIGNS * ell.radii) @ ell.axes.T
        z = (corners - pos) @ rot[:, 2]
        if np.all(z <= 1e-3):
            return None
        if np.any(z <= 1e-3):
            return 0, cam.height, 0, cam.width
        # Dual quadric of the ellipsoid, in camera coordinates.
        t = np.eye(4)
        t[:3, :3] = rot.T @ (ell.axes * ell.radii)
        t[:3, 3] = rot.T @ (ell.center - pos)
        dual = t @ np.diag([1.0, 1.0, 1.0, -1.0]) @ t.T
        k = np.array([[cam.fx, 0.0, cam.cx, 0.0], [0.0, cam.fy, cam.cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
        c = k @ dual @ k.T
        # Tangent line u = s (l = (1, 0, -s)): c00 - 2 s c02 + s^2 c22 = 0; same for v.
        bounds = []
        for i, size in ((0, cam.width), (1, cam.height)):
            half = c[i, 2] ** 2 - c[2, 2] * c[i, i]
            if half < 0.0:
                return 0, cam.height, 0, cam.width
            r = math.sqrt(half)
            s0, s1 = sorted(((c[i, 2] - r) / c[2, 2], (c[i, 2] + r) / c[2, 2]))
            lo = max(math.floor(s0), 0)
            hi = min(math.ceil(s1) + 1, size)
            if lo >= hi:
                return None
            bounds.append((lo, hi))
        (u0, u1), (v0, v1) = bounds
        return v0, v1, u0, u1

    def _trace(
        self,
        robot_pose: tuple[float, float, float],
        body: BodyState | None,
        shape: BodyShape,
        parts: Callable[[str], bool] | None = None,
    ) -> None:
        """Unclipped z-depth (m) and |cos| of the incidence angle into the buffers.

        Raises :class:`CameraOutsideRoomError` for a camera outside the room."""
        pos, rot = self.camera_pose(robot_pose)
        if not ((pos > self._lo) & (pos < self._hi)).all():
            raise CameraOutsideRoomError(
                f"the depth camera at ({pos[0]:.3f}, {pos[1]:.3f}, {pos[2]:.3f}) m is outside "
                f"the {self.room_size_m:g} m room")
        self._trace_room(pos, rot)
        if body is not None:
            for ell in body_ellipsoids(body, shape, legs=self.legs, free_arm=self.free_arm):
                if parts is None or parts(ell.name):
                    self._trace_ellipsoid(pos, rot, ell)

    def _lit(self, depth: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Pixels the projector illuminates, i.e. not in its shadow (occluded from it).

        With the projector ``b`` to the camera's right and rectified rows, pixel u lands on
        projector column ``u - fx b / z``; it is shadowed when some pixel to its right lands
        at a smaller projector column (a nearer surface blocks the pattern).  A reversed
        running minimum along each row finds that without loops.
        """
        u_p = np.divide(
            np.float32(self.camera.fx * self.shadow_baseline_m), depth, out=self._ws(0, depth.shape)
        )
        np.subtract(self._cols, u_p, out=u_p)
        rev_min = np.minimum.accumulate(u_p[:, ::-1], axis=1, out=self._ws(1, depth.shape))
        u_p -= np.float32(0.5)
        # min over columns > u is rev_min[:, W - 2 - u]
        np.greater_equal(rev_min[:, -2::-1], u_p[:, :-1], out=out[:, :-1])
        out[:, -1] = True
        return out

    # ---------------------------------------------------------------------- public API
    def render_clean(
        self,
        robot_pose: tuple[float, float, float],
        body: BodyState | None,
        shape: BodyShape,
        parts: Callable[[str], bool] | None = None,
    ) -> np.ndarray:
        """Noise-free z-depth (float32 metres along the optical axis), ``inf`` out of range.

        Ground truth for tests and labels; ``body=None`` renders the empty room, ``parts``
        only the body ellipsoids whose name it accepts (e.g. the feet, to label them).
        """
        self._trace(robot_pose, body, shape, parts)
        cam = self.camera
        depth = self._depth.copy()
        depth[(depth < cam.min_range_m) | (depth > cam.max_range_m)] = np.inf
        return depth

    def render(
        self,
        robot_pose: tuple[float, float, float],
        body: BodyState | None,
        shape: BodyShape,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """One sensor frame: (height, width) uint16 millimetres, 0 = invalid.

        Clean z-depth + Gaussian noise ``depth_noise_sigma(z)``, then invalidation (out of
        range before or after noise, grazing incidence, projector shadow, random speckle),
        rounded to mm: every valid pixel is finite in :meth:`render_clean`.  Deterministic
        given the state of ``rng``.
        """
        cam = self.camera
        f32 = np.float32
        self._trace(robot_pose, body, shape)
        depth = self._depth
        mask = self._wm(0, self._shape)
        valid = np.greater_equal(self._cos, f32(self.cos_grazing), out=self._valid)
        # Range gate on the true depth (consistent with render_clean) and, below, on the
        # noisy value (so reported values always lie inside the range).
        valid &= np.greater_equal(depth, f32(cam.min_range_m), out=mask)
        valid &= np.less_equal(depth, f32(cam.max_range_m), out=mask)
        if self.shadow_baseline_m > 0.0:
            valid &= self._lit(depth, self._wm(0, self._shape))

        z = rng.standard_normal(dtype=np.float32, out=self._ws(2, self._shape))
        sigma = np.subtract(depth, f32(_NOISE_Z0), out=self._ws(3, self._shape))
        sigma *= sigma
        sigma *= f32(_NOISE_B)
        sigma += f32(_NOISE_A)
        z *= sigma
        z += depth
        valid &= np.greater_equal(z, f32(cam.min_range_m), out=mask)
        valid &= np.less_equal(z, f32(cam.max_range_m), out=mask)

        if self.speckle_fraction > 0.0:
            n_pix = z.size
            n_speckle = int(rng.binomial(n_pix, self.speckle_fraction))
            valid.reshape(-1)[rng.integers(0, n_pix, size=n_speckle)] = False

        # Arithmetic masking (boolean indexing with a speckled mask is several times slower);
        # the clamp keeps any inf out of the product.  +0.5 then truncation = rounding.
        np.clip(z, f32(0.0), f32(cam.max_range_m + 1.0), out=z)
        z *= f32(1000.0)
        z += f32(0.5)
        z *= valid
        return z.astype(np.uint16)


_CUBE_SIGNS = np.array(
    [[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (-1.0, 1.0)]
)


def _quad_form(g: np.ndarray, x: np.ndarray, y: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``r^T g r`` for r = (x[u], y[v], 1) over a crop grid, into float32 ``out``."""
    f32 = np.float32
    col = (f32(g[0, 0]) * x + f32(2.0 * g[0, 2])) * x + f32(g[2, 2])
    row = (f32(g[1, 1]) * y + f32(2.0 * g[1, 2])) * y
    np.multiply.outer(f32(2.0 * g[0, 1]) * y, x, out=out)
    out += col[None, :]
    out += row[:, None]
    return out


def _lin_form(c: np.ndarray, x: np.ndarray, y: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``c . r`` for r = (x[u], y[v], 1) over a crop grid, into float32 ``out``."""
    f32 = np.float32
    return np.add((f32(c[1]) * y + f32(c[2]))[:, None], (f32(c[0]) * x)[None, :], out=out)
