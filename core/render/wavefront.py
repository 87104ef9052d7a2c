"""The wavefront ray-marcher for one tile of rays (docs/rendering.md §3-9).

All live rays advance together, `batch_steps` samples each per batch, so that a field (an MLP
above all) is evaluated on one large array per batch instead of once per sample; finished rays
are compacted away so the batch shrinks as rays terminate. Compositing inside a batch uses
products over the batch's samples but masks every sample after the early-termination point, so
the result equals the sequential loop of the spec.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .field import Field
from .shading import Material, shade
from .transfer import lookup

# Land a skip a hair short of the brick exit: a sample that rounding put just across the boundary
# is then re-tested instead of being skipped.
SKIP_EPS = 1e-3
MAX_SKIPS = 4


@dataclass
class MarchSetup:
    """Everything a tile needs beyond its rays; shared by all tiles of a frame."""

    field: Field
    texture: np.ndarray          # (R, 4) TF texture
    tex_alpha: np.ndarray        # (R,) its alpha, and the difference to the next texel
    tex_alpha_slope: np.ndarray
    tex_rgb: np.ndarray          # (R, 3) its colour, and the difference to the next texel
    tex_rgb_slope: np.ndarray
    alpha_scale: float           # tf.opacity_scale * settings.opacity_scale
    step: float                  # voxels
    mode: str                    # "dvr" | "iso"
    early_termination: float
    depth_threshold: float
    iso_value: float
    iso_refine_steps: int
    shading: bool
    gradient_method: str
    batch_steps: int
    skip: np.ndarray | None      # flat (Bz*By*Bx,) chessboard distance of empty bricks to the
                                 # nearest occupied one, 0 for occupied; None: no skipping
    brick_counts: np.ndarray     # (nbx, nby, nbz)
    brick_strides: np.ndarray    # flat index = b @ strides
    brick: int
    inv_box3: np.ndarray         # inverse of the box matrix's 3x3 part
    box_to_world: np.ndarray
    view_row: np.ndarray         # row 2 of the view matrix (depth = -(row . p))
    material: Material


@dataclass
class Rays:
    """Rays of a tile in normalised box space (float32): position = o + t d."""

    o: np.ndarray      # (n, 3)
    d: np.ndarray      # (n, 3) normalised-space direction for unit world speed
    inv_d: np.ndarray  # (n, 3) 1 / d, +-inf where d is 0
    dir_world: np.ndarray  # (n, 3) unit world direction
    t0: np.ndarray     # (n,) box entry
    t1: np.ndarray     # (n,) box exit
    dt: np.ndarray     # (n,) step in t
    pix: np.ndarray    # (n,) index into the tile's output

    def take(self, keep: np.ndarray) -> "Rays":
        return Rays(*(a[keep] for a in (self.o, self.d, self.inv_d, self.dir_world, self.t0, self.t1, self.dt, self.pix)))


def _brick_of(setup: MarchSetup, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Brick coordinates (..., 3) as (bx, by, bz) and flat brick indices (...,) of positions u."""
    per_voxel = np.asarray(setup.field.dims, dtype=np.float32) / np.float32(setup.brick)
    b = np.floor(u * per_voxel).astype(np.intp)
    np.clip(b, 0, setup.brick_counts - 1, out=b)
    return b, b @ setup.brick_strides


def _skip_empty(setup: MarchSetup, rays: Rays, k: np.ndarray) -> None:
    """Advance k of every ray whose current sample lies in an empty brick, until each ray sits in
    an occupied brick or has left the box (in place).

    A brick at chessboard distance D from the nearest occupied brick is the centre of a cube of
    (2D - 1)^3 empty bricks, so the ray jumps to that cube's exit rather than brick by brick.
    At most MAX_SKIPS jumps per call: the few rays with long chains of small jumps finish them in
    later batches (their samples in empty bricks are masked out, never evaluated), so one
    straggler never costs a whole pass over the wavefront.
    """
    dims = np.asarray(setup.field.dims, dtype=np.float32)
    bsize = np.float32(setup.brick)
    todo = np.arange(k.shape[0])
    for _ in range(MAX_SKIPS):
        t = rays.t0[todo] + (k[todo] + np.float32(0.5)) * rays.dt[todo]
        live = t < rays.t1[todo]
        todo, t = todo[live], t[live]
        u = rays.o[todo] + t[:, None] * rays.d[todo]
        b, flat = _brick_of(setup, u)
        reach = setup.skip.take(flat)
        empty = reach > 0
        todo, b, reach = todo[empty], b[empty], reach[empty]
        if not todo.size:
            return
        r = (reach - 1).astype(np.float32)[:, None]
        bf = b.astype(np.float32)
        lo = np.maximum(bf - r, 0) * bsize / dims
        hi = np.minimum((bf + r + 1) * bsize, dims) / dims
        o = rays.o[todo]
        inv = rays.inv_d[todo]
        t_axis = np.where(inv > 0, (hi - o) * inv, (lo - o) * inv)  # +inf on axes the ray is parallel to
        t_exit = np.fmin.reduce(t_axis, axis=1)
        k_new = np.ceil((t_exit - rays.t0[todo]) / rays.dt[todo] - np.float32(0.5 + SKIP_EPS))
        k[todo] = np.maximum(k[todo] + 1, k_new.astype(k.dtype))


def _field_values(setup: MarchSetup, u: np.ndarray, want_gradient: bool):
    if want_gradient:
        return setup.field.sample_with_gradient(u, setup.gradient_method)
    return setup.field.sample(u), None


def march_tile(setup: MarchSetup, rays: Rays, n_pixels: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Render rays into (n_pixels, 4) rgba and (n_pixels,) depth; returns the sample count too."""
    rgba = np.zeros((n_pixels, 4), dtype=np.float32)
    depth = np.full(n_pixels, np.inf, dtype=np.float32)
    if setup.mode == "iso":
        samples = _march_iso(setup, rays, rgba, depth)
    else:
        samples = _march_dvr(setup, rays, rgba, depth)
    return rgba, depth, samples


def _positions(rays: Rays, k: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    j = np.arange(s, dtype=np.float32)
    t = rays.t0[:, None] + (k[:, None].astype(np.float32) + j + np.float32(0.5)) * rays.dt[:, None]
    valid = t < rays.t1[:, None]
    u = rays.o[:, None, :] + t[..., None] * rays.d[:, None, :]
    return t, u, valid


def _occupied(setup: MarchSetup, u: np.ndarray, valid: np.ndarray) -> np.ndarray:
    if setup.skip is None:
        return valid
    _, flat = _brick_of(setup, u)
    return valid & (setup.skip.take(flat) == 0)


def _world_depth(setup: MarchSetup, u: np.ndarray) -> np.ndarray:
    m, v = setup.box_to_world, setup.view_row
    p = u.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    return (-(p @ v[:3] + v[3])).astype(np.float32)


def _texel(r: int, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Texel index and fraction of a linear, clamp-addressed fetch (docs/rendering.md §4)."""
    c = v * np.float32(r) - np.float32(0.5)
    np.clip(c, 0, r - 1, out=c)
    i = np.minimum(np.floor(c), r - 2)
    f = c - i
    return i.astype(np.intp), f


def _opacity_correction(a_ref: np.ndarray, step: float) -> np.ndarray:
    """1 - (1 - a)^(Δ/Δ_ref); the default half-voxel step is a square root, much cheaper than pow."""
    keep = 1.0 - a_ref
    if step == 0.5:
        keep = np.sqrt(keep)
    elif step != 1.0:
        keep = keep ** np.float32(step)
    return 1.0 - keep


def _march_dvr(setup: MarchSetup, rays: Rays, rgba_out: np.ndarray, depth_out: np.ndarray) -> int:
    n = rays.pix.shape[0]
    s = setup.batch_steps
    k = np.zeros(n, dtype=np.int64)
    color = np.zeros((n, 3), dtype=np.float32)
    acc = np.zeros(n, dtype=np.float32)
    depth = np.full(n, np.inf, dtype=np.float32)
    samples = 0
    while n:
        if setup.skip is not None:
            _skip_empty(setup, rays, k)
        t, u, valid = _positions(rays, k, s)
        mask = _occupied(setup, u, valid)
        alpha = np.zeros(n * s, dtype=np.float32)
        sel = np.flatnonzero(mask)  # flat (ray, step) indices of the samples to evaluate
        lit = sel[:0]
        if sel.size:
            um = u.reshape(-1, 3)[sel]
            v = setup.field.sample(um)
            samples += v.shape[0]
            i, f = _texel(setup.texture.shape[0], v)
            a_ref = setup.tex_alpha.take(i) + f * setup.tex_alpha_slope.take(i)
            a_ref *= np.float32(setup.alpha_scale)
            np.minimum(a_ref, np.float32(1.0), out=a_ref)
            nz = np.flatnonzero(a_ref > 0)  # colour and gradients only where the sample shows
            lit = sel[nz]
            alpha[lit] = _opacity_correction(a_ref[nz], setup.step)
            c = setup.tex_rgb[i[nz]] + f[nz, None] * setup.tex_rgb_slope[i[nz]]
            if setup.shading and nz.size:
                _, g = setup.field.sample_with_gradient(um[nz], setup.gradient_method)
                c = shade(c, g, setup.inv_box3, rays.dir_world[lit // s], setup.material)
        alpha = alpha.reshape(n, s)
        # Transmittance before each sample, and the opacity the ray had reached before it.
        trans = np.cumprod(1.0 - alpha, axis=1)
        before = np.empty_like(trans)
        before[:, 0] = 1.0
        before[:, 1:] = trans[:, :-1]
        remaining = (1.0 - acc)[:, None]
        take = (1.0 - remaining * before) < setup.early_termination  # a prefix of each row
        if lit.size:
            w = (remaining * before * np.where(take, alpha, 0.0)).reshape(-1)[lit]
            ray = lit // s
            for ch in range(3):
                color[:, ch] += np.bincount(ray, weights=w * c[:, ch], minlength=n).astype(np.float32)
        after = 1.0 - remaining * trans
        last = np.where(take, after, 0.0).max(axis=1)
        acc = np.maximum(acc, last).astype(np.float32)
        crossing = take & (after >= setup.depth_threshold) & ~np.isfinite(depth)[:, None]
        hit_rows = np.nonzero(crossing.any(axis=1))[0]
        if hit_rows.size:
            first = crossing[hit_rows].argmax(axis=1)
            depth[hit_rows] = _world_depth(setup, u[hit_rows, first])
        k += s
        done = (acc >= setup.early_termination) | ~valid[:, -1]
        if done.any():
            fin = np.nonzero(done)[0]
            pix = rays.pix[fin]
            rgba_out[pix, :3] = color[fin]
            rgba_out[pix, 3] = acc[fin]
            depth_out[pix] = depth[fin]
            keep = ~done
            rays, k, color, acc, depth = rays.take(keep), k[keep], color[keep], acc[keep], depth[keep]
            n = rays.pix.shape[0]
    return samples


def _march_iso(setup: MarchSetup, rays: Rays, rgba_out: np.ndarray, depth_out: np.ndarray) -> int:
    n = rays.pix.shape[0]
    s = setup.batch_steps
    k = np.zeros(n, dtype=np.int64)
    iso = np.float32(setup.iso_value)
    base_rgb = lookup(setup.texture, np.array([iso], dtype=np.float32))[0, :3]
    samples = 0
    while n:
        if setup.skip is not None:
            _skip_empty(setup, rays, k)
        t, u, valid = _positions(rays, k, s)
        mask = _occupied(setup, u, valid)
        v = np.full((n, s), -np.inf, dtype=np.float32)
        idx = np.nonzero(mask)
        if idx[0].size:
            v[idx] = setup.field.sample(u[idx])
            samples += idx[0].size
        above = v >= iso
        hit = np.nonzero(above.any(axis=1))[0]
        if hit.size:
            j = above[hit].argmax(axis=1)
            kk = k[hit] + j
            b = t[hit, j]
            a = rays.t0[hit] + (kk - 1 + np.float32(0.5)).astype(np.float32) * rays.dt[hit]
            refine = kk > 0
            o, d = rays.o[hit], rays.d[hit]
            for _ in range(setup.iso_refine_steps):
                m = np.float32(0.5) * (a + b)
                vm = setup.field.sample((o[refine] + m[refine, None] * d[refine]).astype(np.float32))
                samples += vm.shape[0]
                inside = np.zeros(hit.size, dtype=bool)
                inside[refine] = vm >= iso
                b = np.where(refine & inside, m, b)
                a = np.where(refine & ~inside, m, a)
            t_hit = np.where(refine, np.float32(0.5) * (a + b), b).astype(np.float32)
            uh = (o + t_hit[:, None] * d).astype(np.float32)
            _, g = setup.field.sample_with_gradient(uh, setup.gradient_method)
            samples += uh.shape[0]
            rgb = shade(np.broadcast_to(base_rgb, (hit.size, 3)), g, setup.inv_box3, rays.dir_world[hit], setup.material)
            pix = rays.pix[hit]
            rgba_out[pix, :3] = rgb
            rgba_out[pix, 3] = 1.0
            depth_out[pix] = _world_depth(setup, uh)
        k += s
        done = above.any(axis=1) | ~valid[:, -1]
        if done.any():
            keep = ~done
            rays, k = rays.take(keep), k[keep]
            n = rays.pix.shape[0]
    return samples
