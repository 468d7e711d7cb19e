"""A check that a forward makes no tensor off its input's device.

On a CPU-only machine a forward that calls ``torch.zeros(n)`` without ``device=`` gives the
same numbers as a correct one, so comparing outputs cannot catch it; on a GPU it is a
device-mismatch error or a silent host round trip. ``DeviceAudit`` is a ``TorchFunctionMode``
that sees every torch call and records, by the project's call site, the factory calls whose
``device`` is not the expected one and the calls that copy a tensor to the host. The meta
device was tried first and does not work here: ``bincount`` has no meta kernel.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torch import Tensor
from torch.overrides import TorchFunctionMode

ROOT = Path(__file__).resolve().parents[2]
_PROJECT = tuple(str(ROOT / d) + "/" for d in ("model", "pipeline"))
_TORCH = str(Path(torch.__file__).parent) + "/"
_HERE = str(Path(__file__).resolve())

FACTORIES = {torch.zeros, torch.ones, torch.empty, torch.full, torch.arange, torch.tensor,
             torch.eye, torch.linspace, torch.rand, torch.randn, torch.randint,
             torch.scalar_tensor, torch.as_tensor}
# ``bool()``/``int()``/``float()`` of a tensor wait for the device as ``.item()`` does.
HOST_COPIES = {Tensor.cpu, Tensor.numpy, Tensor.item, Tensor.tolist, Tensor.__bool__,
               Tensor.__int__, Tensor.__float__}


def _call_site() -> str | None:
    """``file:line in function`` of the project frame that made the call (None: torch)."""
    frame = sys._getframe(2)
    while frame is not None:
        name = frame.f_code.co_filename
        if name == _HERE or name.startswith(_TORCH + "overrides"):
            frame = frame.f_back
            continue
        if name.startswith(_PROJECT):
            return f"{Path(name).relative_to(ROOT)}:{frame.f_lineno} in {frame.f_code.co_name}"
        return None
    return None


class DeviceAudit(TorchFunctionMode):
    """Records factory calls off ``device`` and host copies made by project code."""

    def __init__(self, device: torch.device | str) -> None:
        super().__init__()
        self.device = torch.device(device)
        self.factories: list[str] = []
        self.host_copies: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES:
            given = kwargs.get("device")
            follows_tensor = func is torch.as_tensor and isinstance(args[0], Tensor)
            if not follows_tensor and (given is None or torch.device(given) != self.device):
                site = _call_site()
                if site is not None:
                    self.factories.append(f"{site} torch.{func.__name__}(device={given})")
        elif func in HOST_COPIES:
            site = _call_site()
            if site is not None:
                self.host_copies.append(f"{site} Tensor.{func.__name__}")
        return func(*args, **kwargs)


# Sizes that depend on the data (a neighbour table's width) must reach the host once per
# graph, as ``nonzero`` does; these are the only scalar syncs a forward may make.
SIZING_SYNCS = ("in _padded_groups",)


def unexpected_host_copies(audit: DeviceAudit) -> list[str]:
    """The audit's host copies other than ``SIZING_SYNCS``."""
    return [c for c in audit.host_copies if not any(s in c for s in SIZING_SYNCS)]
