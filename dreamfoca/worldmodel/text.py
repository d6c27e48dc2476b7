"""Pluggable offline text encoders for the video model's conditioning prompt.

Nothing may be downloaded, so the default encoder is trained with the model: words and word pairs are
hashed into buckets and averaged by a learned embedding bag. Word pairs keep "red cube on the plate" apart
from "plate on the red cube". Another encoder only needs `encode(texts) -> (B, D)`.
"""

from __future__ import annotations

import re
import zlib

import torch
from torch import nn

_WORD = re.compile(r"[a-z0-9]+")


class HashedBagTextEncoder(nn.Module):
    """Two bags: the first sentence (the instruction, by the caption template) and the rest (the setting).

    One bag over the whole prompt drowns the 6-10 instruction words in the ~40 words of scene description,
    and the video model then ignores which object the instruction names (a swapped instruction leaves the
    generated video all but unchanged).
    """

    def __init__(self, dim: int = 64, buckets: int = 4096):
        super().__init__()
        self.dim, self.buckets = dim, buckets
        self.bag = nn.EmbeddingBag(buckets, dim, mode="mean")
        self.context_bag = nn.EmbeddingBag(buckets, dim, mode="mean")
        self.out = nn.Sequential(nn.LayerNorm(2 * dim), nn.Linear(2 * dim, dim))

    def token_ids(self, text: str) -> list[int]:
        words = _WORD.findall(text.lower())
        grams = words + [f"{a}_{b}" for a, b in zip(words, words[1:], strict=False)]
        return [zlib.crc32(g.encode()) % self.buckets for g in grams] or [0]

    @staticmethod
    def split(text: str) -> tuple[str, str]:
        head, _, rest = text.partition(". ")
        return head, rest

    def _pack(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        ids, offsets = [], []
        for t in texts:
            offsets.append(len(ids))
            ids.extend(self.token_ids(t))
        device = self.bag.weight.device
        return (torch.tensor(ids, dtype=torch.long, device=device),
                torch.tensor(offsets, dtype=torch.long, device=device))

    def forward(self, texts: list[str]) -> torch.Tensor:
        heads, rests = zip(*(self.split(t) for t in texts), strict=True)
        instruction = self.bag(*self._pack(list(heads)))
        context = self.context_bag(*self._pack(list(rests)))
        return self.out(torch.cat([instruction, context], dim=-1))

    def encode(self, texts: list[str]) -> torch.Tensor:
        return self(texts)


TEXT_ENCODERS = {"hashed_bag": HashedBagTextEncoder}


def make_text_encoder(name: str, dim: int) -> nn.Module:
    if name not in TEXT_ENCODERS:
        raise ValueError(f"unknown text encoder {name!r}; valid: {', '.join(TEXT_ENCODERS)}")
    return TEXT_ENCODERS[name](dim=dim)
