"""The fan-in runner: ``pb.distribute(model, loss_fn, placement="auto")`` (``parallel_backbones.api``).

The names below are imported on first use, so that ``import parallel_backbones.model`` (the models, which
import no ``torch.distributed``) stays cheap.
"""

from __future__ import annotations

from typing import Any

__all__ = ["DistributedModel", "FanInError", "PlacementError", "distribute"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from parallel_backbones import api

        return getattr(api, name)
    raise AttributeError(f"module 'parallel_backbones' has no attribute {name!r}")
