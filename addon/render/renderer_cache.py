"""One core/backends.AssetRenderer per asset and purpose, kept between frames and redraws, and the
point sampler that Decode to Volume uses: both follow the Render Device preference.

Building one uploads the asset to the GPU (or sets up the CPU evaluator), which the viewport
must not repeat on every view change. The preview and the render operator get separate
renderers so a long preview pass never holds up an F12-style render; each renderer serialises
its own calls (several viewports preview one object from their worker threads). Device notices
go to the console once each (addon/reporting.py).
"""
from __future__ import annotations

import threading

from ...core.backends import AssetRenderer, PointSampler
from ..package import preferences
from ..reporting import notice_once

_renderers: dict[tuple[str, str, int], object] = {}
MAX_KEPT = 8


def render_device() -> str:
    """The Render Device preference ("auto" while the extension's preferences are not there)."""
    prefs = preferences()
    return prefs.render_device if prefs is not None else "auto"


def _release(renderers: list) -> None:
    """Free evicted renderers' GPU memory off the UI thread (close() waits for a pass in
    progress), except Blender's GPU module's, which only its own thread may free."""
    for r in renderers:
        if r.main_thread:
            r.close()
    others = [r for r in renderers if not r.main_thread]
    if others:
        threading.Thread(target=lambda: [r.close() for r in others], daemon=True).start()


def asset_renderer(asset, purpose: str):
    """The renderer for `asset` ("preview", "render": Render Neural Volume, "final": the frames
    of a render), rebuilt when the asset or the preference changes."""
    device = render_device()
    key = (purpose, device, id(asset))
    r = _renderers.get(key)
    if r is None or r.asset is not asset:
        if len(_renderers) >= MAX_KEPT:
            clear()
        r = _renderers[key] = AssetRenderer(asset, device, notify=notice_once)
    return r


def point_sampler(asset):
    """The point sampler (decode) for the Render Device preference; built per decode, since a
    decode is one long call and not repeated per redraw. Close it after use."""
    return PointSampler(asset, render_device(), notify=notice_once)


def clear_purpose(purpose: str) -> None:
    """Free the renderers of one purpose (a finished render's)."""
    evicted = [_renderers.pop(k) for k in [k for k in _renderers if k[0] == purpose]]
    _release(evicted)


def clear() -> None:
    evicted = list(_renderers.values())
    _renderers.clear()
    _release(evicted)


def unregister() -> None:
    clear()
