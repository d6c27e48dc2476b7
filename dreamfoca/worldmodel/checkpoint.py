"""Saving and loading video models with their configs and content hashes."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from dreamfoca.vision.encoder import CheckpointError, load_checkpoint, save_checkpoint
from dreamfoca.worldmodel.model import VideoModel, VideoModelConfig


def save_video_model(path: Path, model: VideoModel, extra: dict | None = None) -> str:
    return save_checkpoint(path, "video_model", asdict(model.cfg), model.state_dict(), extra)


def load_video_model(path: Path) -> tuple[VideoModel, dict]:
    blob = load_checkpoint(path, "video_model")
    model = VideoModel(VideoModelConfig(**blob["config"]))
    try:
        model.load_state_dict(blob["state"])
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path} does not match its config ({e}); rerun its stage with "
                              f"force=true") from e
    model.eval()
    return model, blob["extra"]
