"""Which Blender series the release-install test runs, and the timings it reports.

`NEUVOL_BLENDERS` (comma-separated, e.g. `4.2,5.0`, or `all`) chooses; by default all of them in
CI (`CI=true`) and only the newest locally, where the other two add about half a minute each
(plus a minute each to create their environment the first time).
"""
from __future__ import annotations

import os

from .requirements import CI
from .tools import load_tool

release_envs = load_tool("release_envs")

_chosen = os.environ.get("NEUVOL_BLENDERS", "all" if CI else "5.0")
SERIES: tuple[str, ...] = (tuple(release_envs.BLENDERS) if _chosen == "all"
                           else tuple(s.strip() for s in _chosen.split(",") if s.strip()))
TIMINGS: list[str] = []
