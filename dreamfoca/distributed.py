"""Where this process stands in a torch.distributed group (torchrun / accelerate launch), for the runner
and the trainer alike."""

from __future__ import annotations


def world() -> tuple[int, int]:
    """(rank, world size) of the running process group, (0, 1) without one."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def barrier() -> None:
    """Wait for every rank; a no-op outside a process group."""
    import torch.distributed as dist

    if world()[1] > 1:
        dist.barrier()
