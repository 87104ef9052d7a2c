"""ctypes mirrors of the kernels' parameter structs (cuda/sample.cu:SampleParams,
cuda/render.cu:RenderParams); the kernels embed their sizes (`nv_params_size`), which every
compilation checks against these."""
from __future__ import annotations

import ctypes

from .cuda_variants import KernelVariant

_P = ctypes.c_uint64


def _latent_struct(ntex: int):
    class Latent(ctypes.Structure):
        _fields_ = [("tex", ctypes.c_uint64 * (2 * ntex)), ("wkey", ctypes.c_float), ("time", ctypes.c_float)]

    return Latent


_STRUCTS: dict[tuple[str, int], type] = {}


def params_struct(v: KernelVariant) -> type:
    ntex = max(v.latent_features // 4, 1)
    key = (v.kernel, ntex)
    if key in _STRUCTS:
        return _STRUCTS[key]
    latent = _latent_struct(ntex)
    f, i, d = ctypes.c_float, ctypes.c_int, ctypes.c_double
    if v.kernel == "sample":
        fields = [("lat", latent), ("blob", _P), ("affine", _P), ("positions", _P), ("density", _P),
                  ("gradient", _P), ("n", i), ("res", i * 3), ("fd_h", f * 3), ("pad", i)]
    else:
        fields = [("lat", latent), ("blob", _P), ("affine", _P), ("tf", _P), ("tf_slope", _P), ("skip", _P),
                  ("rgba", _P), ("depth", _P), ("inv_pv", d * 16), ("inv_box", d * 16), ("box", d * 16),
                  ("view_row", d * 4), ("width", i), ("height", i), ("tf_res", i), ("brick", i),
                  ("bricks", i * 3), ("res", i * 3), ("dims", f * 3), ("step", f), ("alpha_scale", f),
                  ("early_termination", f), ("depth_threshold", f), ("iso", f), ("iso_steps", i),
                  ("shading", i), ("ka", f), ("kd", f), ("ks", f), ("shininess", f), ("iso_rgb", f * 3),
                  ("inv_box3", f * 9), ("pad", i)]
    cls = type(f"{v.kernel.capitalize()}Params{ntex}", (ctypes.Structure,), {"_fields_": fields})
    _STRUCTS[key] = cls
    return cls
