"""Is the world model learning? A frozen-feature probe of the encoder (the JEPA field's own test of a
representation: V-JEPA's attentive probes).

A small attentive probe (one learned query cross-attending the frozen history tokens ``Z_ctx``, then a
linear layer) is trained on the *training* logs' scenes to predict each scene's situation tag, and scored
on the held-out logs. Only the probe learns; the encoder is frozen and run once per scene. The score is
the balanced accuracy (mean recall over the tags present in the held-out scenes), so predicting the most
frequent tag scores ``1 / number of tags`` whatever the mix.

Feature sources, per training seed: the Stage-1 encoder of the paper's recipe (``stage1``), the same
architecture at its random initialisation (``random_init``), and the blind Stage-1 encoder, which sees
constant grey images (``blind``: the floor, no picture reaches it). If Stage-1 features beat random-init
features, pre-training learned something about the scene that a driver needs; if a planner then fails,
the failure is in the planner, not in the representation.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ..eval.stats import seed_statistics
from ..world.situations import situation_tags

PROBE_SOURCES = ("stage1", "random_init", "blind")


class AttentiveProbe(nn.Module):
    """One learned query attends over the frozen tokens ``[B, N, D]``; a linear layer gives the logits."""

    def __init__(self, dim: int, classes: int, heads: int = 4):
        super().__init__()
        self.query = nn.Parameter(torch.zeros(1, 1, dim))
        nn.init.trunc_normal_(self.query, std=0.02)
        self.attention = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, classes)

    def forward(self, tokens: Tensor) -> Tensor:
        pooled, _ = self.attention(self.query.expand(tokens.shape[0], -1, -1), tokens, tokens, need_weights=False)
        return self.head(self.norm(pooled[:, 0]))


@torch.no_grad()
def frozen_features(model, cameras: Tensor, batch_size: int = 64) -> Tensor:
    """``Z_ctx = E_theta(X_{1:H})`` of every scene: ``[N, C * N_h, D]``, the model in eval mode, no gradient."""
    model.eval()
    return torch.cat([model.encode_context(cameras[i:i + batch_size]) for i in range(0, cameras.shape[0], batch_size)])


def tag_labels(tags: Sequence[str]) -> Tensor:
    """Situation tags -> class indices of the declared situations (``world.situations.situation_tags``)."""
    index = {tag: i for i, tag in enumerate(situation_tags())}
    unknown = sorted(set(tags) - set(index))
    if unknown:
        raise ValueError(f"situation tags {unknown} are not among {situation_tags()}")
    return torch.tensor([index[t] for t in tags], dtype=torch.long)


def train_probe(features: Tensor, labels: Tensor, steps: int = 400, lr: float = 1e-3, batch_size: int = 64,
                seed: int = 0) -> AttentiveProbe:
    """AdamW on the cross-entropy of an attentive probe; classes are weighted by inverse frequency so the
    probe cannot win by predicting the common tag."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    classes = len(situation_tags())
    probe = AttentiveProbe(features.shape[-1], classes)
    counts = torch.bincount(labels, minlength=classes).float()
    weight = torch.where(counts > 0, counts.sum() / counts.clamp(min=1) / (counts > 0).sum(), torch.zeros_like(counts))
    loss_fn = nn.CrossEntropyLoss(weight=weight)
    opt = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=0.01)
    n = features.shape[0]
    for step in range(steps):
        idx = torch.randint(0, n, (min(batch_size, n),), generator=g)
        loss = loss_fn(probe(features[idx]), labels[idx])
        if not torch.isfinite(loss):
            raise FloatingPointError(f"probe: non-finite loss {loss.item()} at step {step + 1}")
        opt.zero_grad()
        loss.backward()
        opt.step()
    return probe.eval()


@torch.no_grad()
def probe_scores(probe: AttentiveProbe, features: Tensor, labels: Tensor) -> Dict[str, Optional[float]]:
    """Balanced accuracy (mean recall over the tags present), accuracy, and the recall of each tag."""
    predicted = probe(features).argmax(-1)
    recalls: Dict[str, Optional[float]] = {}
    for i, tag in enumerate(situation_tags()):
        mask = labels == i
        recalls[f"recall_{tag}"] = float((predicted[mask] == i).float().mean()) if mask.any() else None
    present = [v for v in recalls.values() if v is not None]
    return {"balanced_accuracy": float(np.mean(present)), "accuracy": float((predicted == labels).float().mean()),
            **recalls}


def probe_features(model, train_cameras: Tensor, train_tags: Sequence[str], test_cameras: Tensor,
                   test_tags: Sequence[str], steps: int, seed: int) -> Dict[str, Optional[float]]:
    """Train a probe on ``model``'s frozen features of the training scenes, score it on the held-out ones."""
    train_x, test_x = frozen_features(model, train_cameras), frozen_features(model, test_cameras)
    probe = train_probe(train_x, tag_labels(train_tags), steps=steps, seed=seed)
    return probe_scores(probe, test_x, tag_labels(test_tags))


def chance_level(tags: Sequence[str]) -> float:
    """The balanced accuracy of any constant prediction: one over the number of tags present."""
    return 1.0 / len(set(tags))


def probe_summary(probes: Mapping[str, Sequence[Mapping[str, Optional[float]]]], test_tags: Sequence[str]) -> Dict[str, Any]:
    """Per feature source and score: seed statistics over the training seeds; and the chance level."""
    out: Dict[str, Any] = {"chance_balanced_accuracy": chance_level(test_tags), "sources": {}}
    for source, runs in probes.items():
        out["sources"][source] = {k: (None if any(r[k] is None for r in runs) else asdict(seed_statistics([r[k] for r in runs])))
                                  for k in runs[0]}
    return out


def probe_goal(probes: Mapping[str, Sequence[Mapping[str, Optional[float]]]]) -> List[Dict[str, object]]:
    """The study's probe goal: Stage-1 features beat random-init features (balanced accuracy, higher is
    better) with 95% intervals over training seeds apart."""
    if "stage1" not in probes or "random_init" not in probes:
        return []
    a = seed_statistics([r["balanced_accuracy"] for r in probes["stage1"]])
    b = seed_statistics([r["balanced_accuracy"] for r in probes["random_init"]])
    met = None if a.n < 2 or b.n < 2 else bool(a.mean > b.mean and a.ci95_low > b.ci95_high)
    return [{"goal": "probe: Stage-1 features beat random-init features on the situation tags, 95% intervals apart",
             "met": met, "numbers": {"stage1": a.mean, "random_init": b.mean}}]


__all__ = ["AttentiveProbe", "frozen_features", "train_probe", "probe_scores", "probe_features", "tag_labels",
           "chance_level", "probe_summary", "probe_goal", "PROBE_SOURCES"]

