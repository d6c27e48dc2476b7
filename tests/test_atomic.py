"""Atomic writes: a failed write keeps the old file and leaves no temp file; temp names dodge suffix globs."""

from __future__ import annotations

import json

import pytest

from dreamfoca.atomic import atomic_path, write_json_atomic, write_jsonl_atomic, write_text_atomic


def test_a_failed_write_keeps_the_old_file_and_no_temp(tmp_path):
    target = tmp_path / "metrics.json"
    write_json_atomic(target, {"a": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text('{"a": 2, "trunc')
        raise RuntimeError("killed mid-write")
    assert target.read_text() == '{\n  "a": 1\n}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_a_finished_write_replaces_and_temp_names_dodge_globs(tmp_path):
    target = tmp_path / "7.npz"
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"x")
        assert not list(tmp_path.glob("*.npz")), "an in-progress write must not look like a finished episode"
    with atomic_path(tmp_path / "plot.png", keep_suffix=True) as tmp:
        assert tmp.suffix == ".png"
        tmp.write_bytes(b"png")
    write_text_atomic(tmp_path / "r.md", "done")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["7.npz", "plot.png", "r.md"]


def test_jsonl_rows_round_trip_one_object_per_line(tmp_path):
    rows = [{"episode": 0, "prompt": "put the red cube on the plate"}, {"episode": 1, "kept": False}]
    write_jsonl_atomic(tmp_path / "episodes.jsonl", rows)
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == rows
