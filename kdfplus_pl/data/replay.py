"""How a method replays its memory while it trains on a domain (``method.replay``), registered by name
like the method parts: how the memory enters the training set and which loader, if any, serves it.

- ``none``: no memory batches (fine-tuning, LwF, EWC).
- ``mix`` (InCloud, KDF; Table I "Mix"): the memory's slots join the current domain's index space, so
  one sampler draws current and memory pairs alike; their positives stay within the memory.
- ``er`` (KDF+; experience replay): a second loader gives a batch of memory pairs beside each current
  batch. ``pairs_er_mix`` is MICL's name for the same data-level scheme.
- ``sample_er`` (CCL): a batch of individual memory clouds beside each current batch.
"""

from __future__ import annotations

from kdfplus_pl.data.datasets import identity_collate
from kdfplus_pl.data.tuples import Csr
from kdfplus_pl.errors import build_registered
from kdfplus_pl.memory.data import (
    MemoryBatchSampler,
    MemoryLoader,
    MemorySampleBatchSampler,
    MixedPairDataset,
    concat_csr,
    memory_positives,
)


class NoReplay:
    name = "none"
    #: The memory's slots are part of the current domain's index space (one sampler, one loader).
    in_index_space = False

    def training_set(self, train_set, positives: Csr, store, memory) -> tuple[object, Csr]:
        """The training set and its positives with the memory in them (unchanged here)."""
        return train_set, positives

    def memory_sampler(self, current_sampler, memory, seed: int):
        """The batch sampler of the loader beside the current one, or None for no second loader."""
        return None

    def memory_loader(self, current_sampler, memory, seed: int, num_workers: int):
        sampler = self.memory_sampler(current_sampler, memory, seed)
        if sampler is None:
            return None
        return MemoryLoader(memory, batch_sampler=sampler, collate_fn=identity_collate, num_workers=num_workers)


class Mix(NoReplay):
    name = "mix"
    in_index_space = True

    def training_set(self, train_set, positives: Csr, store, memory) -> tuple[object, Csr]:
        # Memory slots join the index space; their positives stay within memory (InCloud).
        return MixedPairDataset(train_set, memory), concat_csr(store.positives, memory_positives(memory, memory.stores))


class PairReplay(NoReplay):
    name = "er"

    def memory_sampler(self, current_sampler, memory, seed: int):
        return MemoryBatchSampler(current_sampler, len(memory) // 2, seed=seed)


class MiclPairReplay(PairReplay):
    name = "pairs_er_mix"  # MICL's separate memory batch of pairs: the er sampler


class SampleReplay(NoReplay):
    name = "sample_er"

    def memory_sampler(self, current_sampler, memory, seed: int):
        return MemorySampleBatchSampler(current_sampler, len(memory), seed=seed)


REPLAYS = {cls.name: cls for cls in (NoReplay, Mix, PairReplay, MiclPairReplay, SampleReplay)}


def make_replay(name: str):
    return build_registered(REPLAYS, name, {}, "method.replay")
