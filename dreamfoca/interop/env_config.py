"""`--env.type=dreamfoca`: the tabletop suite as a LeRobot `EnvConfig`.

`make_env` (lerobot 0.4.4) has no hook for third-party envs other than the gym registry: it imports
`package_name` when `gym_id` is not registered and then calls `gym.make(gym_id, **gym_kwargs)`. So this config
points both at `dreamfoca.interop.gym_env`, and its features / features_map declare the demo dataset's keys.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.types import PolicyFeature
from lerobot.envs.configs import EnvConfig

from dreamfoca.configuration import yaml_default
from dreamfoca.interop import gym_env
from dreamfoca.interop.features import env_features
from dreamfoca.interop.features import features_map as default_features_map
from dreamfoca.sim.env import CONTROL_HZ


@EnvConfig.register_subclass("dreamfoca")
@dataclass
class DreamfocaEnv(EnvConfig):
    """One dreamfoca task (`--env.task=<name>`); `episode_length` is the step limit at 10 Hz."""

    task: str | None = "object_red_plate"
    fps: int = CONTROL_HZ
    episode_length: int = field(default_factory=lambda: yaml_default("sim.max_steps"))
    image_size: int = field(default_factory=lambda: yaml_default("sim.image_size"))
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=default_features_map)

    def __post_init__(self) -> None:
        if self.task not in gym_env.EVAL_TASKS:
            raise ValueError(f"--env.task={self.task!r} is not a dreamfoca task; valid tasks: "
                             f"{', '.join(gym_env.EVAL_TASKS)}")
        if self.episode_length < 1 or self.image_size < 16:
            raise ValueError(f"--env.episode_length must be >= 1 and --env.image_size >= 16 "
                             f"(got {self.episode_length}, {self.image_size})")
        if not self.features:
            self.features = env_features(self.image_size)

    @property
    def package_name(self) -> str:
        return gym_env.__name__

    @property
    def gym_id(self) -> str:
        return gym_env.gym_id(self.task)

    @property
    def gym_kwargs(self) -> dict:
        return {"image_size": self.image_size, "max_steps": self.episode_length}
