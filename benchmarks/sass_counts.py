"""What the compiled kernels would cost on an H100: SASS instructions per sample by class, from
NVIDIA's disassembler (PyPI `nvidia-cuda-nvdisasm`) on the NVRTC cubins of the default network
(3x32, F = 16), and the 1024² DVR frame time they predict. A PREDICTION from instruction counts
and published per-SM throughputs, not a measurement (no GPU was available); needs NVRTC, no GPU.

    .venv/bin/python benchmarks/sass_counts.py [--arch sm_90] [--samples-from bonsai]

Method. The point-sampling kernel's body is one network evaluation of 32 samples by one warp, so
its static SASS (warp instructions) divided by 32 is the network's cost per sample; the render
kernels' static SASS over 32 adds the marching, the transfer function and, where shading is on,
the gradient (their ray set-up in float64, once per ray, is counted as if per sample: an upper
bound). Each class of instruction goes to its unit at the throughput NVIDIA publishes for
compute capability 9.0 (CUDA C++ Programming Guide, "Throughput of Native Arithmetic
Instructions"; H100 whitepaper for the tensor cores):

| class | results per clock per SM | warp instructions per clock per SM |
|---|---|---|
| HMMA.16816 (2048 FMA) | 2048 FMA (989 TFLOPS fp16 dense, 132 SMs, 1.83 GHz) | 1 |
| FFMA/FADD/FMUL (fp32) | 128 | 4 |
| MUFU (sin, cos, rcp, rsqrt, ...) | 16 | 0.5 |
| LDS (32-bit shared loads) | 32 banks x 4 B | 1 |
| TEX (3D trilinear fetch) | not published; assumed 4 texels, i.e. a quad | 0.125 |
| everything else | 4 schedulers, one instruction each | 4 |

The cycles per sample are those of the busiest unit, at least the issue time (all instructions
over 4 schedulers); the frame time is cycles/sample x samples / (132 SMs x 1.83 GHz, the clock
of the whitepaper's H100 SXM5 throughputs). Samples per frame come from the CPU reference renderer on a real 256³ volume (the
bonsai grid, the default view of `neuvol render`, step 0.5, skipping and early termination),
scaled to 1024²: the kernel marches the same lattice. Warps run until their slowest ray ends, so
the true count is higher by the divergence inside each 8x4 tile (not modelled).
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT.parent))

from neuvol.core.backends.cuda_variants import KernelVariant, fitted  # noqa: E402
from neuvol.core.backends.nvrtc import compile_variant  # noqa: E402

CLASSES = ("HMMA", "FFMA", "MUFU", "LDS", "TEX", "other")
PER_CLOCK = {"HMMA": 1.0, "FFMA": 4.0, "MUFU": 0.5, "LDS": 1.0, "TEX": 0.125}  # warp instructions / clk / SM
SMS, CLOCK_HZ = 132, 1.83e9
VARIANTS = {
    "sample (network only)": KernelVariant("sample", 32, 3, 16, "snakealt", "none"),
    "render DVR": KernelVariant("render", 32, 3, 16, "snakealt", "none", "dvr"),
    "render DVR shaded (adjoint)": KernelVariant("render", 32, 3, 16, "snakealt", "adjoint", "dvr"),
    "render iso (fd)": KernelVariant("render", 32, 3, 16, "snakealt", "fd", "iso"),
}


def nvdisasm() -> str:
    import nvidia

    for base in map(Path, nvidia.__path__):
        for found in base.glob("*/bin/nvdisasm"):
            return str(found)
    raise SystemExit("nvdisasm not found: pip install nvidia-cuda-nvdisasm (requirements.txt)")


def classify(opcode: str) -> str:
    op = opcode.split(".")[0]
    if op == "HMMA":
        return "HMMA"
    if op in ("FFMA", "FADD", "FMUL", "FMNMX", "FSEL", "FSETP", "FCHK"):
        return "FFMA"
    if op == "MUFU":
        return "MUFU"
    if op in ("LDS", "LDSM"):
        return "LDS"
    if op in ("TEX", "TLD", "TLD4", "TXD", "TXQ", "TMML"):
        return "TEX"
    return "other"


def sass_counts(v: KernelVariant, arch: str) -> Counter:
    kernel = compile_variant(fitted(v), arch)
    with tempfile.NamedTemporaryFile(suffix=".cubin") as f:
        f.write(kernel.cubin)
        f.flush()
        text = subprocess.run([nvdisasm(), "-c", f.name], capture_output=True, text=True, check=True).stdout
    counts: Counter = Counter()
    for line in text.splitlines():
        m = re.match(r"\s*/\*[0-9a-f]+\*/\s+(?:@!?U?P\w+\s+)?([A-Z][A-Z0-9_.]+)", line)
        if m and not m.group(1).startswith("NOP"):
            counts[classify(m.group(1))] += 1
    return counts


def cycles_per_sample(counts: Counter) -> float:
    """Cycles per sample of one SM: the busiest unit, at least the issue time (warp = 32 samples)."""
    per_unit = [counts[c] / PER_CLOCK[c] for c in PER_CLOCK]
    issue = sum(counts.values()) / 4.0
    return max(max(per_unit), issue) / 32.0


def samples_per_frame(volume: str) -> float:
    """Samples the CPU reference marches for a 1024² DVR frame of a real 256³ volume (measured at
    128², scaled by the pixel count)."""
    import numpy as np

    from neuvol.core.render.camera import Camera
    from neuvol.core.cli.render import box_centre_and_radius
    from neuvol.core.render.field import GridField
    from neuvol.core.render.cpu_renderer import RenderSettings, render
    from neuvol.core.render.transfer import resolve_tf
    from neuvol.core.volume.volume import Volume

    path = ROOT / f"../shared/data/volumes/{volume}_256x256x256_uint8.raw"
    data = np.fromfile(path, dtype=np.uint8).reshape(256, 256, 256)
    vol = Volume(data, source=str(path))
    box = vol.normalised_to_world()
    centre, radius = box_centre_and_radius(box)
    cam = Camera.orbit(30, 20, 3.0 * radius, 40.0, 128, 128, target=centre)
    result = render(GridField.from_volume(vol), cam, resolve_tf("bone"), RenderSettings(step=0.5), box)
    return result.samples * (1024 * 1024) / (128 * 128)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", default="sm_90")
    parser.add_argument("--samples-from", default="bonsai", help="a 256³ shared volume for the sample count")
    args = parser.parse_args()
    samples = samples_per_frame(args.samples_from)
    print(f"PREDICTION (instruction counts x published H100 throughputs; not measured), {args.arch}, "
          f"default network 3x32 F=16; {samples / 1e6:.1f} M samples per 1024² frame ({args.samples_from})")
    header = f"{'kernel':30s}" + "".join(f"{c:>8s}" for c in CLASSES) + f"{'cyc/smp':>9s}{'ms/frame':>10s}"
    print(header)
    print("-" * len(header))
    for name, v in VARIANTS.items():
        counts = sass_counts(v, args.arch)
        cyc = cycles_per_sample(counts)
        ms = cyc * samples / (SMS * CLOCK_HZ) * 1e3
        print(f"{name:30s}" + "".join(f"{counts[c] / 32:8.2f}" for c in CLASSES) + f"{cyc:9.2f}{ms:10.2f}")
    print("columns: warp instructions per sample by class (static SASS / 32 samples per warp)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
