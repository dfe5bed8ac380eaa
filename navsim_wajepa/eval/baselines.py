"""Reference planners of the demo's results table, written to NAVSIM's definitions.

- constant velocity: NAVSIM's ``ConstantVelocityAgent`` keeps the current speed straight
  ahead, ``pose_i = ((i + 1) dt |v|, 0, 0)``;
- ego-status MLP: NAVSIM's ``EgoStatusMLPAgent``, an MLP from the ego status (velocity,
  acceleration, driving command) to the 8 poses, trained with an L1 loss; the same MLP also takes
  other inputs (the study gives it the history poses too: WA-JEPA blind's information).
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import torch
from torch import Tensor, nn


def constant_velocity_trajectory(ego_state: Tensor, num_poses: int = 8, interval: float = 0.5) -> Tensor:
    """``[B, 8]`` ego states (velocity first) -> ``[B, num_poses, 3]`` poses."""
    speed = ego_state[..., :2].float().norm(dim=-1, keepdim=True)  # [B, 1]
    steps = torch.arange(1, num_poses + 1, dtype=torch.float32, device=ego_state.device) * interval
    poses = torch.zeros(*ego_state.shape[:-1], num_poses, 3, device=ego_state.device)
    poses[..., 0] = speed * steps
    return poses


class EgoStatusMLP(nn.Module):
    """NAVSIM's ego-status MLP baseline: 8 -> hidden -> hidden -> hidden -> 8 x 3."""

    def __init__(self, hidden: int = 512, num_poses: int = 8, state_dim: int = 8):
        super().__init__()
        self.num_poses = num_poses
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, num_poses * 3),
        )

    def forward(self, ego_state: Tensor) -> Tensor:
        return self.net(ego_state.float()).view(-1, self.num_poses, 3)


def train_ego_mlp(ego_states: Tensor, trajectories: Tensor, steps: int = 500, lr: float = 1e-3,
                  hidden: int = 256, seed: int = 0, batch_size: int = 64,
                  at_steps: Sequence[int] = (), on_step: Optional[Callable[[int, EgoStatusMLP], None]] = None) -> EgoStatusMLP:
    """Fit the ego-status MLP with an L1 loss (as NAVSIM's baseline) on ``ego_states [N, D]`` (NAVSIM:
    the 8-dim status; any width is accepted) and ``trajectories [N, 8, 3]``. ``on_step(step, model)``
    is called after each optimiser step listed in ``at_steps`` (learning curves); it must not train."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = EgoStatusMLP(hidden=hidden, state_dim=int(ego_states.shape[-1]))
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    n = ego_states.shape[0]
    at = set(int(s) for s in at_steps)
    for step in range(1, steps + 1):
        idx = torch.randint(0, n, (min(batch_size, n),), generator=g)
        loss = (model(ego_states[idx]) - trajectories[idx].float()).abs().mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"ego-status MLP: non-finite L1 loss {loss.item()} at step {step} (seed {seed})")
        opt.zero_grad()
        loss.backward()
        opt.step()
        if on_step is not None and step in at:
            with torch.no_grad():
                on_step(step, model.eval())
            model.train()
    return model.eval()
