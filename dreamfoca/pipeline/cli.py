"""`python runner.py stage=NAME key=value ...`: plan the DAG for NAME, run what is missing, skip what is done."""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

from omegaconf import OmegaConf

from dreamfoca.errors import UserFacingError
from dreamfoca.pipeline.config import ConfigError, closest, load_config, parse_cli, profiles, recipes, select
from dreamfoca.pipeline.dag import RULES, check_rules, describe_rules, execute, plan


def _setup_environment(outputs: Path) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_HOME", str(outputs / ".hf"))
    os.environ.setdefault("HF_LEROBOT_HOME", str(outputs / ".hf" / "lerobot"))


def init_distributed() -> None:
    """Under torchrun / accelerate launch: one process group (NCCL on GPUs, gloo on CPUs)."""
    from datetime import timedelta

    import torch
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend, timeout=timedelta(hours=6))  # upstream stages run on rank 0


def stage_dir(args: list[str], stage: str, outputs: Path) -> Path:
    """Where `runner.py args` puts (or found) `stage`, an upstream of the target or the target itself (with the
    stages registered, as `runner.py` does)."""
    cfg, control = load_config(parse_cli(args))
    for p in plan(control["stage"], cfg, Path(outputs)):
        if p.rule.name == stage:
            return p.out_dir
    raise KeyError(f"stage {stage!r} is not in the plan of {args}")


USAGE = """usage: python runner.py stage=NAME [profile=PROFILE] [recipe=RECIPE] [key=value ...]

Runs stage NAME and every upstream stage that is missing or stale; skips what is done.
Config: configs/default.yaml, then configs/profiles/PROFILE.yaml, then configs/recipes/RECIPE.yaml, then key=value
(dot paths, e.g. policy.steps=800).

runner flags (not hashed):
  list=true           every stage with its needs, keys and outputs
  dry_run=true        print the plan (done / missing / stale / forced per stage) and stop
  print_config=true   print the resolved config the stage would read, and stop
  force=true          rerun the named stage from scratch
  outputs=DIR         where DIR/<stage>/<hash>/ live (default outputs)
  workers=N           episode-generation processes (default 2)
  threads=N           torch threads of this process (default 0: the cores, shared among torchrun's local ranks);
                      results are bitwise reproducible at a fixed thread count
"""


def help_text() -> str:
    width = max(len(n) for n in RULES)
    stages_ = "\n".join(f"  {n:{width}s}  {RULES[n].doc}" for n in sorted(RULES))
    return (f"{USAGE}\nstages:\n{stages_}\n\nprofiles: {', '.join(profiles())} (none: default.yaml as written)\n"
            f"recipes: {', '.join(recipes())} (sets of keys that belong together, at any profile)")


def print_config(rule_name: str, cfg, planned) -> str:
    """The stage's own config (the keys it reads, runtime keys marked), as Hydra's `--cfg job` prints it."""
    rule = RULES[rule_name]
    target = next(p for p in planned if p.rule.name == rule_name)
    lines = [f"# stage {rule_name}: {target.out_dir} ({target.status})"]
    if rule.runtime_keys:
        lines.append(f"# runtime (not hashed): {', '.join(rule.runtime_keys)}")
    lines.append(OmegaConf.to_yaml(select(cfg, [*rule.keys_for(cfg), *rule.runtime_keys])).rstrip())
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """The runner over the registered stages (`runner.py` imports `stages`, which registers them)."""
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    logging.getLogger("dreamfoca").setLevel(logging.INFO)

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or any(a in ("-h", "--help", "help") for a in args):
        print(help_text())
        return 0 if args else 2
    try:
        cfg, control = load_config(parse_cli(args))
        check_rules(cfg)
        if control["list"]:
            print(describe_rules())
            return 0
        names = sorted(RULES)
        if not control["stage"]:
            raise ConfigError(f"no stage given: python runner.py stage=NAME; valid stages: {', '.join(names)}")
        if control["stage"] not in RULES:
            raise ConfigError(f"unknown stage {control['stage']!r}{closest(control['stage'], names)}; "
                              f"valid stages: {', '.join(names)}")
        outputs = Path(control["outputs"]).resolve()
        _setup_environment(outputs)
        planned = plan(control["stage"], cfg, outputs, force=control["force"])
    except (ConfigError, KeyError, ValueError) as e:
        print(f"error: {e.args[0] if e.args else e}", file=sys.stderr)
        return 2
    if control["print_config"]:
        print(print_config(control["stage"], cfg, planned))
        return 0
    for p in planned:
        print(f"{p.status:8s} {p.rule.name:16s} {p.out_dir}")
    if control["dry_run"]:
        target = RULES[control["stage"]]
        if target.dry_run_lines is not None:
            try:
                print("\n".join(target.dry_run_lines(cfg, outputs)))
            except (ConfigError, KeyError, ValueError) as e:
                print(f"error: {e.args[0] if e.args else e}", file=sys.stderr)
                return 2
        return 0
    import torch

    local = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    torch.set_num_threads(control["threads"] or max(1, (os.cpu_count() or 1) // local))
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        init_distributed()
    try:
        from dreamfoca.devices import resolve

        resolve(cfg.device)  # a GPU this machine lacks fails here, before any stage writes
        execute(planned, cfg, workers=control["workers"])
    except UserFacingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
