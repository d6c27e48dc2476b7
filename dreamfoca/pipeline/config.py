"""Configuration: `configs/default.yaml` + `configs/profiles/<profile>.yaml` + `configs/recipes/<recipe>.yaml` +
`key=value` overrides. A profile sets the scale (smoke, quick, paper); a recipe names a set of keys that belong
together (a video model's design) and applies at any scale; the command line overrides either.

Every override is checked against the default: an unknown key (answered with the closest valid keys), a key
given twice, a value of the wrong type or outside its range (`checks.VALUE_CHECKS`) is an error that names the
key and what is valid, raised before anything runs, so a typo never silently runs the wrong experiment.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any

import yaml
from omegaconf import DictConfig, OmegaConf

from dreamfoca.configuration import CONFIG_DIR
from dreamfoca.pipeline.checks import value_errors

# Keys that steer the runner itself; they are not part of any stage's hash.
CONTROL_KEYS: dict[str, Any] = {
    "stage": None, "profile": "", "recipe": "", "force": False, "dry_run": False, "list": False, "print_config": False,
    "outputs": "outputs", "workers": 2, "threads": 0,
}


class ConfigError(ValueError):
    """A configuration problem the user can fix; the message says how."""


def flatten(cfg: DictConfig | dict, prefix: str = "") -> dict[str, Any]:
    """Dot-path -> leaf value (lists are leaves)."""
    container = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    out: dict[str, Any] = {}
    for k, v in container.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _type_name(v: Any) -> str:
    return {bool: "bool", int: "int", float: "float", str: "str", list: "list"}.get(type(v), type(v).__name__)


def coerce(key: str, raw: Any, default: Any) -> Any:
    """Parse `raw` (a CLI string or YAML value) to the type of `default`, or raise ConfigError."""
    value = yaml.safe_load(raw) if isinstance(raw, str) and not isinstance(default, str) else raw
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        # a str default (e.g. tasks: all) may also take a list of names
        ok = isinstance(value, (str, list))
        if isinstance(raw, str) and raw.startswith("["):
            value = yaml.safe_load(raw)
    elif isinstance(default, list):
        ok = isinstance(value, list)
    else:
        ok = True
    if not ok:
        raise ConfigError(f"config key {key!r} expects {_type_name(default)} (default {default!r}), got {raw!r}; "
                          f"example: {key}={default if not isinstance(default, list) else default}")
    return value


def parse_cli(argv: list[str]) -> dict[str, str]:
    pairs: dict[str, str] = {}
    for arg in argv:
        if "=" not in arg:
            raise ConfigError(f"argument {arg!r} is not key=value; usage: python runner.py stage=NAME key=value ... "
                              f"(python runner.py --help)")
        k, v = arg.split("=", 1)
        k = k.strip()
        if k in pairs:
            raise ConfigError(f"config key {k!r} is given twice ({k}={pairs[k]} and {k}={v}); keep one")
        pairs[k] = v
    return pairs


def closest(name: str, valid: list[str]) -> str:
    """' (did you mean a, b?)' for the valid names closest to a misspelt one, else ''."""
    close = difflib.get_close_matches(name, valid, n=3, cutoff=0.6)
    if not close and "." in name:  # a misspelt section with a good leaf: compare the leaves
        leaf = name.rsplit(".", 1)[1]
        close = [k for k in valid if k.rsplit(".", 1)[-1] == leaf][:3]
    return f" (did you mean {', '.join(close)}?)" if close else ""


def _apply(cfg: DictConfig, defaults: dict[str, Any], pairs: dict[str, Any], source: str) -> None:
    for key, raw in pairs.items():
        if key not in defaults:
            hint = closest(key, [*defaults, *CONTROL_KEYS])
            raise ConfigError(f"unknown config key {key!r} (from {source}){hint}; "
                              f"`python runner.py list=true` shows every stage's keys")
        OmegaConf.update(cfg, key, coerce(key, raw, defaults[key]), merge=False)


def load_config(pairs: dict[str, str], config_dir: Path = CONFIG_DIR) -> tuple[DictConfig, dict[str, Any]]:
    """Resolved (config, control) from CLI pairs. Control keys steer the runner and are not hashed."""
    control = dict(CONTROL_KEYS)
    for key in list(pairs):
        if key in CONTROL_KEYS:
            raw = pairs.pop(key)
            control[key] = raw if CONTROL_KEYS[key] is None else coerce(key, raw, CONTROL_KEYS[key])
    cfg = OmegaConf.load(config_dir / "default.yaml")
    defaults = flatten(cfg)
    for kind in ("profile", "recipe"):  # no profile: default.yaml as written; no recipe: nothing more
        if control[kind]:
            _apply(cfg, defaults, flatten(OmegaConf.load(_layer(config_dir, kind, control[kind]))),
                   f"{kind} {control[kind]}.yaml")
    _apply(cfg, defaults, pairs, "the command line")
    validate(cfg)
    return cfg, control


def _layer(config_dir: Path, kind: str, name: str) -> Path:
    """The file of profile or recipe `name`, or an error naming the closest valid ones."""
    path = config_dir / f"{kind}s" / f"{name}.yaml"
    if not path.exists():
        names = _names(config_dir, kind)
        raise ConfigError(f"unknown {kind} {name!r}{closest(name, names)}; valid {kind}s: {', '.join(names) or 'none'}")
    return path


def _names(config_dir: Path, kind: str) -> list[str]:
    return sorted(p.stem for p in (config_dir / f"{kind}s").glob("*.yaml"))


def profiles(config_dir: Path = CONFIG_DIR) -> list[str]:
    return _names(config_dir, "profile")


def recipes(config_dir: Path = CONFIG_DIR) -> list[str]:
    return _names(config_dir, "recipe")


def training_seed(cfg: DictConfig) -> int:
    """The seed of a training / evaluation stage: `train_seed`, or `seed` when it is null."""
    return cfg.seed if cfg.train_seed is None else cfg.train_seed


def validate(cfg: DictConfig) -> None:
    """Every value in its range (`checks`), then: evaluation seeds must never meet a demo or play seed."""
    errors = value_errors(flatten(cfg), cfg)
    if errors:
        raise ConfigError("; ".join(errors))
    demo_hi = cfg.demos.seed_start + cfg.demos.max_attempts_factor * cfg.demos.episodes_per_task
    play_hi = cfg.play.seed_start + 2 * (cfg.play.episodes_per_task + cfg.play.explore_episodes)
    held = cfg.worldmodel.heldout_seed_start
    ranges = {"demos": (cfg.demos.seed_start, demo_hi), "play": (cfg.play.seed_start, play_hi),
              "eval": (cfg.eval.seed_start, cfg.eval.seed_start + cfg.eval.n_seeds),
              # fresh expert episodes for the video-model and IDM metrics share this range
              "worldmodel.heldout": (held, held + max(cfg.worldmodel.heldout_per_task, cfg.idm.heldout_per_task))}
    names = list(ranges)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            (a0, a1), (b0, b1) = ranges[a], ranges[b]
            if a0 < b1 and b0 < a1:
                raise ConfigError(f"seed ranges overlap: {a} uses [{a0}, {a1}) and {b} uses [{b0}, {b1}); "
                                  f"move {b}.seed_start so held-out states stay disjoint")


def select(cfg: DictConfig, keys: list[str]) -> DictConfig:
    """A read-only config holding only `keys`, so a stage cannot read what its hash does not cover."""
    sub = OmegaConf.create({})
    for key in keys:
        OmegaConf.update(sub, key, OmegaConf.select(cfg, key, throw_on_missing=True), merge=False)
    OmegaConf.set_struct(sub, True)
    OmegaConf.set_readonly(sub, True)
    return sub
