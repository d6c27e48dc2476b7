"""Experiment logging for the training stages: TensorBoard or Weights & Biases (offline by default), or none.

The runner gives every stage a `Tracker` built from the `tracking:` config section. Those keys are runtime
keys of the runner itself: no stage hash covers them, since logging cannot change a result, and the logs live
outside the stage folders, under `<outputs>/tracking/<stage>/<hash>/`, so `tensorboard --logdir
outputs/tracking` shows every run and a stage folder holds the same files with logging on or off.

A training loop takes `track=tracker.writer("name")`: a callable `(step, {metric: value})` that writes scalars
under `name/metric`. Nothing is created until a loop writes its first value.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BACKENDS = ("none", "tensorboard", "wandb")
Track = Callable[[int, dict[str, float]], None]


@dataclass
class Tracker:
    """One stage run's experiment log. `backend` none makes `writer` return None (the loops skip logging)."""

    @classmethod
    def off(cls) -> Tracker:
        return cls(backend="none")

    backend: str
    log_dir: Path | None = None
    run_name: str = ""
    project: str = ""       # wandb: the project (the `tracking:` section's)
    wandb_mode: str = ""    # wandb: offline | online (the `tracking:` section's)
    config: dict[str, Any] = field(default_factory=dict)
    _sink: Any = field(default=None, repr=False)

    def _open(self) -> Any:
        if self._sink is None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            if self.backend == "tensorboard":
                from torch.utils.tensorboard import SummaryWriter

                self._sink = SummaryWriter(log_dir=str(self.log_dir))
            else:
                import wandb

                if self.wandb_mode == "offline":  # offline means nothing leaves the machine, crash reports included
                    os.environ.setdefault("WANDB_ERROR_REPORTING", "false")
                self._sink = wandb.init(project=self.project, name=self.run_name, dir=str(self.log_dir),
                                        mode=self.wandb_mode, config=self.config, reinit="finish_previous")
        return self._sink

    def writer(self, name: str) -> Track | None:
        if self.backend == "none":
            return None

        def track(step: int, values: dict[str, float]) -> None:
            sink = self._open()
            if self.backend == "tensorboard":
                for k, v in values.items():
                    sink.add_scalar(f"{name}/{k}", float(v), step)
            else:
                sink.log({f"{name}/{k}": float(v) for k, v in values.items()} | {f"{name}/step": step})
        return track

    def close(self) -> None:
        if self._sink is not None:
            if self.backend == "tensorboard":
                self._sink.close()
            else:
                self._sink.finish()
            self._sink = None


def make_tracker(section: Any, outputs: Path, stage: str, stage_hash: str, config: dict[str, Any]) -> Tracker:
    """The tracker for one stage run from the `tracking:` config section."""
    if section is None or section.backend == "none":
        return Tracker.off()
    return Tracker(backend=section.backend, log_dir=outputs / "tracking" / stage / stage_hash,
                   run_name=f"{stage}-{stage_hash}", project=section.project, wandb_mode=section.wandb_mode,
                   config=config)
