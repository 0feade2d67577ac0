"""Multi-process training on PyTorch's own engine: torchrun + DistributedDataParallel.

``torchrun --nproc_per_node N -m wmgen.cli train ...`` sets RANK/WORLD_SIZE/LOCAL_RANK;
this module turns them into a process group (NCCL on GPUs, gloo on CPUs, so a
2-process CPU run is testable). Only rank 0 writes checkpoints and logs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as tdist


@dataclass
class DistributedContext:
    enabled: bool = False
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @classmethod
    def from_env(cls) -> "DistributedContext":
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
        if torch.cuda.is_available():
            torch.cuda.set_device(local)
            device, backend = torch.device("cuda", local), "nccl"
        else:
            device, backend = torch.device("cpu"), "gloo"
        if not tdist.is_initialized():
            tdist.init_process_group(backend=backend)
        return cls(True, rank, world, local, device)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def wrap(self, model: torch.nn.Module, find_unused: bool = False) -> torch.nn.Module:
        if not self.enabled:
            return model
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.local_rank] if self.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=ids, find_unused_parameters=find_unused)

    def barrier(self) -> None:
        if self.enabled:
            tdist.barrier()

    def barrier_if_needed(self, step: int, every: int, last: int) -> None:
        """Keep ranks together around rank 0's checkpoint writes."""
        if self.enabled and (step % every == 0 or step == last):
            tdist.barrier()

    def shutdown(self) -> None:
        if self.enabled and tdist.is_initialized():
            tdist.destroy_process_group()
