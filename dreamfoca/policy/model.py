"""The VLA: a transformer F over [text, image, r_exp, r_imp] tokens and a flow-matching action expert.

F's attention is *prefix isolated*: text and image tokens attend only to each other, r_exp tokens to the
prefix and to r_exp, r_imp tokens to the prefix and to r_imp. So r_exp and r_imp never exchange information
(FOCA's token-isolation mask), and adding FOCA tokens to a pretrained base leaves its prefix outputs h_t
exactly as they were. The action expert cross-attends to every F output (h_t, r̃_exp, r̃_imp).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dreamfoca.policy.configuration import PolicyConfig
from dreamfoca.policy.flow import euler_sample
from dreamfoca.policy.text import tokenize
from dreamfoca.worldmodel.model import timestep_embedding


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """mask: bool, True = may attend; broadcastable to (B, heads, Lq, Lk)."""
        b, lq, d = x.shape
        q = self.q(x).view(b, lq, self.heads, -1).transpose(1, 2)
        k, v = self.kv(context).view(b, context.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, lq, d))


class Block(nn.Module):
    """Pre-LN transformer block; with `cross=True` it also cross-attends to a context."""

    def __init__(self, dim: int, heads: int, cross: bool = False):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.cross = Attention(dim, heads) if cross else None
        self.norm_x = nn.LayerNorm(dim) if cross else None
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x, mask=None, context=None, context_mask=None):
        h = self.norm1(x)
        x = x + self.attn(h, h, mask)
        if self.cross is not None:
            x = x + self.cross(self.norm_x(x), context, context_mask)
        return x + self.mlp(self.norm2(x))


@dataclass
class ContextOutput:
    tokens: torch.Tensor        # every F output (B, S, d)
    key_valid: torch.Tensor     # (B, S) bool: False for text padding
    exp: torch.Tensor | None    # r̃_exp (B, n_exp, d)
    imp: torch.Tensor | None    # r̃_imp (B, views, d)


class VLA(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.hidden
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        # prefix: text + image tokens
        self.word = nn.Embedding(cfg.vocab, d)
        self.text_pos = nn.Parameter(torch.randn(cfg.text_len, d) * 0.02)
        self.patch = nn.Conv2d(cfg.channels, d, kernel_size=2, stride=2)  # 8x8 V grid -> 4x4 tokens per view
        self.image_pos = nn.Parameter(torch.randn(cfg.image_tokens, d) * 0.02)
        if cfg.keypoints:  # where things are, as numbers: softmax-weighted (x, y) of K learned feature maps
            self.keypoint_maps = nn.Conv2d(cfg.channels, cfg.keypoints, kernel_size=1)
            self.keypoint_in = nn.Linear(2 * cfg.keypoints, d)
            coords = (torch.arange(cfg.grid, dtype=torch.float32) + 0.5) / cfg.grid * 2 - 1
            self.register_buffer("grid_x", coords[None, :].expand(cfg.grid, -1).reshape(-1), persistent=False)
            self.register_buffer("grid_y", coords[:, None].expand(-1, cfg.grid).reshape(-1), persistent=False)
        self.blocks = nn.ModuleList(Block(d, cfg.heads) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        # action expert
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.state_in = nn.Linear(cfg.state_dim, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        # a global read-out of F's outputs added to every action token: a short gradient path from the image
        # to the action (cross-attention alone has to discover which token matters first)
        self.context_in = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d))
        self.action_pos = nn.Parameter(torch.randn(cfg.chunk + 1, d) * 0.02)
        self.expert = nn.ModuleList(Block(d, cfg.heads, cross=True) for _ in range(cfg.expert_layers))
        self.expert_norm = nn.LayerNorm(d)
        self.action_out = nn.Linear(d, cfg.action_dim)
        if cfg.n_exp or cfg.implicit:
            self.add_foca_modules()

    # ------------------------------------------------------------------ FOCA's new parameters
    def add_foca_modules(self) -> None:
        """r_exp / r_imp initialisers and the P_exp / P_imp heads: new parameters on top of a base VLA."""
        cfg, d = self.cfg, self.cfg.hidden
        if cfg.n_exp:
            self.exp_tokens = nn.Parameter(torch.randn(cfg.n_exp, d) * 0.02)
            self.exp_from_v = nn.Linear(cfg.channels, d) if cfg.exp_init == "adaptive" else None
            n_p, w = cfg.roi_grid ** 2, cfg.exp_width
            self.exp_in = nn.Linear(d, w)
            self.exp_queries = nn.Parameter(torch.randn(n_p, w) * 0.02)
            self.box_pe = nn.Sequential(nn.Linear(4, w), nn.SiLU(), nn.Linear(w, w))
            self.exp_view = nn.Parameter(torch.randn(cfg.views, w) * 0.02)
            self.exp_decoder = nn.ModuleList(Block(w, cfg.heads) for _ in range(cfg.exp_blocks))
            self.exp_out = nn.Sequential(nn.LayerNorm(w), nn.Linear(w, cfg.channels))
        if cfg.implicit:
            self.imp_from_v = nn.Linear(cfg.channels, d)  # W_imp, shared across views
            self.imp_view = nn.Parameter(torch.randn(cfg.views, d) * 0.02)
            self.imp_out = nn.Linear(d, cfg.channels)      # P_imp

    def foca_parameter_names(self) -> list[str]:
        prefixes = ("exp_", "box_pe", "imp_")
        return [n for n, _ in self.named_parameters() if n.startswith(prefixes)]

    # ------------------------------------------------------------------ F
    def isolation_mask(self, text_valid: torch.Tensor) -> torch.Tensor:
        """(B, 1, S, S) bool over [text, image, r_exp, r_imp]: True where query may attend to key."""
        cfg = self.cfg
        b = text_valid.shape[0]
        n_prefix = cfg.text_len + cfg.image_tokens
        n_exp, s = cfg.n_exp, cfg.sequence_length
        group = torch.zeros(s, dtype=torch.long, device=text_valid.device)  # 0 prefix, 1 r_exp, 2 r_imp
        group[n_prefix:n_prefix + n_exp] = 1
        group[n_prefix + n_exp:] = 2
        q, k = group[:, None], group[None, :]
        allowed = (k == 0) | (q == k)                  # everyone sees the prefix; tokens see their own group
        key_ok = torch.cat([text_valid, text_valid.new_ones(b, s - cfg.text_len)], dim=1)
        return allowed[None, None] & key_ok[:, None, None, :]

    def context(self, grids: torch.Tensor, texts: list[str]) -> ContextOutput:
        """grids: V's standardised patch features (B, views, C, h, w), cached, never with gradients."""
        cfg = self.cfg
        b = grids.shape[0]
        ids, text_valid = (t.to(grids.device) for t in tokenize(texts, cfg.vocab, cfg.text_len))
        text = self.word(ids) + self.text_pos
        flat = grids.flatten(0, 1)
        img = self.patch(flat).flatten(2).transpose(1, 2)  # (B*views, 16, d)
        if cfg.keypoints:
            attn = torch.softmax(self.keypoint_maps(flat).flatten(2), dim=-1)  # (B*views, K, h*w)
            xy = torch.cat([attn @ self.grid_x, attn @ self.grid_y], dim=-1)  # (B*views, 2K)
            img = torch.cat([img, self.keypoint_in(xy)[:, None]], dim=1)
        img = img.reshape(b, -1, cfg.hidden) + self.image_pos
        pooled = grids.mean(dim=(-2, -1))  # Pool(V(I_t^i)): (B, views, C)
        parts = [text, img]
        if cfg.n_exp:
            per_view = cfg.n_exp // cfg.views
            exp = self.exp_tokens.expand(b, -1, -1)
            if self.exp_from_v is not None:
                exp = exp + self.exp_from_v(pooled).repeat_interleave(per_view, dim=1)
            parts.append(exp)
        if cfg.implicit:
            parts.append(self.imp_from_v(pooled) + self.imp_view)
        x = torch.cat(parts, dim=1)
        mask = self.isolation_mask(text_valid)
        for blk in self.blocks:
            x = blk(x, mask)
        x = self.norm(x)
        n_prefix = cfg.text_len + cfg.image_tokens
        exp_out = x[:, n_prefix:n_prefix + cfg.n_exp] if cfg.n_exp else None
        imp_out = x[:, n_prefix + cfg.n_exp:] if cfg.implicit else None
        key_valid = torch.cat([text_valid, text_valid.new_ones(b, x.shape[1] - cfg.text_len)], dim=1)
        return ContextOutput(x, key_valid, exp_out, imp_out)

    # ------------------------------------------------------------------ FOCA heads
    def predict_explicit(self, exp_out: torch.Tensor, future_boxes: torch.Tensor) -> torch.Tensor:
        """P_exp(r̃_exp of view i, PE(B_{t+}^i)) -> (B, views, N_p, C), one shared decoder for all views."""
        cfg = self.cfg
        b = exp_out.shape[0]
        per_view = cfg.n_exp // cfg.views
        tokens = self.exp_in(exp_out).view(b, cfg.views, per_view, -1) + self.exp_view[None, :, None]
        queries = self.exp_queries[None, None] + self.box_pe(future_boxes)[:, :, None]  # (B, views, N_p, d)
        x = torch.cat([tokens, queries], dim=2).flatten(0, 1)
        for blk in self.exp_decoder:
            x = blk(x)
        return self.exp_out(x[:, per_view:]).view(b, cfg.views, cfg.roi_grid ** 2, cfg.channels)

    def predict_implicit(self, imp_out: torch.Tensor) -> torch.Tensor:
        """P_imp(r̃_imp) -> z_t^i (B, views, C)."""
        return self.imp_out(imp_out)

    # ------------------------------------------------------------------ action expert
    def normalise_state(self, state: torch.Tensor) -> torch.Tensor:
        return (state - self.state_mean) / self.state_std

    def velocity(self, ctx: ContextOutput, noisy: torch.Tensor, rho: torch.Tensor, state: torch.Tensor
                 ) -> torch.Tensor:
        """v(ã, ρ) = (â − ã) / (1 − ρ): the flow's velocity from the expert's clean-chunk estimate â."""
        clean = self.predict_clean(ctx, noisy, rho, state)
        return (clean - noisy) / (1.0 - rho).clamp_min(1e-3).view(-1, 1, 1)

    def predict_clean(self, ctx: ContextOutput, noisy: torch.Tensor, rho: torch.Tensor, state: torch.Tensor
                      ) -> torch.Tensor:
        """â(ã, ρ | F outputs, state): the expert's estimate of the clean action chunk, (B, H, A).

        Clean-sample parameterisation of the same flow: the expert outputs the chunk itself instead of a − ε,
        so its target is the action (unit scale) rather than mostly noise, which learns far faster here."""
        t = self.time_mlp(timestep_embedding(rho, self.cfg.hidden))[:, None]
        valid = ctx.key_valid[..., None].float()
        pooled = (ctx.tokens * valid).sum(1) / valid.sum(1).clamp_min(1.0)
        t = t + self.context_in(pooled)[:, None]
        x = torch.cat([self.state_in(self.normalise_state(state))[:, None], self.action_in(noisy) + t], dim=1)
        x = x + self.action_pos
        cmask = ctx.key_valid[:, None, None, :]
        for blk in self.expert:
            x = blk(x, context=ctx.tokens, context_mask=cmask)
        return self.action_out(self.expert_norm(x[:, 1:]))

    @torch.no_grad()
    def sample_actions(self, grids: torch.Tensor, texts: list[str], state: torch.Tensor, steps: int = 10,
                       generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """An action chunk (B, H, A) by Euler integration of the learned velocity from noise (given or drawn)."""
        ctx = self.context(grids, texts)
        shape = (grids.shape[0], self.cfg.chunk, self.cfg.action_dim)
        return euler_sample(lambda x, r: self.velocity(ctx, x, r, state), shape, steps=steps, generator=generator,
                            noise=noise, device=grids.device)
