"""Configs for tests, built from configs/default.yaml (the one place a default is written) plus each test's changes."""

from __future__ import annotations

from dataclasses import replace

from dreamfoca.idm.model import IDMConfig
from dreamfoca.pipeline.config import load_config
from dreamfoca.policy.configuration import FocaConfig, PolicyConfig, Terms
from dreamfoca.vision.encoder import VisionConfig
from dreamfoca.worldmodel.model import VideoModelConfig

DEFAULT, _ = load_config({})
FOCA = FocaConfig.from_cfg(DEFAULT)


def policy_cfg(terms: str = "fm", **changes) -> PolicyConfig:
    return replace(PolicyConfig.for_terms(DEFAULT, Terms.parse(terms)), **changes)


def foca_cfg(**changes) -> FocaConfig:
    return replace(FOCA, **changes)


def idm_cfg(**changes) -> IDMConfig:
    return replace(IDMConfig.from_cfg(DEFAULT), **changes)


def vision_cfg(**changes) -> VisionConfig:
    return replace(VisionConfig.from_cfg(DEFAULT), **changes)


def video_cfg(**changes) -> VideoModelConfig:
    return replace(VideoModelConfig.from_cfg(DEFAULT), **changes)
