"""One core/backend.AssetRenderer per asset and purpose, kept between frames and redraws, and the
point sampler that Decode to Volume uses: both follow the Render Device preference.

Building one uploads the asset to the GPU (or sets up the CPU evaluator), which the viewport
must not repeat on every view change. The preview and the render operator get separate
renderers because the preview renders on a worker thread and a renderer's buffers are not
shared between threads. A device notice (e.g. "rendering on the CPU (no NVIDIA driver ...)") is
printed to the console once per renderer.
"""
from __future__ import annotations

from .preferences import render_device

_renderers: dict[tuple[str, str, int], object] = {}
MAX_KEPT = 8


def _print_notice(message: str) -> None:
    print(f"neuvol: {message}")


def asset_renderer(asset, purpose: str):
    """The renderer for `asset` ("preview" or "render"), rebuilt when the asset or the
    preference changes."""
    from ..core.backend import AssetRenderer

    device = render_device()
    key = (purpose, device, id(asset))
    r = _renderers.get(key)
    if r is None or r.asset is not asset:
        if len(_renderers) >= MAX_KEPT:
            _renderers.clear()
        r = _renderers[key] = AssetRenderer(asset, device, notify=_print_notice)
    return r


def point_sampler(asset):
    """The point sampler (decode) for the Render Device preference; built per decode, since a
    decode is one long call and not repeated per redraw."""
    from ..core.backend import PointSampler

    return PointSampler(asset, render_device(), notify=_print_notice)


def clear() -> None:
    _renderers.clear()
