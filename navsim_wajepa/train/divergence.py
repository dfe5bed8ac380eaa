"""A diverged run is an error, never a success: the loss of every training step is checked, and a
NaN or infinite one stops the run with ``NonFiniteLossError`` naming the step and the loss terms
that are not finite (Stage 1 in ``Stage1Module.training_step``, Stage 2 in the agent's
``compute_loss``, which NAVSIM's loop calls for every batch)."""

from __future__ import annotations

from typing import Mapping, Optional

import torch


class NonFiniteLossError(RuntimeError):
    """A training loss that is NaN or infinite: the run diverged (or its inputs hold NaN)."""


def check_finite_loss(loss: torch.Tensor, where: str, terms: Optional[Mapping[str, object]] = None) -> None:
    """Raise ``NonFiniteLossError`` if ``loss`` is not finite; ``where`` names the run and step, and the
    message lists the non-finite terms of ``terms`` (the logged loss terms), so that a user sees
    which part diverged. One device sync per call."""
    if bool(torch.isfinite(loss.detach()).all()):
        return
    bad = []
    for name, value in (terms or {}).items():
        tensor = torch.as_tensor(value.detach() if isinstance(value, torch.Tensor) else value, dtype=torch.float64)
        if not bool(torch.isfinite(tensor).all()):
            bad.append(name)
    detail = f"; non-finite terms: {', '.join(bad)}" if bad else ""
    raise NonFiniteLossError(f"{where}: the loss is {float(loss.detach().float().mean())}{detail}. The run diverged "
                             "(try a lower learning rate) or its inputs hold NaN; no checkpoint of this step is written")


__all__ = ["NonFiniteLossError", "check_finite_loss"]
