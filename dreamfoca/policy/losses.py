"""L_total = L_fm + λ_exp·L_exp + λ_imp·L_imp on one minibatch; which terms are on is configurable."""

from __future__ import annotations

import torch

from dreamfoca.policy.configuration import FocaConfig, Terms
from dreamfoca.policy.data import Batch
from dreamfoca.policy.flow import noisy_chunk, training_draws
from dreamfoca.policy.foca import explicit_loss, info_nce, region_pool, roi_align, valid_boxes
from dreamfoca.policy.model import VLA


def policy_losses(model: VLA, batch: Batch, terms: Terms, foca: FocaConfig | None) -> dict[str, torch.Tensor]:
    """Each enabled term and their weighted sum under 'total'; `foca` (weights, temperature) with a FOCA term."""
    terms = Terms(terms)
    ctx = model.context(batch.grids, batch.texts)
    out: dict[str, torch.Tensor] = {}
    if "fm" in terms:
        rho, noise = training_draws(batch.actions)
        noisy, _ = noisy_chunk(batch.actions, rho, noise)
        err = ((model.predict_clean(ctx, noisy, rho, batch.state) - batch.actions) ** 2).mean(-1)
        m = batch.action_valid.float()
        out["fm"] = (err * m).sum() / m.sum().clamp_min(1.0)
    if terms.foca:
        fut, boxes = batch.future_grids, batch.future_boxes  # (B, F, V, C, h, w), (B, F, V, 4)
        b, _, views = fut.shape[:3]
    if terms.explicit:
        g, bx = fut[:, 0].flatten(0, 1), boxes[:, 0].flatten(0, 1)  # the nearest future frame
        target = roi_align(g, bx, model.cfg.roi_grid).view(b, views, -1, g.shape[1])
        pred = model.predict_explicit(ctx.exp, boxes[:, 0])
        out["exp"] = explicit_loss(pred, target, valid_boxes(boxes[:, 0]))
    if terms.implicit:
        z = model.predict_implicit(ctx.imp)  # (B, V, C)
        y = region_pool(fut.flatten(0, 2), boxes.flatten(0, 2)).view(b, fut.shape[1], views, -1)
        out["imp"] = torch.stack([info_nce(z[:, v], y[:, f, v], batch.task_ids, foca.temperature)
                                  for f in range(fut.shape[1]) for v in range(views)]).mean()
    total = out.get("fm", 0.0)
    if terms.foca:
        total = total + foca.exp_weight * out.get("exp", 0.0) + foca.imp_weight * out.get("imp", 0.0)
    out["total"] = total
    return out


class PolicyObjective(torch.nn.Module):
    """The VLA plus its loss as one module, so DistributedDataParallel wraps a forward that does everything."""

    def __init__(self, model: VLA, terms: Terms, foca: FocaConfig | None):
        super().__init__()
        self.model, self.terms, self.foca = model, Terms(terms), foca

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(L_total, every enabled term and `total`)."""
        losses = policy_losses(self.model, batch, self.terms, self.foca)
        return losses["total"], losses
