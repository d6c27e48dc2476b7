"""L_total = L_fm + λ_exp·L_exp + λ_imp·L_imp on one minibatch; which terms are on is configurable."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dreamfoca.errors import UserFacingError
from dreamfoca.policy.data import Batch
from dreamfoca.policy.flow import noisy_chunk, sample_rho
from dreamfoca.policy.foca import explicit_loss, info_nce, region_pool, roi_align, valid_boxes
from dreamfoca.policy.model import VLA

LOSS_NAMES = ("fm", "exp", "imp")


class LossSpecError(UserFacingError, ValueError):
    """A losses= value that names no valid combination of terms."""


def parse_losses(spec: str) -> frozenset[str]:
    """'fm+exp+imp' -> {'fm', 'exp', 'imp'}; an unknown or empty term is an error naming the valid ones."""
    terms = frozenset(t.strip() for t in str(spec).split("+") if t.strip())
    bad = sorted(terms - set(LOSS_NAMES))
    if bad or not terms:
        raise LossSpecError(f"losses={spec!r}: unknown terms {bad}; use '+'-joined terms from {list(LOSS_NAMES)}, "
                         f"e.g. fm+imp or fm+exp+imp")
    return terms


@dataclass(frozen=True)
class LossWeights:
    exp: float = 0.1
    imp: float = 0.1
    temperature: float = 0.1


def policy_losses(model: VLA, batch: Batch, terms: frozenset[str], w: LossWeights) -> dict[str, torch.Tensor]:
    """Each enabled term and their weighted sum under 'total'."""
    ctx = model.context(batch.grids, batch.texts)
    out: dict[str, torch.Tensor] = {}
    if "fm" in terms:
        rho = sample_rho(len(batch.texts))
        noisy, _ = noisy_chunk(batch.actions, rho, torch.randn_like(batch.actions))
        err = ((model.predict_clean(ctx, noisy, rho, batch.state) - batch.actions) ** 2).mean(-1)
        m = batch.action_valid.float()
        out["fm"] = (err * m).sum() / m.sum().clamp_min(1.0)
    if "exp" in terms or "imp" in terms:
        fut, boxes = batch.future_grids, batch.future_boxes  # (B, F, V, C, h, w), (B, F, V, 4)
        b, _, views = fut.shape[:3]
    if "exp" in terms:
        g, bx = fut[:, 0].flatten(0, 1), boxes[:, 0].flatten(0, 1)  # the nearest future frame
        target = roi_align(g, bx, model.cfg.roi_grid).view(b, views, -1, g.shape[1])
        pred = model.predict_explicit(ctx.exp, boxes[:, 0])
        out["exp"] = explicit_loss(pred, target, valid_boxes(boxes[:, 0]))
    if "imp" in terms:
        z = model.predict_implicit(ctx.imp)  # (B, V, C)
        y = region_pool(fut.flatten(0, 2), boxes.flatten(0, 2)).view(b, fut.shape[1], views, -1)
        out["imp"] = torch.stack([info_nce(z[:, v], y[:, f, v], batch.task_ids, w.temperature)
                                  for f in range(fut.shape[1]) for v in range(views)]).mean()
    out["total"] = (out.get("fm", 0.0) + w.exp * out.get("exp", 0.0) + w.imp * out.get("imp", 0.0))
    return out


class PolicyObjective(torch.nn.Module):
    """The VLA plus its loss as one module, so DistributedDataParallel wraps a forward that does everything."""

    def __init__(self, model: VLA, terms: frozenset[str], weights: LossWeights):
        super().__init__()
        self.model, self.terms, self.weights = model, terms, weights

    def forward(self, batch: Batch) -> dict[str, torch.Tensor]:
        return policy_losses(self.model, batch, self.terms, self.weights)
