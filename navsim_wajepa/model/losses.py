"""The paper's training losses, one function per equation: L_future (= L_Stage1), L_act and L_Stage2."""

from __future__ import annotations

from typing import Optional

import torch.nn.functional as F
from torch import Tensor

from .masking import masked_mse


def future_loss(pred: Tensor, target: Tensor, mask: Optional[Tensor] = None) -> Tensor:
    """Eq. L_future (= L_Stage1): (1/N) || Z_hat_future - sg(Z*_future) ||_2^2 over the N future
    tokens in the loss (the masked ones; every future token under Full-mask)."""
    target = target.detach()
    if mask is None:
        return F.mse_loss(pred.float(), target.float())
    return masked_mse(pred.float(), target.float(), mask)


def action_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Eq. L_act: (1/K) sum_k || y_hat_k - y_k ||_2^2 in the normalised action space (mean over
    the 3 channels as well, so the scale does not depend on the action width)."""
    return F.mse_loss(pred.float(), target.float())


def stage2_total_loss(l_future: Tensor, l_act: Tensor, lambda_future: float, lambda_act: float) -> Tensor:
    """Eq. L_Stage2 = lambda_future L_future + lambda_act L_act."""
    return lambda_future * l_future + lambda_act * l_act
