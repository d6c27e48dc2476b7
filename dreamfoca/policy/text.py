"""Instruction tokens for the policy: lower-cased words hashed into a fixed vocabulary (nothing downloaded)."""

from __future__ import annotations

import re
import zlib

import torch

_WORD = re.compile(r"[a-z0-9]+")


def tokenize(texts: list[str], vocab: int, max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(ids (B, L), valid (B, L) bool). Id 0 is padding; words map to 1..vocab−1 by CRC32.

    Built as Python lists and converted once: element-wise tensor writes are slow enough to show in a training step."""
    rows, lengths = [], []
    for text in texts:
        words = _WORD.findall(text.lower())[:max_len] or ["<empty>"]
        rows.append([1 + zlib.crc32(w.encode()) % (vocab - 1) for w in words] + [0] * (max_len - len(words)))
        lengths.append(len(words))
    ids = torch.tensor(rows, dtype=torch.long).reshape(len(texts), max_len)
    valid = torch.arange(max_len)[None] < torch.tensor(lengths, dtype=torch.long)[:, None]
    return ids, valid
