"""Instruction tokens for the policy: lower-cased words hashed into a fixed vocabulary (nothing downloaded)."""

from __future__ import annotations

import re
import zlib

import torch

_WORD = re.compile(r"[a-z0-9]+")


def tokenize(texts: list[str], vocab: int, max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(ids (B, L), valid (B, L) bool). Id 0 is padding; words map to 1..vocab−1 by CRC32."""
    ids = torch.zeros(len(texts), max_len, dtype=torch.long)
    valid = torch.zeros(len(texts), max_len, dtype=torch.bool)
    for i, text in enumerate(texts):
        words = _WORD.findall(text.lower())[:max_len] or ["<empty>"]
        for j, w in enumerate(words):
            ids[i, j] = 1 + zlib.crc32(w.encode()) % (vocab - 1)
            valid[i, j] = True
    return ids, valid
