"""Tests of the simulated backward-facing depth camera (hapticguide.sim.depth)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hapticguide.sim.depth import (
    BodyShape,
    BodyState,
    CameraModel,
    DepthCamera,
    body_ellipsoids,
    depth_noise_sigma,
)

CAM = CameraModel()
SHAPE = BodyShape()
ROOM = 8.0
ROBOT = (3.5, 4.0, 0.0)  # facing +x, so the camera looks towards -x (wall x=0 in range)
CAM_X = ROBOT[0] + CAM.mount_x_m  # optical centre x (y = ROBOT[1], z = mount_z_m)


def follower(dist_behind_camera: float, lateral: float = 0.0, lean: float = 0.0) -> BodyState:
    """A person facing +x (same way as the robot), torso centre ``dist`` behind the camera,
    ``lateral`` to the robot's left (+y), holding the handle with the right hand."""
    x = CAM_X - dist_behind_camera
    y = ROBOT[1] + lateral
    shoulder = (x + 0.02, y - 0.19, 1.45)
    hand = (x + 0.40, y - 0.15, 0.95)
    return BodyState(x=x, y=y, yaw=0.0, lean_m=lean, shoulder=shoulder, hand=hand)


@pytest.fixture(scope="module")
def camera() -> DepthCamera:
    return DepthCamera(CAM, ROOM)


def expected_pixel(dist: float, height: float, cam: CameraModel = CAM) -> tuple[float, float]:
    """Pixel of a point straight behind the camera at horizontal ``dist`` and ``height``,
    worked out by hand from the tilted pinhole model."""
    tilt = math.radians(cam.tilt_deg)
    dz = height - cam.mount_z_m
    z_c = dist * math.cos(tilt) + dz * math.sin(tilt)
    y_c = dist * math.sin(tilt) - dz * math.cos(tilt)  # image-down component
    return cam.cx, cam.cy + cam.fy * y_c / z_c


def test_output_shape_and_dtype(camera: DepthCamera) -> None:
    body = follower(1.0)
    img = camera.render(ROBOT, body, SHAPE, np.random.default_rng(0))
    assert img.shape == (CAM.height, CAM.width)
    assert img.dtype == np.uint16
    clean = camera.render_clean(ROBOT, body, SHAPE)
    assert clean.shape == (CAM.height, CAM.width)
    assert clean.dtype == np.float32
    finite = clean[np.isfinite(clean)]
    assert finite.size > 0
    assert finite.min() >= CAM.min_range_m and finite.max() <= CAM.max_range_m
    valid = img[img > 0]
    assert valid.min() >= 1000 * CAM.min_range_m and valid.max() <= 1000 * CAM.max_range_m


def test_torso_centre_depth(camera: DepthCamera) -> None:
    dist = 1.0
    u, v = expected_pixel(dist, SHAPE.torso_center_height)
    proj = camera.project(ROBOT, np.array([[CAM_X - dist, ROBOT[1], SHAPE.torso_center_height]]))
    assert proj[0, 0] == pytest.approx(u, abs=1e-6)
    assert proj[0, 1] == pytest.approx(v, abs=1e-6)

    # The ray through the torso centre enters the ellipsoid where its unit-space distance
    # from the centre is 1: a fraction 1 - 1/|scaled offset| of the way to the centre.
    dz = SHAPE.torso_center_height - CAM.mount_z_m
    scaled = math.hypot(dist / SHAPE.torso_half_depth, dz / SHAPE.torso_half_height)
    tilt = math.radians(CAM.tilt_deg)
    centre_zdepth = dist * math.cos(tilt) + dz * math.sin(tilt)
    expected = (1.0 - 1.0 / scaled) * centre_zdepth

    body = follower(dist)
    ui, vi = round(u), round(v)
    clean = camera.render_clean(ROBOT, body, SHAPE)
    assert clean[vi, ui] == pytest.approx(expected, abs=0.005)
    img = camera.render(ROBOT, body, SHAPE, np.random.default_rng(1))
    patch = img[vi - 3 : vi + 4, ui - 3 : ui + 4]
    assert np.count_nonzero(patch) >= patch.size - 2  # only random speckle may hit it
    assert np.median(patch[patch > 0]) / 1000.0 == pytest.approx(expected, abs=0.02)


def test_invalid_fraction_is_sane(camera: DepthCamera) -> None:
    body = follower(1.2)
    img = camera.render(ROBOT, body, SHAPE, np.random.default_rng(2))
    clean = camera.render_clean(ROBOT, body, SHAPE)
    in_range = np.isfinite(clean)
    frac = np.mean(img[in_range] == 0)
    assert 0.003 < frac < 0.25
    # Out-of-range geometry is always reported invalid.
    assert np.all(img[~in_range] == 0)


def test_deterministic_given_seed(camera: DepthCamera) -> None:
    body = follower(1.5, lateral=0.2, lean=0.05)
    a = camera.render(ROBOT, body, SHAPE, np.random.default_rng(42))
    b = camera.render(ROBOT, body, SHAPE, np.random.default_rng(42))
    c = camera.render(ROBOT, body, SHAPE, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert np.count_nonzero(a != c) > 0.1 * a.size


def person_mask(camera: DepthCamera, body: BodyState) -> np.ndarray:
    """Pixels of the person: nearer than the empty room (the floor is in view too)."""
    room = camera.render_clean(ROBOT, None, SHAPE)
    return camera.render_clean(ROBOT, body, SHAPE) < room - 0.01


def _body_centroid_u(camera: DepthCamera, body: BodyState) -> float:
    _, cols = np.nonzero(person_mask(camera, body))
    assert cols.size > 1000
    return float(cols.mean())


def test_person_to_robot_left_appears_on_image_right(camera: DepthCamera) -> None:
    # The camera looks backward, so the robot's left (+y here) is the image's right (+u).
    u_left = _body_centroid_u(camera, follower(1.3, lateral=+0.4))
    u_centre = _body_centroid_u(camera, follower(1.3, lateral=0.0))
    u_right = _body_centroid_u(camera, follower(1.3, lateral=-0.4))
    assert u_left > u_centre + 50 > u_right + 100
    assert u_left > CAM.cx > u_right


def _wall_residual_std(dist: float) -> tuple[float, float]:
    """Noise std of a patch of the x=0 wall seen from ``dist``, and its mean clean depth."""
    camera = DepthCamera(CAM, ROOM, speckle_fraction=0.0)
    robot = (dist - CAM.mount_x_m, 4.0, 0.0)
    clean = camera.render_clean(robot, None, SHAPE)
    img = camera.render(robot, None, SHAPE, np.random.default_rng(7))
    sl = (slice(200, 280), slice(280, 360))
    z, c = img[sl].astype(np.float64) / 1000.0, clean[sl].astype(np.float64)
    ok = z > 0
    assert ok.mean() > 0.99
    return float(np.std(z[ok] - c[ok])), float(c.mean())


def test_noise_grows_with_distance() -> None:
    std_near, z_near = _wall_residual_std(1.5)
    std_far, z_far = _wall_residual_std(3.5)
    assert std_near < std_far
    assert std_near == pytest.approx(depth_noise_sigma(z_near), rel=0.2)
    assert std_far == pytest.approx(depth_noise_sigma(z_far), rel=0.2)


def test_wall_zdepth_is_along_optical_axis() -> None:
    camera = DepthCamera(CAM, ROOM)
    robot = (1.5 - CAM.mount_x_m, 4.0, 0.0)
    clean = camera.render_clean(robot, None, SHAPE)
    # The optical axis meets the wall 1.5 m away after 1.5 / cos(tilt): that is its z-depth.
    expected = 1.5 / math.cos(math.radians(CAM.tilt_deg))
    assert clean[239:241, 319:321].mean() == pytest.approx(expected, abs=0.002)


def test_silhouette_edges_are_grazing_invalid() -> None:
    # a narrow lens (the paper's Xtion) resolves the outline finely enough to test the rule
    cam = dataclasses.replace(CAM, fx=570.3, fy=570.3, mount_z_m=1.05, tilt_deg=15.0)
    camera = DepthCamera(cam, ROOM, speckle_fraction=0.0, shadow_baseline_m=0.0, free_arm=False)
    body = follower(1.0)
    mask = person_mask(camera, body)
    img = camera.render(ROBOT, body, SHAPE, np.random.default_rng(3))
    _, v = expected_pixel(1.0, SHAPE.torso_center_height, cam)
    rows = range(round(v) - 15, round(v) + 16)
    # The torso's outline on the image right (the person's left) is seen edge-on.
    edge = [img[r, np.nonzero(mask[r])[0][-1]] for r in rows]
    assert np.mean(np.array(edge) == 0) > 0.9
    assert img[round(v), round(CAM.cx)] > 0  # the frontal surface is fine


def test_projector_shadow_left_of_person() -> None:
    body = follower(1.2)
    _, v = expected_pixel(1.2, SHAPE.torso_center_height)
    cols = np.nonzero(person_mask(DepthCamera(CAM, ROOM), body)[round(v)])[0]
    left_edge = int(cols[0])
    with_shadow = DepthCamera(CAM, ROOM, speckle_fraction=0.0)
    without = DepthCamera(CAM, ROOM, speckle_fraction=0.0, shadow_baseline_m=0.0)
    rng = np.random.default_rng(4)
    a = with_shadow.render(ROBOT, body, SHAPE, rng)[round(v)]
    b = without.render(ROBOT, body, SHAPE, rng)[round(v)]
    band = slice(left_edge - 8, left_edge - 1)  # background just left of the body
    assert np.all(a[band] == 0) and np.all(b[band] > 0)


def test_lean_brings_head_closer(camera: DepthCamera) -> None:
    dist, lean = 1.5, 0.15
    head_z = SHAPE.torso_center_height + SHAPE.torso_half_height + SHAPE.neck_gap
    head_z += SHAPE.head_radius
    upright = camera.render_clean(ROBOT, follower(dist), SHAPE)
    leaning = camera.render_clean(ROBOT, follower(dist, lean=lean), SHAPE)
    _, v = expected_pixel(dist - lean, head_z)
    row = round(v)
    patch = (slice(row - 2, row + 3), slice(318, 322))
    drop = float(upright[patch].mean() - leaning[patch].mean())
    assert 0.1 < drop < 0.2


def test_rotation_invariance() -> None:
    """Rotating robot and person together about the robot centre changes nothing visible
    (the walls are out of range from the middle of this room, even at the wide lens's
    edges, and the floor and ceiling are flat)."""
    room = DepthCamera(CAM, 20.0)
    rc = (10.0, 10.0)

    def scene(yaw: float) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)

        def rot(p: tuple[float, ...]) -> tuple[float, float, float]:
            dx, dy = p[0] - rc[0], p[1] - rc[1]
            return (rc[0] + c * dx - s * dy, rc[1] + s * dx + c * dy, p[2])

        x0, y0 = rc[0] + CAM.mount_x_m - 1.2, rc[1]
        cx, cy, _ = rot((x0, y0, 0.0))
        body = BodyState(
            cx, cy, yaw, 0.05, rot((x0 + 0.02, y0 - 0.19, 1.45)), rot((x0 + 0.4, y0 - 0.15, 0.95))
        )
        return room.render_clean((rc[0], rc[1], yaw), body, SHAPE)

    a, b = scene(0.0), scene(2.0)
    fa, fb = np.isfinite(a), np.isfinite(b)
    assert np.mean(fa != fb) < 1e-3
    both = fa & fb
    np.testing.assert_allclose(a[both], b[both], atol=2e-3)


def _brute_force_clean(camera: DepthCamera, robot: tuple[float, float, float], body: BodyState):
    """Independent full-image reference: explicit (H, W, 3) rays, every primitive everywhere."""
    cam = camera.camera
    pos, rot = camera.camera_pose(robot)
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1)
    d = rays @ rot.T  # world directions with unit optical-axis component
    best = np.full(u.shape, np.inf)
    hi = np.array([camera.room_size_m, camera.room_size_m, camera.wall_height_m])
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            t = np.where(d[..., k] > 0, (hi[k] - pos[k]) / d[..., k], -pos[k] / d[..., k])
            best = np.minimum(best, np.where(t > 0, t, np.inf))
    for ell in body_ellipsoids(body, SHAPE):
        o = (ell.axes.T @ (pos - ell.center)) / ell.radii
        dd = (d @ ell.axes) / ell.radii
        a = np.sum(dd * dd, -1)
        b = dd @ o
        c = o @ o - 1.0
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / a
        best = np.where((disc > 0) & (t > 0) & (t < best), t, best)
    best[(best < cam.min_range_m) | (best > cam.max_range_m)] = np.inf
    return best


def test_matches_brute_force_reference(camera: DepthCamera) -> None:
    robot = (4.0, 3.0, 0.7)
    c, s = math.cos(0.7), math.sin(0.7)
    back = np.array([robot[0], robot[1]]) - 1.6 * np.array([c, s])
    body = BodyState(
        float(back[0]), float(back[1]), 0.5, 0.08,
        (float(back[0]) + 0.1 * s, float(back[1]) - 0.19 * c, 1.45),
        (robot[0] - 0.5 * c + 0.12 * s, robot[1] - 0.5 * s - 0.12 * c, 0.95),
    )  # fmt: skip
    ours = camera.render_clean(robot, body, SHAPE)
    ref = _brute_force_clean(camera, robot, body)
    fo, fr = np.isfinite(ours), np.isfinite(ref)
    assert np.mean(fo != fr) < 1e-3  # float32 vs float64 right at range limits / outlines
    both = fo & fr
    assert np.mean(np.abs(ours[both] - ref[both]) > 1e-3) < 1e-3
    assert np.count_nonzero(ours < 2.5) > 5000  # the person is actually in view


def test_feet_are_in_view_and_rendered_where_they_are(camera: DepthCamera) -> None:
    """A follower 0.9 m behind the camera: both feet in the image; moving one foot forward by
    a step moves its pixels, which lie where the foot projects."""
    body = follower(0.9)
    standing = ((body.x, body.y + 0.07, 0.0), (body.x, body.y - 0.07, 0.0))
    stepping = ((body.x + 0.3, body.y + 0.07, 0.0), standing[1])
    a = camera.render_clean(ROBOT, replace_feet(body, standing), SHAPE)
    b = camera.render_clean(ROBOT, replace_feet(body, stepping), SHAPE)
    for foot in (*standing, stepping[0]):
        u, v, z = camera.project(ROBOT, np.array([[foot[0] + 0.05, foot[1], 0.03]]))[0]
        assert z > 0 and 0 <= u < CAM.width and 0 <= v < CAM.height, foot
    changed = np.abs(np.nan_to_num(a - b, posinf=9, neginf=-9)) > 0.02
    assert changed.sum() > 200
    u, v, _ = camera.project(ROBOT, np.array([[stepping[0][0] + 0.05, stepping[0][1], 0.03]]))[0]
    rows, cols = np.nonzero(changed)
    assert np.min(np.hypot(rows - v, cols - u)) < 10  # the change is at the moved foot
    # the swing foot's lift is visible too
    lifted = ((body.x + 0.15, body.y + 0.07, 0.06), standing[1])
    c = camera.render_clean(ROBOT, replace_feet(body, lifted), SHAPE)
    assert np.sum(np.abs(np.nan_to_num(c - a, posinf=9, neginf=-9)) > 0.02) > 100


def replace_feet(body: BodyState, feet) -> BodyState:
    return dataclasses.replace(body, feet=feet)
