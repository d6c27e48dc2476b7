"""Readers of the pipeline's artifacts: one class per upstream output, so no stage re-parses another's files.

Each reader wraps a finished stage dir (`outputs/<stage>/<hash>/`) and knows its layout: where the dataset is,
which JSON holds what, and the checks that every consumer needs (a checkpoint trained on another V, an empty
synthetic set). Stages open their inputs through these and never build paths into another stage's dir.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from dreamfoca.atomic import read_jsonl
from dreamfoca.errors import UserFacingError
from dreamfoca.vision.encoder import CheckpointError, FrozenVision, load_vision


class ArtifactError(UserFacingError, ValueError):
    """An upstream output that cannot be used as it is; the message names it and the fix."""


def require_same_vision(extra: dict, vision_hash: str, path: Path, stage: str) -> None:
    """A checkpoint's recorded V must be the V it is used with: its features mean nothing under another."""
    if extra.get("vision_hash") != vision_hash:
        raise CheckpointError(f"{path} was trained on another V ({extra.get('vision_hash')} vs {vision_hash}); "
                              f"rerun stage={stage} force=true")


class Artifact:
    """A finished stage dir."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def json(self, name: str) -> Any:
        return json.loads((self.root / name).read_text())

    @cached_property
    def done(self) -> dict:
        """The stage's completion record: its config subset and the upstream dirs it was built from."""
        return self.json("done.json")

    def upstream(self, stage: str) -> Path:
        """The `stage` dir this one was built from, looked up beside this one (`<outputs>/<stage>/<hash>`), so
        an outputs tree that was copied or moved still resolves."""
        recorded = self.done["upstream"].get(stage)
        if recorded is None:
            raise ArtifactError(f"{self.root} was not built from a {stage} stage (its upstream: "
                                f"{', '.join(self.done['upstream'])}); pass the dir of a stage that was")
        return self.root.parent.parent / stage / Path(recorded).name

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.root})"


class Pretrain(Artifact):
    """Stage `pretrain`: the frozen encoder V (computing on `device`; it takes and gives tensors on any device)."""

    def __init__(self, root: Path, device: str = "cpu"):
        super().__init__(root)
        self.device = device

    @cached_property
    def vision(self) -> FrozenVision:
        return load_vision(self.root / "vision.pt").to(self.device)

    @cached_property
    def vision_hash(self) -> str:
        return self.json("metrics.json")["vision_hash"]


class PretrainVideo(Artifact):
    """Stage `pretrain_video`: the base video model."""

    def load(self, vision_hash: str):
        """The base video model, checked against the V it is used with."""
        from dreamfoca.worldmodel.checkpoint import load_video_model

        path = self.root / "video_base.pt"
        model, extra = load_video_model(path)
        require_same_vision(extra, vision_hash, path, "pretrain_video")
        return model


class Suite(Artifact):
    """Stages `demos` and `play`: a LeRobot dataset of expert episodes with one row per episode."""

    @property
    def dataset(self) -> Path:
        return self.root / "dataset"

    @cached_property
    def rows(self) -> list[dict]:
        """Per episode: episode_index, task_name, family, seed, instruction, length, success."""
        return read_jsonl(self.root / "episodes.jsonl")

    @property
    def seeds(self) -> dict[int, int]:
        """Episode index -> the simulator seed of its initial state."""
        return {r["episode_index"]: int(r["seed"]) for r in self.rows}


class Demos(Suite):
    """Stage `demos`: the target tasks' demo superset, its nested regimes and the held-out eval seeds."""

    def regime(self, percent: int) -> list[int]:
        """Episode indices of a regime (a nested subset: regime 10 is inside 40, which is inside 100)."""
        regimes = self.json("regimes.json")["regimes"]
        if str(percent) not in regimes:
            raise ArtifactError(f"{self.root} has no regime {percent} (it has {sorted(map(int, regimes))}); "
                                f"add it to demos.regimes")
        return regimes[str(percent)]

    def eval_seeds(self, n: int) -> list[int]:
        """The first n held-out initial states (disjoint from every demo and play seed)."""
        return self.json("eval_seeds.json")["seeds"][:n]


class Annotations(Artifact):
    """Stage `annotate`: the structured description and prompts of every demo episode."""

    @cached_property
    def rows(self) -> dict[int, dict]:
        return {r["episode_index"]: r for r in read_jsonl(self.root / "annotations.jsonl")}

    @property
    def variations(self) -> list[dict]:
        return self.json("prompt_variations.json")


class Synthetic(Artifact):
    """Stage `synthesize`: the critic-kept action-free videos as a LeRobot dataset."""

    @property
    def dataset(self) -> Path:
        return self.root / "dataset"

    @cached_property
    def stats(self) -> dict:
        return self.json("synth_stats.json")

    @cached_property
    def rows(self) -> list[dict]:
        """Per kept video: source episode and task, instruction, prompt, seed, critic scores."""
        return read_jsonl(self.root / "episodes.jsonl")

    def replay_rows(self, demo_seeds: dict[int, int]) -> dict[int, dict]:
        """Per kept video (by index): its row with the simulator seed of its source demo's first frame (`demo_seed`,
        from `Demos.seeds`), where a replay of its labels starts."""
        return {k: {**r, "demo_seed": demo_seeds[r["source_episode"]]} for k, r in enumerate(self.rows)}

    def hand_paths(self) -> dict[int, np.ndarray]:
        """Per kept video (by index) the hand path it was made from: (1 + K, 4) the hand's x, y, z and finger gap in
        metres at each keyframe (`hand_path`); a clear error where the videos carry none."""
        if any("hand_path" not in r for r in self.rows):
            raise ArtifactError(f"the videos in {self.root} carry no hand path: only the oracle's videos and those of "
                                f"a video model whose track carries the hand (worldmodel.track_hand=true) have one")
        return {k: np.asarray(r["hand_path"], dtype=np.float32) for k, r in enumerate(self.rows)}

    def require_kept(self) -> Synthetic:
        """Self, or a clear error when the critic kept no video."""
        if self.stats["kept"] == 0:
            raise ArtifactError(f"the synthetic dataset in {self.root} is empty: the critic kept 0 of "
                                f"{self.stats['rollouts']} rollouts; lower critic.threshold or improve the video "
                                f"model")
        return self


class FinetunedVideo(Artifact):
    """Stage `finetune_video`: the regime's video model."""

    def load(self, vision_hash: str, stride: int):
        """(model, its hash), checked against V and the keyframe stride the caller plans with."""
        from dreamfoca.worldmodel.checkpoint import load_video_model

        path = self.root / "video.pt"
        model, extra = load_video_model(path)
        require_same_vision(extra, vision_hash, path, "finetune_video")
        if model.cfg.stride != stride:
            raise CheckpointError(f"{path} predicts keyframes every {model.cfg.stride} steps but "
                                  f"worldmodel.stride={stride}; rerun finetune_video force=true")
        return model, self.json("metrics.json")["model_hash"]


class PolicyArtifact(Artifact):
    """A policy stage (`pretrain_policy`, `baseline`, `foca`, `phase1`, `phase2`, `igm`): `policy.pt`."""

    @property
    def path(self) -> Path:
        return self.root / "policy.pt"

    def load(self, vision_hash: str):
        """(VLA, its checkpoint extras), checked against V."""
        from dreamfoca.policy.checkpoint import load_policy

        model, extra = load_policy(self.path)
        require_same_vision(extra, vision_hash, self.path, self.root.parent.name)
        return model, extra


class Evaluation(Artifact):
    """Stage `evaluate` (or `peer`, which writes the same files): per-trial outcomes and their summary."""

    @cached_property
    def metrics(self) -> dict:
        return self.json("metrics.json")

    def trials(self) -> dict[tuple[str, int], int]:
        """(task, initial-state seed) -> success."""
        from dreamfoca.eval.paired import read_trials

        return read_trials(self.root)

    def seeded_trials(self, seed: int) -> dict[tuple[int, str, int], int]:
        """(training seed, task, initial-state seed) -> success: the trials keyed for a paired comparison
        across training seeds (`eval.paired.Trials`)."""
        return {(seed, *k): v for k, v in self.trials().items()}


class IDMArtifact(Artifact):
    """Stage `idm`: the inverse dynamics model."""

    def load(self, vision_hash: str):
        from dreamfoca.idm.model import load_idm

        path = self.root / "idm.pt"
        model, extra = load_idm(path)
        require_same_vision(extra, vision_hash, path, "idm")
        return model, extra
