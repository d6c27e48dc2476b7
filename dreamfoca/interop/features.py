"""Our env observation keys -> LeRobot's policy feature keys, derived from the dataset schema.

One source for both sides: the names come from `dreamfoca.data.lerobot_io` (what the `demos` stage writes),
so a policy trained on the demo dataset finds the same keys when `lerobot-eval` steps the env.
"""

from __future__ import annotations

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE

from dreamfoca.data.lerobot_io import IMAGE_KEY
from dreamfoca.sim.env import CAMERAS

ACTION_DIM = 4
STATE_DIM = 4


def env_features(image_size: int) -> dict[str, PolicyFeature]:
    """Features keyed as the env emits them (`pixels/<cam>` HWC uint8, `agent_pos`) plus the action."""
    feats = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
             "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))}
    for cam in CAMERAS:
        feats[f"pixels/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(image_size, image_size, 3))
    return feats


def features_map() -> dict[str, str]:
    """Env key -> LeRobot key; `lerobot.envs.utils.preprocess_observation` produces the same renaming."""
    return {ACTION: ACTION, "agent_pos": OBS_STATE, **{f"pixels/{c}": IMAGE_KEY.format(c) for c in CAMERAS}}
