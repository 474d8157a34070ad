"""Pair batch sampler with the growing batch (InCloud / MinkLoc3D), stateful for resume.

Every batch is made of (element, positive) pairs so that each anchor has a
positive in the batch: an epoch walks a seeded permutation of the training
clouds; each unused cloud takes a random unused positive (any positive when
all are used); clouds without positives are skipped; a batch is flushed once it
holds ``batch_size`` clouds and the last short batch is kept if it holds at
least 4. The order of epoch ``e`` depends only on (seed, e, batch size), and
the state (the epoch's batches and the position in them) is checkpointed, so a
mid-epoch resume replays exactly the batches that were left.

The batch size starts at 16 and grows ×1.4 (capped at 256) when fewer than 70%
of an epoch's triplets were active: see :class:`kdfplus_pl.callbacks.BatchExpansion`.
That trigger comes from the InCloud / MinkLoc3D code, not from the paper.

Under DDP (:meth:`PairBatchSampler.set_distributed`) every rank plans the same epoch and takes every
``world``-th batch from its rank on, cut to the same count on every rank (DDP needs equal steps):
the batch size is per rank, so the global batch is ``world`` × it, mined within each rank's part.
Lightning's own DistributedSampler cannot go into a batch sampler, so the protocol switches it off.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from torch.utils.data import DataLoader, Sampler

from kdfplus_pl.data.tuples import Csr


class PairBatchSampler(Sampler[list[int]]):
    def __init__(self, positives: Csr, batch_size: int, seed: int):
        self.positives = positives
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.epoch = 0
        self._cache: tuple[tuple[int, int], list[list[int]]] | None = None
        self._resume: dict[str, Any] | None = None
        self._active: tuple[int, list[list[int]], int] | None = None
        self.rank, self.world_size = 0, 1

    def set_distributed(self, rank: int, world_size: int) -> None:
        """This process's share of every epoch: batches rank, rank + world, … (the same count on every rank)."""
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is outside a world of {world_size}")
        self.rank, self.world_size = int(rank), int(world_size)

    def global_index(self, k: int) -> int:
        """The position in the whole epoch's plan of this rank's k-th batch (seeds per-batch draws apart)."""
        return self.rank + k * self.world_size

    def _share(self, batches: list[list[int]]) -> list[list[int]]:
        if self.world_size == 1:
            return batches
        n = len(batches) // self.world_size
        return batches[self.rank : n * self.world_size : self.world_size]

    def set_epoch(self, epoch: int) -> None:
        # Lightning calls this at every epoch start (it looks for set_epoch on the batch sampler).
        self.epoch = int(epoch)

    def batches_for(self, epoch: int, batch_size: int) -> list[list[int]]:
        key = (epoch, batch_size)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        rng = np.random.default_rng([self.seed, epoch])
        counts = self.positives.counts()
        unused = counts > 0  # clouds without positives never enter a batch
        batches: list[list[int]] = []
        current: list[int] = []
        for a in rng.permutation(len(counts)):
            if not unused[a]:
                continue
            unused[a] = False
            pos = self.positives.row(a)
            free = pos[unused[pos]]
            p = int(free[rng.integers(len(free))]) if len(free) else int(pos[rng.integers(len(pos))])
            unused[p] = False
            current += [int(a), p]
            if len(current) >= batch_size:
                batches.append(current)
                current = []
        if len(current) >= 4:
            batches.append(current)
        self._cache = (key, batches)
        return batches

    def _pending(self) -> tuple[list[list[int]], int]:
        r = self._resume
        if r is not None and r["epoch"] == self.epoch:
            return self._share(r["batches"]), r["position"]
        return self._share(self.batches_for(self.epoch, self.batch_size)), 0

    def plan(self) -> tuple[list[list[int]], int]:
        """(batches, first position) of the epoch being iterated or about to be; read by the memory sampler."""
        if self._active is not None and self._active[0] == self.epoch:
            return self._active[1], self._active[2]
        return self._pending()

    def __iter__(self) -> Iterator[list[int]]:
        batches, start = self._pending()
        self._resume = None
        self._active = (self.epoch, batches, start)
        yield from batches[start:]

    def __len__(self) -> int:
        # The whole epoch, also when resuming inside it: Lightning counts the restored batch index
        # against this length, so the remaining length would end a resumed epoch early.
        batches, _ = self._pending()
        return len(batches)

    def state_dict(self, position: int = 0) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "epoch": self.epoch,
            "batch_size": self.batch_size,
            "batches": self.batches_for(self.epoch, self.batch_size),
            "position": int(position),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.seed = int(state["seed"])
        self.epoch = int(state["epoch"])
        self.batch_size = int(state["batch_size"])
        self._resume = {
            "epoch": self.epoch,
            "batches": [list(b) for b in state["batches"]],
            "position": int(state["position"]),
        }


class StatefulPairLoader(DataLoader):
    """A DataLoader whose state Lightning saves in checkpoints (it has state_dict/load_state_dict).

    ``position_fn`` reports how many batches of the current epoch the training
    loop has processed: the sampler itself runs ahead by the prefetched
    batches, so its own count would skip batches on resume.
    """

    def __init__(self, *args, position_fn: Callable[[], int] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self._position_fn = position_fn or (lambda: 0)

    def state_dict(self) -> dict[str, Any]:
        return self.batch_sampler.state_dict(position=self._position_fn())

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.batch_sampler.load_state_dict(state)
