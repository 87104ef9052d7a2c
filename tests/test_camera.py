"""Camera geometry against formulas written independently of core/render/camera.py."""
import math

import numpy as np
import pytest

from neuvol.core.render.camera import Camera, look_at, orthographic_matrix, perspective_matrix
from neuvol.core.errors import NeuvolError


def blender_region_2d(view, window, width, height, p):
    """view3d_utils.location_3d_to_region_2d as the Blender docs give it: perspective_matrix =
    window @ view; prj = persmat @ (p, 1); x = w/2 + w/2 * prj.x / prj.w (origin bottom-left)."""
    prj = (window @ view) @ np.array([*p, 1.0])
    assert prj[3] > 0
    return width / 2 + width / 2 * prj[0] / prj[3], height / 2 + height / 2 * prj[1] / prj[3]


def random_view(rng):
    eye = rng.uniform(-5, 5, 3)
    target = rng.uniform(-1, 1, 3)
    return look_at(eye, target)


@pytest.mark.parametrize("ortho", [False, True])
def test_ray_points_land_on_their_pixel_in_blender_region_coordinates(ortho):
    rng = np.random.default_rng(1)
    for _ in range(5):
        w, h = int(rng.integers(20, 90)), int(rng.integers(20, 90))
        view = random_view(rng)
        proj = orthographic_matrix(4.0, w, h, 0.1, 30) if ortho else perspective_matrix(50, w, h, 0.1, 30)
        cam = Camera(view, proj, w, h)
        cols, rows = rng.integers(0, w, 10), rng.integers(0, h, 10)
        o, d, t_max = cam.rays(cols, rows)
        assert np.allclose(np.linalg.norm(d, axis=1), 1)
        for c, r, oi, di, tm in zip(cols, rows, o, d, t_max):
            p = oi + rng.uniform(0.01, 0.99) * tm * di
            rx, ry = blender_region_2d(view, proj, w, h, p)
            assert rx == pytest.approx(c + 0.5, abs=1e-6)
            assert ry == pytest.approx(h - (r + 0.5), abs=1e-6)
            assert cam.project(p[None])[0] == pytest.approx([c + 0.5, r + 0.5], abs=1e-6)


def test_perspective_fov_spans_the_larger_side():
    fov, w, h = 60.0, 80, 40
    cam = Camera(np.eye(4), perspective_matrix(fov, w, h, 0.1, 100), w, h)
    z = 3.0
    edge = np.array([[math.tan(math.radians(fov / 2)) * z, 0.0, -z]])
    assert cam.project(edge)[0] == pytest.approx([w, h / 2])
    cam = Camera(np.eye(4), perspective_matrix(fov, h, w, 0.1, 100), h, w)  # portrait: fov is vertical
    edge = np.array([[0.0, math.tan(math.radians(fov / 2)) * z, -z]])
    assert cam.project(edge)[0] == pytest.approx([h / 2, 0.0])


def test_rays_start_on_near_plane_and_end_on_far_plane():
    cam = Camera(np.eye(4), perspective_matrix(40, 16, 16, 0.5, 20), 16, 16)
    o, d, t_max = cam.rays(np.arange(16), np.arange(16))
    assert np.allclose(o[:, 2], -0.5)
    assert np.allclose((o + t_max[:, None] * d)[:, 2], -20)


def test_orbit_front_view_is_blenders_front_view():
    target = np.array([1.0, 2.0, 3.0])
    cam = Camera.orbit(0, 0, 10, 40, 64, 48, target=target)
    eye = np.linalg.inv(cam.view_matrix)[:3, 3]
    assert eye == pytest.approx(target + [0, -10, 0])
    px = cam.project(np.array([target, target + [1, 0, 0], target + [0, 0, 1]]))
    assert px[0] == pytest.approx([32, 24])
    assert px[1][0] > 32 and px[1][1] == pytest.approx(24)  # +X to the right
    assert px[2][1] < 24 and px[2][0] == pytest.approx(32)  # +Z up
    assert cam.view_depth(target[None])[0] == pytest.approx(10)


def test_orbit_yaw_and_pitch_move_the_camera_as_documented():
    cam = Camera.orbit(90, 30, 2, 40, 8, 8)
    eye = np.linalg.inv(cam.view_matrix)[:3, 3]
    c = math.cos(math.radians(30))
    assert eye == pytest.approx([2 * c, 0, 2 * math.sin(math.radians(30))], abs=1e-12)
    top = Camera.orbit(0, 90, 2, 40, 8, 8)  # straight down still gives a valid camera
    assert np.linalg.inv(top.view_matrix)[:3, 3] == pytest.approx([0, 0, 2], abs=1e-12)


def test_orthographic_orbit_rays_are_parallel():
    cam = Camera.orbit(20, 10, 5, 40, 8, 6, orthographic=True)
    assert cam.orthographic
    _, d, _ = cam.rays(np.arange(8), np.arange(6).repeat(2)[:8])
    assert np.allclose(d, d[0])


def test_bad_cameras_are_user_errors():
    with pytest.raises(NeuvolError):
        perspective_matrix(0, 10, 10, 0.1, 1)
    with pytest.raises(NeuvolError):
        Camera.orbit(0, 0, 0, 40, 10, 10)
    with pytest.raises(NeuvolError):
        Camera(np.eye(4), np.eye(4), 0, 10)
