"""Where our own trainers, encoders and policies compute: the runtime `device` key (`auto` = CUDA when present).

Data stays on the CPU (datasets, feature caches, saved weights); a trainer moves its model and each minibatch
to the device, and hands the model back on the CPU, so what is saved and what evaluation loads is the same on
every machine. Results on a GPU differ from the CPU's in the last bits (like a different thread count), which
is why the key is runtime and not hashed.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import torch

from dreamfoca.errors import UserFacingError

DEVICES = "auto, cpu, cuda or cuda:N"


class DeviceError(UserFacingError, ValueError):
    """A device that this machine does not have; the message names it and the fix."""


def resolve(name: str | torch.device | None) -> torch.device:
    """`auto` (or None): the first CUDA device when torch sees one, else the CPU; `cpu`, `cuda`, `cuda:N` as
    named, checked against what this machine has. Under Ray a task sees only the GPUs it was given."""
    if isinstance(name, torch.device):
        return name
    name = "auto" if name is None else str(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not re.fullmatch(r"cpu|cuda(:\d+)?", name):
        raise DeviceError(f"device={name!r} is not one of {DEVICES}; set device=auto")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"device={name} but torch sees no CUDA GPU here; set device=auto or device=cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise DeviceError(f"device={name} but this machine has {torch.cuda.device_count()} CUDA GPU(s); "
                              f"set device=cuda:0 or device=auto")
    return device


def to_device(obj: Any, device: torch.device) -> Any:
    """Every tensor in `obj` (a tensor, or tuples / lists / dicts / dataclass-free containers of them) on `device`;
    everything else as it is."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):  # a NamedTuple batch
        return type(obj)(*(to_device(v, device) for v in obj))
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_device(v, device) for v in obj)
    if isinstance(obj, Mapping):
        return {k: to_device(v, device) for k, v in obj.items()}
    if hasattr(obj, "__dataclass_fields__"):
        import dataclasses

        return dataclasses.replace(obj, **{f.name: to_device(getattr(obj, f.name), device)
                                           for f in dataclasses.fields(obj) if f.init})
    return obj
