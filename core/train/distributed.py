"""Training one asset in several processes, on PyTorch's own engine (torch.distributed).

Started by torchrun, which sets RANK, WORLD_SIZE and the rendezvous address:

    torchrun --nproc-per-node 2 -m neuvol.core.cli compress plume_####.vdb -o plume.nvol ...

(`--nnodes`/`--rdzv-endpoint` spread it over machines that see the same files). Every rank
builds the same network (same seed, then rank 0's weights broadcast), trains on its own share
of the frames (a single volume: all of it, its own random positions) with batch / N samples per
step, so a step sees as many samples as one process would, and the gradients, losses and stop
requests are summed in all-reduces (gloo on CPUs, NCCL on GPUs) so every rank takes the same
steps and keeps the same best epoch. Rank 0 measures the asset and writes it; the others end
when training does.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence, TypeVar

T = TypeVar("T")  # torch is imported only in a distributed run: a lone `neuvol compress` checks for it later


@dataclass(frozen=True)
class Group:
    """This process's place among the training processes."""

    rank: int
    size: int

    @property
    def leader(self) -> bool:
        return self.rank == 0

    def share(self, items: Sequence[T]) -> list[T]:
        """This rank's items of a list every rank sees in the same order (round robin)."""
        return list(items[self.rank::self.size])

    def gather(self, obj) -> list:
        """Every rank's `obj`, in rank order, on every rank."""
        import torch.distributed as dist  # torch: a distributed run only

        out = [None] * self.size
        dist.all_gather_object(out, obj)
        return out

    def sum_(self, t):
        import torch.distributed as dist  # torch: a distributed run only

        dist.all_reduce(t)
        return t

    def broadcast_parameters(self, model) -> None:
        import torch.distributed as dist  # torch: a distributed run only

        for p in model.parameters():
            dist.broadcast(p.data, 0)

    def average_gradients(self, params: list, *extra: float) -> list[float]:
        """Replace each gradient by the mean over ranks, in one all-reduce that also averages
        `extra` scalars (the step's loss and MSE)."""
        import torch  # torch: a distributed run only

        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads] + [torch.tensor(extra, dtype=grads[0].dtype,
                                                                      device=grads[0].device)])
        self.sum_(flat).div_(self.size)
        at = 0
        for p, g in zip(params, grads):
            n = g.numel()
            p.grad = flat[at:at + n].view_as(p)
            at += n
        return flat[at:].tolist()

    def close(self) -> None:
        import torch.distributed as dist  # torch: a distributed run only

        if dist.is_initialized():
            dist.destroy_process_group()


def from_environment(device: str = "auto") -> Group | None:
    """The group torchrun started this process in, joined; None when it runs alone."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return None
    import torch  # torch: a distributed run only
    import torch.distributed as dist  # torch: a distributed run only

    if not dist.is_initialized():
        cuda = device != "cpu" and torch.cuda.is_available()
        if cuda:
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group("nccl" if cuda else "gloo")
    return Group(dist.get_rank(), dist.get_world_size())
