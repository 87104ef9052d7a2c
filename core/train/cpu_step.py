"""The trainer's step on the CPU: forward, loss and backward in one fused numba kernel per thread
(core/cpu_kernels/train_step.py), the gradients handed to PyTorch's optimiser as the parameters' `.grad`.

Autograd's step is a chain of memory-bound passes over the batch (the latent scatter, the
gather, element-wise products: ~85 % of its time, benchmarks/results/cpu/results.md); here each tile of
samples stays in cache from the encoding to its gradients. PyTorch keeps everything around the
step — the parameters, Adam, the schedule, checkpoints, the all-reduce of a distributed run — so
the trainer's semantics do not depend on which step runs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..cpu_kernels import train_step
from ..cpu_kernels.forward import ACT_IDS, layer_layout
from ..model.torch_fvsrn import FVSRN
from ..util.threads import pool

_HALF = np.arange(1 << 16, dtype=np.uint16).view(np.float16).astype(np.float32)


@dataclass
class Batch:
    """A batch ready for the kernels: the samples' arrays (empty where a single volume has
    none), their order by latent cell, each thread's share (cuts) and latent rows (own: first
    and last row it writes, rows below the first it shares with earlier threads)."""

    u: np.ndarray
    frame: np.ndarray
    key: np.ndarray
    wkey: np.ndarray
    tn: np.ndarray
    order: np.ndarray
    cuts: list[int]
    own: list[tuple[int, int, int]]


class FusedStep:
    """One training step's gradients for `model` against `volume`, a (S, Z, Y, X) tensor of
    resident frames in its source dtype (read at each call, so a rotating working set may refill
    it in place), split over `threads` threads."""

    def __init__(self, model: FVSRN, volume: torch.Tensor, value_range: tuple[float, float], loss: str,
                 threads: int):
        self.model, self.volume, self.l2 = model, volume, loss == "l2"
        lo, hi = value_range
        self.lo, self.inv = np.float32(lo), np.float32(1.0 / (hi - lo))
        cfg = model.cfg
        self.m, self.act = cfg.fourier_features, ACT_IDS[cfg.activation]
        self.res = np.array(cfg.latent_res, dtype=np.int64)
        self.dims = np.array(volume.shape[:0:-1], dtype=np.int64)  # (X, Y, Z)
        layers = list(model.layers)
        shapes = [(layer.out_features, layer.in_features) for layer in layers]
        self.layout = layer_layout(shapes)
        self.w = np.empty(sum(o * i for o, i in shapes), np.float32)
        self.wt = np.empty_like(self.w)
        self.b = np.empty(sum(o for o, _ in shapes), np.float32)
        self.threads = max(1, threads)
        keys, texels, nfeat = model.latent.shape
        self.gw = np.zeros((self.threads, self.w.size), np.float32)
        self.gb = np.zeros((self.threads, self.b.size), np.float32)
        self.gtab = np.zeros((keys * texels, nfeat), np.float32)
        self.priv = [np.zeros((0, nfeat), np.float32) for _ in range(self.threads)]  # grown on demand
        self.stats = np.zeros((self.threads, 2), np.float64)
        # The shared latent gradient and thread 0's weight gradients (summed into) are the
        # parameters' gradients.
        views = {id(model.latent): torch.from_numpy(self.gtab).view(model.latent.shape)}
        for (o, i, woff, boff), layer in zip(self.layout, layers):
            views[id(layer.weight)] = torch.from_numpy(self.gw[0, woff:woff + o * i]).view(o, i)
            views[id(layer.bias)] = torch.from_numpy(self.gb[0, boff:boff + o])
        self.grads = [(p, views[id(p)]) for p in model.parameters()]

    def warm_up(self) -> None:
        """Compile the kernels for this volume's dtype (numba caches them on disk) on a few
        fixed samples, so a time limit bounds training, not the first run's compilation."""
        self(self.plan(torch.full((8, 3), 0.5)))

    def _pack(self) -> None:
        for (o, i, woff, boff), layer in zip(self.layout, self.model.layers):
            wv = layer.weight.detach().numpy()
            self.w[woff:woff + o * i] = wv.reshape(-1)
            self.wt[woff:woff + o * i] = wv.T.reshape(-1)
            self.b[boff:boff + o] = layer.bias.detach().numpy()

    def plan(self, u: torch.Tensor, frame: torch.Tensor | None = None, key: torch.Tensor | None = None,
             wkey: torch.Tensor | None = None, tn: torch.Tensor | None = None) -> "Batch":
        """The samples u (N, 3) (frame: each sample's frame of the volume; key, wkey, tn: its
        keyframe pair and time input) sorted and shared out between the threads. Independent of
        the parameters, so the trainer plans the next batch while Adam updates them."""
        empty_i, empty_f = np.empty(0, np.int64), np.empty(0, np.float32)

        def arr(t, empty):
            return empty if t is None else np.ascontiguousarray(t.detach().numpy())

        un = np.ascontiguousarray(u.detach().numpy(), dtype=np.float32)
        fr, ky = arr(frame, empty_i), arr(key, empty_i)
        n = un.shape[0]
        keys = np.empty(n, np.uint16)
        train_step.sort_keys(un, fr, self.res, keys)
        order = np.argsort(keys, kind="stable")  # a radix sort for 16-bit keys
        cuts = [n * k // self.threads for k in range(self.threads + 1)]
        # Sorted, each thread's samples cover one stretch of the latent table: thread k owns
        # the rows up to its last, and rows it shares with earlier threads go to a buffer of
        # its own, added in afterwards (the table has 8 + 16 corners' worth of overlap).
        rows, keyframes = self.gtab.shape[0], self.model.latent.shape[0]
        own = []
        for k in range(self.threads):
            first, last = train_step.row_span(un, order[cuts[k]:cuts[k + 1]], ky, self.res, keyframes)
            lo_k = 0 if k == 0 else own[-1][1] + 1
            hi_k = rows - 1 if k == self.threads - 1 else max(last, lo_k - 1)
            own.append((lo_k, hi_k, max(0, lo_k - first)))
        return Batch(un, fr, ky, arr(wkey, empty_f), arr(tn, empty_f), order, cuts, own)

    def __call__(self, batch: "Batch", table: torch.Tensor | None = None) -> tuple[float, float]:
        """Set every parameter's .grad to d loss / d parameter for a planned batch, the loss
        being the mean over its samples. Returns the mean loss and MSE. `table`: the latent
        values the forward pass sees instead of the parameter's (quantisation-aware training,
        core/train/latent_rate.py), their gradient going to the parameter unchanged."""
        self._pack()
        un, fr, ky, wk, tt, order, cuts, own = (batch.u, batch.frame, batch.key, batch.wkey, batch.tn,
                                                batch.order, batch.cuts, batch.own)
        n = un.shape[0]
        vol = self.volume.detach().numpy()
        lut = np.empty(0, np.float32)
        if vol.dtype == np.float16:
            vol, lut = vol.view(np.uint16), _HALF
        vol = vol.reshape(-1)
        tab = (self.model.latent if table is None else table).detach().numpy().reshape(self.gtab.shape)
        keyframes = self.model.latent.shape[0]
        inv_n = np.float32(1.0 / n)
        for k, (_, _, shared) in enumerate(own):
            if self.priv[k].shape[0] < shared:
                self.priv[k] = np.zeros((shared, self.gtab.shape[1]), np.float32)

        def run(k: int) -> None:
            lo_k, hi_k, shared = own[k]
            train_step.train_step(
                un, order[cuts[k]:cuts[k + 1]], ky, wk, tt, fr, vol, self.dims, lut, self.lo, self.inv, self.m,
                self.res, tab, keyframes, self.w, self.wt, self.b, self.layout, self.act, self.l2, inv_n,
                self.gw[k], self.gb[k], self.gtab, lo_k, hi_k, self.priv[k][:shared], self.stats[k])

        others = [pool().submit(run, k) for k in range(1, self.threads)]
        run(0)
        for f in others:
            f.result()
        for k in range(1, self.threads):
            self.gw[0] += self.gw[k]
            self.gb[0] += self.gb[k]
            lo_k, _, shared = own[k]
            self.gtab[lo_k - shared:lo_k] += self.priv[k][:shared]
        for p, g in self.grads:
            p.grad = g
        total = self.stats.sum(0)
        return float(total[1] if self.l2 else total[0]) / n, float(total[1]) / n
