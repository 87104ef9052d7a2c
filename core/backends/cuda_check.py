"""`neuvol cuda-check`: compile every kernel variant the product can request, for each target
architecture, and report what the compiler says about it. Needs NVRTC, not a GPU, so CI proves
that the kernels build without spills and use the tensor cores.
"""
from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

from ..errors import KernelCompileError
from .cuda_variants import SMEM_BUDGET, KernelVariant, check_variants
from .nvrtc import CompiledKernel, compile_variant


@dataclass
class CheckResult:
    variant: KernelVariant
    arch: str
    kernel: CompiledKernel | None
    error: str = ""

    @property
    def problems(self) -> list[str]:
        if self.kernel is None:
            return [self.error]
        k, out = self.kernel, []
        if k.spill_stores or k.spill_loads:
            out.append(f"spills {k.spill_stores} B stored / {k.spill_loads} B loaded")
        if k.stack_bytes:
            out.append(f"{k.stack_bytes} B stack frame (local memory)")
        if not k.tensor_cores:
            out.append("no tensor-core instructions (mma.sync / wmma.mma) in the PTX")
        if k.dynamic_smem > SMEM_BUDGET:
            out.append(f"{k.dynamic_smem} B shared memory exceeds {SMEM_BUDGET}")
        return out

    @property
    def ok(self) -> bool:
        return not self.problems

    def row(self) -> dict:
        d = self.kernel.summary() if self.kernel is not None else {"variant": self.variant.name, "arch": self.arch}
        d.update(ok=self.ok, problems=self.problems)
        return d


def _one(v: KernelVariant, arch: str, use_cache: bool) -> CheckResult:
    try:
        return CheckResult(v, arch, compile_variant(v, arch, use_cache))
    except KernelCompileError as e:
        return CheckResult(v, arch, None, f"{e}\n{e.log}")
    except RuntimeError as e:  # a layout/struct mirror disagreeing with the kernel
        return CheckResult(v, arch, None, str(e))


def _job(args: tuple[KernelVariant, str, bool]) -> CheckResult:
    return _one(*args)


def run_check(archs: list[str], variants: list[KernelVariant] | None = None, use_cache: bool = True,
              workers: int = 0) -> list[CheckResult]:
    """Compile variants x archs, one process per core (the NVRTC bindings hold the GIL)."""
    variants = check_variants() if variants is None else variants
    jobs = [(v, a, use_cache) for a in archs for v in variants]
    workers = min(workers or os.cpu_count() or 1, len(jobs))
    if workers <= 1:
        return [_job(j) for j in jobs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_job, jobs))


def format_table(results: list[CheckResult]) -> str:
    head = f"{'variant':<52} {'arch':<6} {'regs':>4} {'smem':>7} {'spill':>5} {'TC':>3}  status"
    lines = [head, "-" * len(head)]
    for r in results:
        k = r.kernel
        if k is None:
            lines.append(f"{r.variant.name:<52} {r.arch:<6} {'-':>4} {'-':>7} {'-':>5} {'-':>3}  FAILED: {r.error.splitlines()[0]}")
            continue
        status = "ok" if r.ok else "FAILED: " + "; ".join(r.problems)
        lines.append(f"{r.variant.name:<52} {r.arch:<6} {k.registers:>4} {k.dynamic_smem + k.static_smem:>7} "
                     f"{k.spill_stores + k.spill_loads:>5} {'yes' if k.tensor_cores else 'no':>3}  {status}")
    return "\n".join(lines)
