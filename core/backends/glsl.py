"""What the GLSL ray marcher (glsl/) needs from an asset and a frame, as plain data: the shader
variant of a network shape, its source with the shape's defines, and the std140 bytes of its
uniform buffers and the texels of its textures. bpy-free; addon/render/glsl_backend.py hands these to
Blender's `gpu` module, which runs them on any vendor's GPU (OpenGL, Metal, Vulkan).

Like the CUDA variants, every shape is a compile-time constant, so the loops have constant
bounds. Weights go into a uniform buffer when they fit the 16 KiB every GPU guarantees, else into
an RGBA32F texture; the latent grids of a keyframe are one RGBA8 3D texture with the feature
quadruples stacked along z (two textures bind a keyframe pair, whatever F is).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import BackendError
from ..model.config import ACTIVATIONS, NetworkConfig
from ..paths import GLSL_DIR
from ..render.cpu_renderer import MODES
from ..render.transfer import lookup
from ..util.choices import values

UBO_BYTES = 16384  # GL_MAX_UNIFORM_BLOCK_SIZE's guaranteed minimum
WEIGHT_ROW = 4096  # vec4 texels per row of the weight texture
NO_DEPTH = 1e30    # what the shader writes for "never reached the depth threshold"


@dataclass(frozen=True)
class GlslVariant:
    channels: int
    hidden_layers: int
    latent_features: int
    activation: str
    mode: str          # "dvr" | "iso"
    shading: bool      # DVR: Blinn-Phong on a central-difference gradient (iso always shades)
    weights_in_ubo: bool

    @property
    def name(self) -> str:
        store = "ubo" if self.weights_in_ubo else "tex"
        shade = "-shaded" if self.shading and self.mode == "dvr" else ""
        return f"glsl-{self.mode}{shade}-c{self.channels}x{self.hidden_layers}-f{self.latent_features}-{self.activation}-{store}"

    def defines(self) -> str:
        d = {"NV_C": self.channels, "NV_L": self.hidden_layers, "NV_F": self.latent_features,
             "NV_M": (self.channels - 4) // 2, "NV_ACT": ACTIVATIONS.index(self.activation),
             "NV_MODE": values(MODES).index(self.mode), "NV_SHADE": int(self.shading),
             "NV_WEIGHTS_UBO": int(self.weights_in_ubo)}
        return "".join(f"#define {k} {v}\n" for k, v in d.items())


def weight_count(config: NetworkConfig) -> int:
    return sum(o * i + o for o, i in config.layer_shapes())


def variant_for(config: NetworkConfig, mode: str, shading: bool) -> GlslVariant:
    if config.output_mode != "density":
        raise BackendError(f"the GLSL marcher predicts density only, not {config.output_mode!r}")
    if config.latent_features % 4:
        raise BackendError(f"the GLSL marcher reads latent features in fours, not {config.latent_features}")
    in_ubo = -(-weight_count(config) // 4) * 16 <= UBO_BYTES
    return GlslVariant(config.channels, config.hidden_layers, config.latent_features, config.activation, mode,
                       shading and mode == "dvr", in_ubo)


def typedefs(v: GlslVariant) -> str:
    """The uniform-buffer structs (std140: every member a vec4, ivec4 or mat4)."""
    affine = max(v.latent_features, 4)
    net = ""
    if v.weights_in_ubo:
        net = f"struct NetData {{\n  vec4 w[{max(1, UBO_BYTES // 16)}];\n}};\n"
    return ("struct FrameData {\n"
            "  mat4 inv_pv;\n  mat4 inv_box;\n  mat4 box;\n  mat4 inv_box3;\n"
            "  vec4 view_row;\n  vec4 proj_row2;\n  vec4 proj_row3;\n"
            "  vec4 size;       /* width, height of the whole image; this tile's pixel offset x, y */\n"
            "  vec4 dims_step;  /* dims x, y, z, step in voxels */\n"
            "  vec4 tf_params;  /* alpha scale, early termination, depth threshold, iso value */\n"
            "  ivec4 ints;      /* TF texels, brick size, iso refine steps */\n"
            "  ivec4 bricks;    /* brick counts x, y, z; skipping on */\n"
            "  ivec4 lat_res;   /* latent texels x, y, z */\n"
            "  vec4 lat_mix;    /* weight of keyframe b, network time input */\n"
            "  vec4 material;   /* ambient, diffuse, specular, shininess */\n"
            "  vec4 iso_rgb;\n"
            f"  vec4 affine[{affine}];  /* lo_a, scale_a, lo_b, scale_b: F/4 vec4 each */\n"
            "};\n" + net)


def network_source(v: GlslVariant) -> str:
    """`float network(vec3 u)` written out for one shape: the encoding, then each layer as 4x4
    weight blocks (`x * mat4(rows)`: four dot products), with no loop at all. Software
    rasterisers stop a fragment after 65535 loop iterations in all, which a looped network spends
    in a few dozen samples; written out, a ray's loop iterations are its samples."""
    c, f, m = v.channels, v.latent_features, (v.channels - 4) // 2
    lines = ["float network(vec3 u)", "{", "  vec4 x0 = vec4(u, frame.lat_mix.y);"]
    enc = ["x0.x", "x0.y", "x0.z", "x0.w"]
    for k in range(m):
        # sinpi(r), r = 2^(j+1) p mod 2: exact at every octave, as on the CPU and in the trainer
        lines.append(f"  float r{k} = 3.14159265358979 * mod(u.{'xyz'[k % 3]} * {2.0 ** (k // 3 + 1)!r}, 2.0);")
    enc += [f"sin(r{k})" for k in range(m)] + [f"cos(r{k})" for k in range(m)]
    x = ["x0"] + [f"vec4({', '.join(enc[i:i + 4])})" for i in range(4, c, 4)]
    x += [f"latent({t}, u)" for t in range(f // 4)]
    for j in range(1, len(x)):
        lines.append(f"  vec4 x{j} = {x[j]};")
    inputs = [f"x{j}" for j in range(len(x))]
    base = 0
    for layer in range(v.hidden_layers):
        n_in = len(inputs)  # vec4s per weight row
        bias = base + c * n_in
        out = []
        for q in range(c // 4):
            terms = [f"W({bias + q})"]
            for j, xin in enumerate(inputs):
                rows = ", ".join(f"W({base + (4 * q + r) * n_in + j})" for r in range(4))
                terms.append(f"{xin} * mat4({rows})")
            name = f"h{layer}_{q}"
            lines.append(f"  vec4 {name} = act({' + '.join(terms)});")
            out.append(name)
        inputs = out
        base = bias + c // 4
    dots = " + ".join(f"dot({xin}, W({base + j}))" for j, xin in enumerate(inputs))
    lines.append(f"  return W({base + len(inputs)}).x + {dots};")
    return "\n".join(lines + ["}"]) + "\n"


def fragment_source(v: GlslVariant) -> str:
    body = (GLSL_DIR / "fvsrn.glsl").read_text().replace("//@NETWORK@\n", network_source(v))
    return v.defines() + body + (GLSL_DIR / "march.frag").read_text()


def vertex_source() -> str:
    return (GLSL_DIR / "march.vert").read_text()


def packed_weights(asset) -> np.ndarray:
    """float32 W_0 (row-major out x in), b_0, W_1, b_1, ..., w_out, b_out: the order `wgt()` reads,
    padded to whole vec4s."""
    parts = []
    for w, b in zip(asset.weights, asset.biases):
        parts += [np.asarray(w, np.float16).astype(np.float32).ravel(), np.asarray(b, np.float16).astype(np.float32)]
    flat = np.concatenate(parts)
    return np.concatenate([flat, np.zeros((-len(flat)) % 4, np.float32)])


def weight_texels(asset) -> np.ndarray:
    """The weights as an RGBA32F image (rows of WEIGHT_ROW texels), for networks past UBO_BYTES."""
    v = packed_weights(asset).reshape(-1, 4)
    rows = -(-len(v) // WEIGHT_ROW)
    out = np.zeros((rows, WEIGHT_ROW, 4), np.float32)
    out.reshape(-1, 4)[:len(v)] = v
    return out


def net_ubo(asset) -> bytes:
    w = packed_weights(asset)
    out = np.zeros(UBO_BYTES // 4, np.float32)
    out[:len(w)] = w
    return out.tobytes()


def latent_texels(grid) -> np.ndarray:
    """float32 (F/4 * Rz, Ry, Rx, 4) in [0, 1] (byte / 255, what an RGBA8 texture stores) of one
    keyframe's quantised grid, the feature quadruples stacked along z."""
    q = np.asarray(grid.q)  # (F, Rz, Ry, Rx) uint8
    f, rz, ry, rx = q.shape
    quads = q.reshape(f // 4, 4, rz, ry, rx).transpose(0, 2, 3, 4, 1)  # (F/4, Rz, Ry, Rx, 4)
    return (quads.reshape(f // 4 * rz, ry, rx, 4).astype(np.float32) / np.float32(255.0))


def _mat(m) -> np.ndarray:
    """A 4x4 as std140 wants it: column-major."""
    return np.asarray(m, np.float32).T.ravel()


SIZE_OFFSET = 4 * 64 + 3 * 16  # bytes before FrameData.size


def with_tile(frame: bytes, x0: int, y0: int) -> bytes:
    """The frame's uniform buffer for the tile whose lower-left pixel is (x0, y0) (GL: rows up)."""
    out = bytearray(frame)
    out[SIZE_OFFSET + 8:SIZE_OFFSET + 16] = np.array([x0, y0], np.float32).tobytes()
    return bytes(out)


def frame_ubo(v: GlslVariant, asset, camera, tf, settings, box, time: float | None, skip) -> bytes:
    """The FrameData uniform buffer of one frame (the same inputs core/render/cpu_renderer.render takes)."""
    a, b, wb, tn = asset.time_weights(time)
    inv_box = np.linalg.inv(box)
    inv_box3 = np.eye(4)
    inv_box3[:3, :3] = inv_box[:3, :3]
    proj = camera.projection_matrix
    f = asset.config.latent_features
    affine = np.zeros((max(f, 4), 4), np.float32)
    if f:
        ga, gb = asset.grids[a], asset.grids[b]
        affine[:f] = np.concatenate([ga.lo, ga.hi - ga.lo, gb.lo, gb.hi - gb.lo]).astype(np.float32).reshape(f, 4)
    texture = tf.texture()
    bricks = asset.bricks
    parts = [
        _mat(np.linalg.inv(proj @ camera.view_matrix)), _mat(inv_box), _mat(box), _mat(inv_box3),
        np.asarray(camera.view_matrix[2], np.float32), np.asarray(proj[2], np.float32), np.asarray(proj[3], np.float32),
        np.array([camera.width, camera.height, 0, 0], np.float32),
        np.array([*asset.dims, settings.step], np.float32),
        np.array([tf.opacity_scale * settings.opacity_scale, settings.early_termination, settings.depth_threshold,
                  settings.iso_value], np.float32),
        np.array([texture.shape[0], bricks.brick if skip is not None else 1, settings.iso_refine_steps, 0],
                 np.int32).view(np.float32),
        np.array([*(skip.shape[::-1] if skip is not None else (1, 1, 1)), int(skip is not None)], np.int32).view(np.float32),
        np.array([*asset.config.latent_res, 0], np.int32).view(np.float32),
        np.array([wb, tn, 0, 0], np.float32),
        np.array([settings.material.ambient, settings.material.diffuse, settings.material.specular,
                  settings.material.shininess], np.float32),
        np.array([*lookup(texture, np.array([settings.iso_value], np.float32))[0, :3], 0], np.float32),
        affine.ravel(),
    ]
    return np.concatenate(parts).astype(np.float32).tobytes()
