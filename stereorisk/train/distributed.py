"""One process per device under ``torchrun``: the process context, a sampler that can start
mid-epoch (exact resume), and a parameter checksum that proves the ranks agree."""

from __future__ import annotations

import hashlib
import itertools
import os
from dataclasses import dataclass
from typing import Iterator

import torch
import torch.distributed as dist
from torch.utils.data import Dataset, DistributedSampler


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @staticmethod
    def from_env() -> "DistContext":
        """Set up ``torch.distributed`` when launched by ``torchrun`` (NCCL on GPU, gloo on CPU)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        cuda = torch.cuda.is_available()
        device = torch.device("cuda", local) if cuda else torch.device("cpu")
        if cuda:
            torch.cuda.set_device(device)
        if world > 1 and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if cuda else "gloo")
        rank = dist.get_rank() if world > 1 else 0
        return DistContext(rank, world, local, device)


class ResumableSampler(DistributedSampler):
    """``DistributedSampler`` over keys ``epoch * len + i`` that can start at a sample offset."""

    def __init__(self, dataset: Dataset, ctx: DistContext, seed: int) -> None:
        super().__init__(dataset, num_replicas=ctx.world, rank=ctx.rank, shuffle=True, seed=seed, drop_last=True)
        self.start = 0

    def __iter__(self) -> Iterator[int]:
        offset = self.epoch * len(self.dataset)
        return itertools.islice((offset + i for i in super().__iter__()), self.start, None)

    def __len__(self) -> int:
        return super().__len__() - self.start


def parameter_checksum(model: torch.nn.Module) -> str:
    """SHA-256 of all parameters' bytes (identical weights <=> identical checksum)."""
    h = hashlib.sha256()
    for p in model.parameters():
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
