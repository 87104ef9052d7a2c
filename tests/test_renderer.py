"""The ray-marcher against analytic answers (docs/rendering.md)."""
import math

import numpy as np
import pytest

from neuvol.core.asset.bricks import compute_brick_grid
from neuvol.core.render.camera import Camera, orthographic_matrix
from neuvol.core.errors import NeuvolError
from neuvol.core.render.field import GridField, fd_gradient
from neuvol.core.render.cpu_renderer import RenderSettings, render
from neuvol.core.render.transfer import TransferFunction


def constant_tf(alpha, rgb=(0.2, 0.6, 1.0)):
    return TransferFunction(np.array([[0.0, *rgb, alpha], [1.0, *rgb, alpha]]))


class SphereField:
    """A tiny analytic Field: density 1 - |u - c| / R (clamped), with its exact gradient."""

    def __init__(self, dims=(32, 32, 32), radius=0.4, centre=(0.5, 0.5, 0.5)):
        self.dims, self.bricks, self.radius = dims, None, radius
        self.centre = np.array(centre, dtype=np.float32)

    def sample(self, u):
        r = np.linalg.norm(u - self.centre, axis=1)
        return np.clip(1 - r / self.radius, 0, 1).astype(np.float32)

    def sample_with_gradient(self, u, method="fd"):
        if method == "fd":
            return fd_gradient(self, u)
        d = u - self.centre
        r = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        return self.sample(u), (-d / (r * self.radius)[:, None]).astype(np.float32)


def cube_box(size, voxel):
    """normalised -> world for a box of `size` voxels of edge `voxel`, centred on the origin."""
    m = np.diag([*(np.asarray(size, float) * voxel), 1.0])
    m[:3, 3] = -0.5 * np.asarray(size, float) * voxel
    return m


def slab_lengths(o, d, lo, hi):
    """Independent world-space ray/box intersection lengths."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - o) / d, (hi - o) / d
    tin = np.maximum(np.minimum(t0, t1).max(axis=1), 0)
    tout = np.maximum(t0, t1).min(axis=1)
    return np.maximum(tout - tin, 0)


def test_axis_aligned_constant_cube_is_beer_lambert():
    n, alpha, step = 16, 0.05, 0.5
    field = GridField(np.ones((n, n, n), np.float32))
    m = cube_box((n, n, n), 1.0)
    view = np.eye(4)
    view[2, 3] = -40  # camera at z = +40 looking down -Z
    cam = Camera(view, orthographic_matrix(30, 24, 24, 1, 100), 24, 24)
    s = RenderSettings(step=step, early_termination=1.0, threads=1)
    res = render(field, cam, constant_tf(alpha), s, m)
    a = res.rgba[..., 3]
    hit = a > 0
    assert hit.sum() == 12 * 12  # 16 of 30 world units over 24 px: columns 4..19 have centres inside
    expected = 1 - (1 - alpha) ** n
    assert np.allclose(a[hit], expected, rtol=1e-5)
    assert np.allclose(res.rgba[hit][:, :3], np.array([0.2, 0.6, 1.0]) * expected, rtol=1e-5)
    assert np.all(np.isinf(res.depth[~hit]))
    # depth: first sample where opacity reaches 0.1; samples sit at 0.25, 0.75, ... voxels inside
    k = math.ceil(math.log(1 - 0.1) / math.log((1 - alpha) ** step)) - 1
    assert np.allclose(res.depth[hit], 40 - 8 + (k + 0.5) * step, atol=1e-4)


def test_oblique_rays_through_an_anisotropic_box_follow_beer_lambert():
    dims, voxel = (12, 10, 8), np.array([0.5, 0.5, 0.5])
    field = GridField(np.ones(dims[::-1], np.float32))
    m = cube_box(dims, voxel) @ np.diag([1.0, 1.0, 1.0, 1.0])
    m[:3, :3] = m[:3, :3] @ np.diag([1.0, 1.3, 0.7])  # voxels of different world lengths per axis
    cam = Camera.orbit(35, 25, 20, 30, 20, 16)
    alpha, step = 0.1, 0.25
    res = render(field, cam, constant_tf(alpha), RenderSettings(step=step, early_termination=1.0, threads=1), m)
    cols, rows = np.meshgrid(np.arange(20), np.arange(16))
    o, d, _ = cam.rays(cols.ravel(), rows.ravel())
    # index-space length of each ray inside the box: map rays into normalised space, scale by dims
    inv = np.linalg.inv(m)
    ou, du = o @ inv[:3, :3].T + inv[:3, 3], d @ inv[:3, :3].T
    tlen = slab_lengths(ou, du, np.zeros(3), np.ones(3))
    length = tlen * np.linalg.norm(du * np.array(dims), axis=1)
    a = res.rgba[..., 3].ravel()
    inside = length > step
    assert inside.sum() > 50
    lo = 1 - (1 - alpha) ** (length - step / 2)
    hi = 1 - (1 - alpha) ** (length + step / 2)
    assert np.all((a[inside] >= lo[inside] - 1e-5) & (a[inside] <= hi[inside] + 1e-5))
    assert np.all(a[length == 0] == 0)


def test_early_termination_stops_at_the_configured_opacity():
    field = GridField(np.ones((32, 32, 32), np.float32))
    cam = Camera.orbit(0, 0, 100, 20, 8, 8)
    m = cube_box((32, 32, 32), 1.0)
    res = render(field, cam, constant_tf(0.3), RenderSettings(early_termination=0.9, threads=1), m)
    a = res.rgba[..., 3][res.rgba[..., 3] > 0]
    # the step that first reaches 0.9 is the last one composited
    per_step = 1 - (1 - 0.3) ** 0.5
    n = math.ceil(math.log(0.1) / math.log(1 - per_step))
    assert np.allclose(a, 1 - (1 - per_step) ** n, rtol=1e-5)


def blobs(n=40, seed=0):
    rng = np.random.default_rng(seed)
    z, y, x = np.mgrid[:n, :n, :n] / n
    v = np.zeros((n, n, n), np.float32)
    for c in rng.uniform(0.2, 0.8, (4, 3)):
        v += np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) / 0.006)
    return np.clip(v, 0, 1).astype(np.float32)


@pytest.mark.parametrize("mode, shading", [("dvr", False), ("dvr", True), ("iso", True)])
def test_empty_space_skipping_changes_no_pixel(mode, shading):
    v = blobs()
    field = GridField(v, compute_brick_grid(v, 4))
    tf = TransferFunction(np.array([[0, 0, 0, 0, 0], [0.3, 0.2, 0.3, 0.9, 0], [1, 1, 0.8, 0.3, 0.4]]))
    cam = Camera.orbit(30, 20, 120, 40, 48, 40, target=(20, 20, 20))
    m = np.eye(4)
    m[:3, :3] *= 40
    common = dict(mode=mode, shading=shading, iso_value=0.4, threads=2, tile_size=16)
    on = render(field, cam, tf, RenderSettings(empty_space_skipping=True, **common), m)
    off = render(field, cam, tf, RenderSettings(empty_space_skipping=False, **common), m)
    assert on.rgba[..., 3].max() > 0.2
    assert np.abs(on.rgba - off.rgba).max() <= 1e-3
    finite = np.isfinite(off.depth)
    assert np.array_equal(finite, np.isfinite(on.depth))
    assert np.abs(on.depth[finite] - off.depth[finite]).max() <= 1e-3
    assert on.samples < 0.7 * off.samples


def test_batches_threads_and_tiles_do_not_change_the_image():
    v = blobs(24, seed=3)
    field = GridField(v, compute_brick_grid(v, 4))
    tf = TransferFunction(np.array([[0, 0, 0, 0, 0], [0.2, 1, 0.5, 0.2, 0.05], [1, 1, 1, 1, 0.6]]))
    cam = Camera.orbit(-40, 10, 70, 40, 30, 20, target=(12, 12, 12))
    m = np.eye(4)
    m[:3, :3] *= 24
    ref = render(field, cam, tf, RenderSettings(batch_steps=1, threads=1, tile_size=64), m)
    other = render(field, cam, tf, RenderSettings(batch_steps=16, threads=2, tile_size=7), m)
    assert ref.rgba[..., 3].max() > 0.5
    assert np.abs(ref.rgba - other.rgba).max() < 1e-5
    assert np.array_equal(np.isfinite(ref.depth), np.isfinite(other.depth))


def test_iso_surface_of_a_sphere_hits_at_the_analytic_depth_and_faces_the_light():
    field = SphereField()
    size = 10.0  # box edge in world units, centred on the origin
    m = cube_box((1, 1, 1), size)
    cam = Camera.orbit(10, 15, 30, 30, 33, 33)
    tf = constant_tf(1.0, rgb=(0.5, 0.5, 0.5))
    s = RenderSettings(mode="iso", iso_value=0.5, step=0.5, gradient_method="adjoint", threads=1)
    res = render(field, cam, tf, s, m)
    radius = 0.2 * size  # density 0.5 at |u - c| = R / 2
    cols, rows = np.meshgrid(np.arange(33), np.arange(33))
    o, d, _ = cam.rays(cols.ravel(), rows.ravel())
    b = (o * d).sum(1)
    disc = b ** 2 - ((o * o).sum(1) - radius ** 2)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0))
    expected = cam.view_depth(o + t[:, None] * d)
    got = res.depth.ravel()
    sure = disc > 0.5  # stay off the silhouette, where a step can miss the cap
    assert np.all(np.isfinite(got[sure])) and np.all(np.isinf(got[disc < 0]))
    # step 0.5 voxel = 0.5/32 of the box, bisected 8 times
    assert np.abs(got[sure] - expected[sure]).max() < size * 0.5 / 32 / 2 ** 7
    centre = res.rgba[16, 16]
    mat = s.material
    assert centre[:3] == pytest.approx(0.5 * (mat.ambient + mat.diffuse) + mat.specular, abs=0.01)
    assert centre[3] == 1.0


def test_gradient_methods_shade_alike():
    field = SphereField()
    cam = Camera.orbit(0, 0, 30, 30, 24, 24)
    m = cube_box((1, 1, 1), 10.0)
    tf = constant_tf(1.0, rgb=(0.8, 0.8, 0.8))
    imgs = [render(field, cam, tf, RenderSettings(mode="iso", gradient_method=g, threads=1), m).rgba
            for g in ("fd", "adjoint")]
    assert np.abs(imgs[0] - imgs[1]).max() < 0.03


def linear_grid(n=(10, 12, 14), coeff=(0.3, -0.2, 0.5)):
    x, y, z = n
    k, j, i = np.mgrid[:z, :y, :x].astype(np.float32)
    return (0.1 + coeff[0] * i / x + coeff[1] * j / y + coeff[2] * k / z).astype(np.float32), np.array(n), np.array(coeff)


def test_fd_and_adjoint_agree_exactly_on_a_linear_grid():
    values, n, coeff = linear_grid()
    field = GridField(values)
    rng = np.random.default_rng(0)
    # interior: at least 1.5 voxels from the border so the FD stencil's neighbours stay unclamped
    u = ((1.5 + rng.random((500, 3)) * (n - 3)) / n).astype(np.float32)
    v_fd, g_fd = field.sample_with_gradient(u, "fd")
    v_ad, g_ad = field.sample_with_gradient(u, "adjoint")
    assert np.allclose(v_fd, v_ad)
    assert np.allclose(g_ad, coeff, atol=1e-4)  # d/du of coeff_a * (u_a N_a - 0.5) / N_a
    assert np.allclose(g_fd, g_ad, atol=1e-3)


def test_adjoint_is_the_derivative_of_the_trilinear_interpolant():
    values = blobs(16, seed=5)
    field = GridField(values)
    rng = np.random.default_rng(1)
    u = rng.uniform(0.05, 0.95, (300, 3)).astype(np.float32)
    _, g = field.sample_with_gradient(u, "adjoint")
    h = 1e-3
    for a in range(3):
        up, um = u.astype(np.float64).copy(), u.astype(np.float64).copy()
        up[:, a] += h
        um[:, a] -= h
        num = (field.sample(up.astype(np.float32)) - field.sample(um.astype(np.float32))) / (2 * h)
        # skip points whose tiny stencil straddles a voxel centre (a kink of the interpolant)
        x = u[:, a] * 16 - 0.5
        smooth = np.abs(x - np.round(x)) > 2 * h * 16
        assert np.allclose(num[smooth], g[smooth, a], atol=2e-2, rtol=1e-2)


def test_fd_and_adjoint_agree_on_a_smooth_grid():
    values = blobs(32, seed=2)
    field = GridField(values)
    rng = np.random.default_rng(3)
    u = rng.uniform(0.1, 0.9, (2000, 3)).astype(np.float32)
    _, g_fd = field.sample_with_gradient(u, "fd")
    _, g_ad = field.sample_with_gradient(u, "adjoint")
    big = np.linalg.norm(g_fd, axis=1) > 1.0
    cos = (g_fd[big] * g_ad[big]).sum(1) / np.linalg.norm(g_fd[big], axis=1) / np.linalg.norm(g_ad[big], axis=1)
    assert big.sum() > 200 and np.median(cos) > 0.99


def test_grid_field_uses_voxel_centres_and_clamps():
    values = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    field = GridField(values)
    centres = np.array([[(i + 0.5) / 4, (j + 0.5) / 3, (k + 0.5) / 2] for k in range(2) for j in range(3) for i in range(4)],
                       dtype=np.float32)
    assert np.allclose(field.sample(centres), values.ravel())
    assert field.sample(np.array([[-1.0, -1.0, -1.0], [2.0, 2.0, 2.0]], np.float32)) == pytest.approx([0, 23])


def test_progress_gets_a_full_size_preview_first_and_can_cancel():
    field = SphereField()
    cam = Camera.orbit(0, 0, 30, 30, 40, 24)
    m = cube_box((1, 1, 1), 10.0)
    tf = constant_tf(0.2)
    calls = []
    s = RenderSettings(preview_scale=4, tile_size=8, threads=1)
    res = render(field, cam, tf, s, m, progress=lambda r, f: calls.append((r.rgba.shape, f)))
    fractions = [f for _, f in calls]
    assert calls[0] == ((24, 40, 4), 0.0) and fractions[-1] == 1.0 and len(calls) > 2
    assert all(a < b for a, b in zip(fractions, fractions[1:])) and {c[0] for c in calls} == {(24, 40, 4)}
    assert res.complete
    plain = render(field, cam, tf, RenderSettings(threads=1), m)
    assert np.array_equal(plain.rgba, res.rgba)
    stopped = render(field, cam, tf, s, m, progress=lambda r, f: f == 0.0)
    assert not stopped.complete and stopped.rgba.shape == (24, 40, 4)


def test_bad_settings_are_user_errors():
    field = SphereField()
    cam = Camera.orbit(0, 0, 30, 30, 4, 4)
    with pytest.raises(NeuvolError, match="mode"):
        render(field, cam, constant_tf(0.1), RenderSettings(mode="mip"))
    with pytest.raises(NeuvolError, match="gradient"):
        render(field, cam, constant_tf(0.1), RenderSettings(gradient_method="cubic"))
    with pytest.raises(NeuvolError, match="affine"):
        render(field, cam, constant_tf(0.1), RenderSettings(), np.ones((4, 4)))


def test_skip_distances_match_scipys_chessboard_transform():
    from scipy.ndimage import distance_transform_cdt

    from neuvol.core.render.cpu_renderer import skip_distances

    rng = np.random.default_rng(0)
    for p in (0.5, 0.9, 0.99):
        empty = rng.random((7, 9, 11)) < p
        empty[3, 4, 5] = False
        assert np.array_equal(skip_distances(empty), distance_transform_cdt(empty, metric="chessboard"))
