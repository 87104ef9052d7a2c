"""CLI commands of the CUDA backend (wired into core/cli/commands.py by `add_commands`)."""
from __future__ import annotations

import json
import sys

from ..backends.cuda_check import format_table, run_check
from ..backends.cuda_driver import cuda_status
from ..backends.cuda_variants import DEFAULT_ARCHS
from ..backends.nvrtc import nvrtc_version
from ..errors import BackendUnavailable, NeuvolError


def add_commands(subparsers) -> None:
    """Register `cuda-check` on an argparse subparsers object."""
    p = subparsers.add_parser("cuda-check", help="compile every CUDA kernel variant with NVRTC (no GPU needed) "
                                                 "and report registers, shared memory, spills, tensor-core use")
    p.add_argument("--arch", default=",".join(DEFAULT_ARCHS), help="comma-separated targets, e.g. sm_80,sm_90")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.add_argument("--no-cache", action="store_true", help="recompile even when the cache holds the image")
    p.set_defaults(func=cmd_cuda_check)


def cmd_cuda_check(args) -> int:
    archs = [a.strip() for a in args.arch.split(",") if a.strip()]
    if not archs:
        raise NeuvolError("--arch needs at least one architecture, e.g. sm_90")
    try:
        version = nvrtc_version()
    except BackendUnavailable as e:
        raise NeuvolError(f"cuda-check: {e}") from None
    results = run_check(archs, use_cache=not args.no_cache)
    failed = [r for r in results if not r.ok]
    gpu_ok, gpu = cuda_status()
    if args.json:
        json.dump({"nvrtc": version, "archs": archs, "gpu": gpu if gpu_ok else None, "variants": len(results),
                   "failed": len(failed), "results": [r.row() for r in results]}, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(format_table(results))
        print(f"NVRTC {version}: {len(results) - len(failed)}/{len(results)} variants ok"
              f"; GPU: {gpu if gpu_ok else 'none (' + gpu + ')'}")
    for r in failed:
        print(f"neuvol: cuda-check: {r.variant.name} {r.arch}: {'; '.join(r.problems)}", file=sys.stderr)
    return 1 if failed else 0
