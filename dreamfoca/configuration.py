"""Typed configs built from `configs/default.yaml`, the one place a configurable default is written.

A component's config dataclass subclasses `FromConfig` and says which YAML key feeds each field it takes from
the configuration: `SECTION = "foca"` maps every field to `foca.<field>`, `YAML = {"channels":
"vision.channels"}` maps single fields (both may be combined). Those fields carry no default of their own;
fields that are not configurable (architecture constants) keep theirs. `from_cfg(cfg, **given)` builds the
config from a resolved config (or a stage's read-only subset of it) plus values the caller decides, and the
dataclass's `__post_init__` checks relations between its fields, so a bad combination fails when the config
loads (`check_all`), not inside a stage. `keys()` is the dot-keys a config reads: the pipeline hashes a stage on
the keys of the configs it builds, so what a stage reads and what its hash covers cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import importlib
from functools import cache
from pathlib import Path
from typing import Any, ClassVar

from omegaconf import DictConfig, ListConfig, OmegaConf

from dreamfoca.errors import UserFacingError

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
REGISTRY: list[type[FromConfig]] = []
# the modules that define a FromConfig, imported by `check_all` so every config is registered
CONFIG_MODULES = ("dreamfoca.policy.configuration", "dreamfoca.idm.model", "dreamfoca.vision.encoder",
                  "dreamfoca.worldmodel.model", "dreamfoca.interop.lerobot_train", "dreamfoca.annotate.openai_backend",
                  "dreamfoca.eval.trials")


class ConfigValueError(UserFacingError, ValueError):
    """Config values that do not fit together; the message names the keys and what they must be."""


class FromConfig:
    """Mixin of a config dataclass whose configurable fields come from YAML keys (see the module doc)."""

    SECTION: ClassVar[str] = ""
    YAML: ClassVar[dict[str, str]] = {}
    # fields `check_all` passes itself (the caller decides them at build time), with a representative value
    GIVEN: ClassVar[dict[str, Any]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        REGISTRY.append(cls)

    @classmethod
    def mapping(cls) -> dict[str, str]:
        """Field name -> the dot-key it is read from."""
        # SECTION covers the fields without a default (constants keep theirs) that the caller does not give
        names = [f.name for f in dataclasses.fields(cls) if f.init and f.default is dataclasses.MISSING  # type: ignore[arg-type]
                 and f.default_factory is dataclasses.MISSING]
        out = {n: f"{cls.SECTION}.{n}" for n in names if cls.SECTION and n not in cls.GIVEN}
        out.update(cls.YAML)
        return out

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(cls.mapping().values())

    @classmethod
    def from_cfg(cls, cfg: DictConfig, **given: Any):
        values = {}
        for name, key in cls.mapping().items():
            if name in given:
                continue
            value = OmegaConf.select(cfg, key, throw_on_missing=True)
            if value is None and OmegaConf.select(cfg, key, default="<absent>") == "<absent>":
                raise KeyError(f"{cls.__name__}.{name} reads {key!r}, which this config does not hold")
            values[name] = OmegaConf.to_container(value) if isinstance(value, (DictConfig, ListConfig)) else value
        return cls(**values, **given)  # type: ignore[call-arg]

    @classmethod
    def check(cls, cfg: DictConfig) -> None:
        """Build from the whole configuration (with `GIVEN` for the caller's fields), running `__post_init__`."""
        cls.from_cfg(cfg, **cls.GIVEN)


def registered() -> list[type[FromConfig]]:
    for module in CONFIG_MODULES:
        importlib.import_module(module)
    return list(REGISTRY)


def check_all(cfg: DictConfig) -> list[str]:
    """Build every config from the whole configuration, so each `__post_init__` check runs when it loads; returns
    their messages."""
    errors = []
    for cls in registered():
        try:
            cls.check(cfg)
        except ConfigValueError as e:
            errors.append(str(e))
    return errors


@cache
def _default_yaml() -> DictConfig:
    return OmegaConf.load(CONFIG_DIR / "default.yaml")


def yaml_default(key: str) -> Any:
    """A key's value in configs/default.yaml, for configs that other tools build without our config (LeRobot's
    env registry): their default then still has one source."""
    return OmegaConf.select(_default_yaml(), key, throw_on_missing=True)
