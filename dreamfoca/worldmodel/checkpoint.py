"""Saving and loading video models with their configs and content hashes."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from dreamfoca.vision.encoder import load_module, save_checkpoint
from dreamfoca.worldmodel.model import VideoModel, VideoModelConfig


def save_video_model(path: Path, model: VideoModel, extra: dict | None = None) -> str:
    return save_checkpoint(path, "video_model", asdict(model.cfg), model.state_dict(), extra)


# config fields a checkpoint may predate, with the value that reproduces the model it was saved from
ADDED_FIELDS = {"attention_heads": None}


def load_video_model(path: Path) -> tuple[VideoModel, dict]:
    return load_module(path, "video_model", lambda cfg: VideoModel(VideoModelConfig(**{**ADDED_FIELDS, **cfg})))
