"""Atomic file writes: write beside the target, rename onto it only once complete, never leave a partial file.

Every writer in the project goes through `atomic_path`, so an interrupted run leaves either the old file or the
new one, and a failed write leaves no temp file behind.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(path: Path, keep_suffix: bool = False) -> Iterator[Path]:
    """A temp path beside `path` to write to inside the block; renamed onto `path` when the block finishes,
    removed when it raises. `keep_suffix` ends the temp name in the target's suffix, for writers that pick
    the format from it (images, videos); otherwise it ends in `.tmpPID`, so globs like `*.npz` never see it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{path.suffix if keep_suffix else ''}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=str))


def write_jsonl_atomic(path: Path, rows: list[dict]) -> None:
    """One JSON object per line (annotations, rollout and episode manifests)."""
    write_text_atomic(path, "".join(json.dumps(r) + "\n" for r in rows))


def read_jsonl(path: Path) -> list[dict]:
    """The rows `write_jsonl_atomic` wrote (blank lines skipped)."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
