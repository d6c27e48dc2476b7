"""Train a LeRobot policy with `lerobot-train` in a subprocess: offline, on a local dataset, resumable.

The command line is built here so the stage and the bench train ACT identically: no Hub (push_to_hub off,
HF_HUB_OFFLINE=1), no pretrained backbone download, the pyav decoder, CPU unless told otherwise. A run
interrupted after a checkpoint resumes with `--resume=true` from `checkpoints/last`.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from tqdm import tqdm

from dreamfoca.configuration import ConfigValueError, FromConfig
from dreamfoca.errors import UserFacingError
from dreamfoca.tracking import Track

SUPPORTED = ("act",)
_LOG_LINE = re.compile(r"step:(\S+) .*?updt_s:([0-9.]+) data_s:([0-9.]+)")
_LOSS_LINE = re.compile(r"step:(\S+) .*?loss:([-+0-9.eE]+)(?: grdn:([-+0-9.eE]+))?(?: lr:([-+0-9.eE]+))?")


class LeRobotTrainError(UserFacingError, RuntimeError):
    """`lerobot-train` failed; the message carries its log tail and where the full log is."""


@dataclass(frozen=True)
class PeerSpec(FromConfig):
    """What `lerobot-train` is asked to do; `args()` is the exact command line (minus the program).

    From the `peer:` section: policy (the LeRobot policy type), lr (transformer and backbone alike), chunk_size,
    n_action_steps, ACT's sizes (dim_model, n_heads, dim_feedforward, n_encoder_layers, n_vae_encoder_layers),
    extra_args, num_workers, device; save_freq is policy.checkpoint_every. Decided by the caller: the dataset and
    its episodes, the output dir, the (matched) steps and batch, the seed, and W&B (a non-empty wandb_project
    makes lerobot-train log there in wandb_mode). log_freq: steps between lerobot-train's log lines."""

    SECTION: ClassVar[str] = "peer"
    YAML: ClassVar[dict[str, str]] = {"save_freq": "policy.checkpoint_every"}
    GIVEN: ClassVar[dict[str, Any]] = {"dataset_root": Path("dataset"), "output_dir": Path("out"), "episodes": [0],
                                       "steps": 1, "batch": 1, "seed": 0, "wandb_project": "",
                                       "wandb_mode": "offline"}

    dataset_root: Path
    output_dir: Path
    episodes: list[int]
    steps: int
    batch: int
    seed: int
    policy: str
    lr: float
    chunk_size: int
    n_action_steps: int
    dim_model: int
    n_heads: int
    dim_feedforward: int
    n_encoder_layers: int
    n_vae_encoder_layers: int
    save_freq: int
    num_workers: int
    device: str
    extra_args: list[str]
    wandb_project: str
    wandb_mode: str
    log_freq: int = 50

    def __post_init__(self) -> None:
        if self.n_action_steps > self.chunk_size:
            raise ConfigValueError(f"peer.n_action_steps={self.n_action_steps} must be at most peer.chunk_size="
                                   f"{self.chunk_size} (ACT executes at most one chunk per prediction)")
        if self.dim_model % self.n_heads:
            raise ConfigValueError(f"peer.dim_model={self.dim_model} must be divisible by peer.n_heads="
                                   f"{self.n_heads}")
        object.__setattr__(self, "extra_args", [str(a) for a in self.extra_args])

    def args(self) -> list[str]:
        if self.policy not in SUPPORTED:
            raise LeRobotTrainError(f"peer.policy={self.policy!r} is not supported; valid: {list(SUPPORTED)}")
        return [
            f"--dataset.repo_id=local/{self.dataset_root.name}", f"--dataset.root={self.dataset_root}",
            f"--dataset.episodes={json.dumps(sorted(self.episodes), separators=(',', ':'))}",
            "--dataset.video_backend=pyav",
            f"--policy.type={self.policy}", f"--policy.device={self.device}", "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null",
            f"--policy.input_features={json.dumps(policy_input_features(self.dataset_root))}",
            f"--policy.optimizer_lr={self.lr}", f"--policy.optimizer_lr_backbone={self.lr}",
            f"--policy.chunk_size={self.chunk_size}", f"--policy.n_action_steps={self.n_action_steps}",
            f"--policy.dim_model={self.dim_model}", f"--policy.n_heads={self.n_heads}",
            f"--policy.dim_feedforward={self.dim_feedforward}",
            f"--policy.n_encoder_layers={self.n_encoder_layers}",
            f"--policy.n_vae_encoder_layers={self.n_vae_encoder_layers}",
            f"--batch_size={self.batch}", f"--steps={self.steps}", f"--seed={self.seed}",
            f"--save_freq={min(self.save_freq, self.steps)}", f"--log_freq={max(1, min(self.log_freq, self.steps))}",
            "--eval_freq=0", f"--num_workers={self.num_workers}", *self.wandb_args(),
            f"--output_dir={self.output_dir}", *self.extra_args,
        ]


    def wandb_args(self) -> list[str]:
        if not self.wandb_project:
            return ["--wandb.enable=false"]
        return ["--wandb.enable=true", f"--wandb.project={self.wandb_project}", f"--wandb.mode={self.wandb_mode}",
                "--wandb.disable_artifact=true"]


def policy_input_features(dataset_root: Path) -> dict[str, dict]:
    """The inputs a LeRobot policy may take from our dataset: the cameras and `observation.state`.

    LeRobot would otherwise make every `observation.*` feature a STATE input, `observation.roi.*` included; those
    boxes are training-time annotations (the grounder's or the simulator's) that no environment provides, so a
    policy that read them could not run. Shapes as LeRobot's policy features: images channel-first.
    """
    info = json.loads((Path(dataset_root) / "meta" / "info.json").read_text())
    out = {}
    for key, ft in info["features"].items():
        if ft["dtype"] in ("video", "image"):
            h, w, c = ft["shape"]
            out[key] = {"type": "VISUAL", "shape": [c, h, w]}
        elif key == "observation.state":
            out[key] = {"type": "STATE", "shape": list(ft["shape"])}
    return out


def matched_budget(policy_steps: int, policy_batch: int, peer_steps: int = 0, peer_batch: int = 0) -> tuple[int, int]:
    """(steps, batch) with steps x batch = our baseline's policy.steps x policy.batch (training samples seen).

    0 means derived: batch defaults to the baseline's, steps to the sample-matched count for that batch.
    """
    batch = peer_batch or policy_batch
    steps = peer_steps or math.ceil(policy_steps * policy_batch / batch)
    return steps, batch


def lerobot_train_command() -> list[str]:
    """The venv's `lerobot-train` console script, else the same entry point through `python -m`."""
    script = Path(sys.executable).with_name("lerobot-train")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-m", "lerobot.scripts.lerobot_train"]


def offline_env() -> dict[str, str]:
    env = dict(os.environ)
    env["HF_HUB_OFFLINE"] = "1"
    env.setdefault("MUJOCO_GL", "egl")
    return env


def last_checkpoint(output_dir: Path) -> tuple[Path, int] | None:
    """(`checkpoints/last/pretrained_model`, its step) or None when no checkpoint was written yet."""
    last = output_dir / "checkpoints" / "last"
    step_file = last / "training_state" / "training_step.json"
    model = last / "pretrained_model"
    if not (step_file.exists() and (model / "model.safetensors").exists()):
        return None
    return model, int(json.loads(step_file.read_text())["step"])


def _step(text: str) -> int:
    """lerobot's `format_big_number`: 950, 1K, 1.5K, 2M."""
    scale = {"K": 1_000, "M": 1_000_000, "B": 1_000_000_000}.get(text[-1:], 1)
    return round(float(text[:-1] if scale > 1 else text) * scale)


def parse_update_seconds(log_text: str) -> list[tuple[int, float, float]]:
    """(step, update seconds, data seconds) per `lerobot-train` log line (averages over its log interval)."""
    return [(_step(m.group(1)), float(m.group(2)), float(m.group(3))) for m in _LOG_LINE.finditer(log_text)]


def parse_progress(line: str) -> tuple[int, dict[str, float]] | None:
    """(step, {loss, grad_norm, lr}) from one `lerobot-train` log line, or None for other lines."""
    m = _LOSS_LINE.search(line)
    if m is None:
        return None
    values = {"loss": float(m.group(2))}
    if m.group(3):
        values["grad_norm"] = float(m.group(3))
    if m.group(4):
        values["lr"] = float(m.group(4))
    return _step(m.group(1)), values


def _run_forwarding(cmd: list[str], log_path: Path, steps: int, initial: int, track: Track | None) -> int:
    """Run `cmd`, every output line to `log_path`; its training progress to a console bar and to `track`."""
    with open(log_path, "a") as log, tqdm(total=steps, initial=initial, desc="lerobot-train") as bar:
        log.write(f"$ {' '.join(cmd)}\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=offline_env(), text=True,
                                errors="replace", bufsize=1)
        assert proc.stdout is not None
        for line in proc.stdout:
            log.write(line)
            progress = parse_progress(line)
            if progress is not None:
                step, values = progress
                bar.update(max(0, step - bar.n))
                bar.set_postfix_str(f"loss {values['loss']:.4f}", refresh=False)
                if track is not None:
                    track(step, values)
        return proc.wait()


def train(spec: PeerSpec, log_path: Path, track: Track | None = None) -> tuple[Path, dict]:
    """Run (or resume, or skip if finished) `lerobot-train`; returns the final pretrained_model dir and timing.
    Its log goes to `log_path`; the logged steps show as a console progress bar and go to `track`."""
    done = last_checkpoint(spec.output_dir)
    if done is not None and done[1] >= spec.steps:
        return done[0], {"resumed_from": done[1], "train_seconds": 0.0}
    if done is not None:  # resume: lerobot-train reloads its saved train_config.json
        cmd = [*lerobot_train_command(), f"--config_path={done[0] / 'train_config.json'}", "--resume=true",
               f"--steps={spec.steps}"]
        resumed = done[1]
    else:
        if spec.output_dir.exists():
            shutil.rmtree(spec.output_dir)  # started but never checkpointed: lerobot-train refuses a used dir
        cmd = [*lerobot_train_command(), *spec.args()]
        resumed = 0
    log_path.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    rc = _run_forwarding(cmd, log_path, spec.steps, resumed, track)
    seconds = time.time() - start
    finished = last_checkpoint(spec.output_dir)
    if rc != 0 or finished is None or finished[1] < spec.steps:
        tail = "\n".join(log_path.read_text(errors="replace").splitlines()[-25:])
        raise LeRobotTrainError(f"lerobot-train exited with {rc} (checkpoint: {finished}); full log {log_path}. "
                                f"Last lines:\n{tail}")
    return finished[0], {"resumed_from": resumed, "train_seconds": round(seconds, 1)}
