"""LeRobot interop: the `dreamfoca` env plugin under `lerobot-eval`, the features contract, the `peer` stage."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dreamfoca.pipeline.cli import main, stage_dir
from dreamfoca.sim.tasks import TARGET_TASKS

PEER = ["stage=peer", "profile=smoke"]


@pytest.fixture(scope="module")
def peer_dir(smoke_demos) -> Path:
    """The smoke-profile `peer` stage: a tiny ACT trained by lerobot-train for a few steps, then evaluated."""
    outputs = smoke_demos.parents[1]
    assert main([*PEER, f"outputs={outputs}"]) == 0
    return stage_dir(PEER, "peer", outputs)


def test_features_map_matches_the_demo_dataset(smoke_demos):
    import numpy as np
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    from dreamfoca.interop.env_config import DreamfocaEnv
    from dreamfoca.interop.gym_env import LeRobotTabletopEnv

    info = json.loads((smoke_demos / "dataset" / "meta" / "info.json").read_text())
    from_dataset = dataset_to_policy_features(info["features"])
    size = info["features"]["observation.images.agentview"]["shape"][0]
    from_env = env_to_policy_features(DreamfocaEnv(image_size=size))
    needed = {k for k in from_dataset if k in ("action", "observation.state") or k.startswith("observation.images")}
    assert set(from_env) == needed  # every key a policy needs at inference; boxes are training-only
    for key in needed:
        assert from_env[key].type == from_dataset[key].type, key
        assert tuple(from_env[key].shape) == tuple(from_dataset[key].shape), key
    # and the env's real observations arrive under exactly those keys and shapes in LeRobot's rollout loop
    env = LeRobotTabletopEnv("object_red_plate", image_size=size, max_steps=5)
    obs, _ = env.reset(seed=0)
    batch = preprocess_observation({"pixels": {c: v[None] for c, v in obs["pixels"].items()},
                                    "agent_pos": obs["agent_pos"][None]})
    env.close()
    assert {k: tuple(v.shape[1:]) for k, v in batch.items()} == \
        {k: tuple(f.shape) for k, f in from_env.items() if k != "action"}
    assert np.isfinite(batch["observation.state"].numpy()).all()


def test_unknown_task_lists_the_valid_ones():
    from dreamfoca.interop.env_config import DreamfocaEnv

    with pytest.raises(ValueError, match="valid tasks: object_red_plate"):
        DreamfocaEnv(task="object_red_plat")


def test_matched_budget_keeps_steps_times_batch():
    from dreamfoca.interop.lerobot_train import matched_budget

    assert matched_budget(2000, 64) == (2000, 64)
    assert matched_budget(2000, 64, peer_batch=32) == (4000, 32)
    assert matched_budget(2000, 64, peer_steps=10, peer_batch=8) == (10, 8)


def test_peer_stage_trains_act_and_evaluates_on_evaluates_seeds(peer_dir, smoke_demos):
    from dreamfoca.atomic import read_jsonl as read_rows
    from dreamfoca.eval.trials import task_horizons

    m = json.loads((peer_dir / "metrics.json").read_text())
    assert set(m["per_task"]) == set(TARGET_TASKS) and m["policy_stage"] == "peer"
    assert m["seeds"] == json.loads((smoke_demos / "eval_seeds.json").read_text())["seeds"][:5]
    from dreamfoca.pipeline.config import load_config, parse_cli

    cfg, _ = load_config(parse_cli(PEER))
    rows = read_rows(smoke_demos / "episodes.jsonl")
    assert m["horizons"] == task_horizons(rows, cfg.evaluate.horizon_factor, cfg.sim.max_steps)  # as evaluate's
    assert m["trials"] == 50 and 0.0 <= m["mean_success"] <= 1.0
    for task, row in m["per_task"].items():
        assert row["trials"] == 5 and row["mean_steps"] <= m["horizons"][task]
    with open(peer_dir / "trials.csv") as f:
        assert sum(int(r["success"]) for r in csv.DictReader(f)) == m["successes"]
    stats = json.loads((peer_dir / "train_stats.json").read_text())
    assert stats["steps"] * stats["batch"] == 4 * 8 and "--policy.pretrained_backbone_weights=null" in stats["command"]
    cfg = json.loads((peer_dir / "pretrained_model" / "config.json").read_text())
    assert cfg["type"] == "act" and cfg["n_action_steps"] == 4 and cfg["pretrained_backbone_weights"] is None
    # the dataset's observation.roi.* boxes are training-time annotations: never a policy input
    assert set(cfg["input_features"]) == {"observation.images.agentview", "observation.images.wrist",
                                          "observation.state"}
    assert cfg["input_features"]["observation.images.wrist"] == {"type": "VISUAL", "shape": [3, 64, 64]}
    assert "observation.roi.agentview" in json.loads((smoke_demos / "dataset/meta/info.json").read_text())["features"]
    assert not (peer_dir / "lerobot_train" / "checkpoints").exists()  # optimiser states are not kept


def test_lerobot_eval_runs_the_plugin_and_reports_pc_success(peer_dir, tmp_path):
    out = tmp_path / "eval"
    cmd = [str(Path(sys.executable).with_name("lerobot-eval")), "--env.discover_packages_path=dreamfoca.interop",
           "--env.type=dreamfoca", "--env.task=object_red_plate", "--env.episode_length=20",
           f"--policy.path={peer_dir / 'pretrained_model'}", "--policy.device=cpu",
           "--eval.n_episodes=2", "--eval.batch_size=1", "--seed=1000000", f"--output_dir={out}"]
    run = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"}, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 2 and 0.0 <= overall["pc_success"] <= 100.0
    assert "does not have 'task_description'" not in run.stderr  # the unwrapped env exposes its instruction


def test_ablate_reads_the_peer_row(peer_dir, smoke_demos):
    outputs = smoke_demos.parents[1]
    assert main(["stage=ablate", "profile=smoke", "ablate.methods=[act]", f"outputs={outputs}"]) == 0
    ab = stage_dir(["stage=ablate", "profile=smoke", "ablate.methods=[act]"], "ablate", outputs)
    with open(ab / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == {"act"} and len(rows) == len(TARGET_TASKS)
    assert {r["evaluate_dir"] for r in rows} == {str(peer_dir.relative_to(peer_dir.parents[1]))}


def test_an_interrupted_lerobot_train_resumes_from_its_last_checkpoint(smoke_demos, tmp_path):
    """Two steps with a checkpoint, then the same spec asked for four: the second call resumes at step 2."""
    from dataclasses import replace

    from _configs import DEFAULT

    from dreamfoca.interop.lerobot_train import PeerSpec, last_checkpoint, train

    spec = replace(PeerSpec.from_cfg(DEFAULT, dataset_root=smoke_demos / "dataset", output_dir=tmp_path / "train",
                                     episodes=[0, 1], steps=2, batch=2, seed=0, wandb_project="", wandb_mode="offline"),
                   dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_vae_encoder_layers=1,
                   chunk_size=4, n_action_steps=4, save_freq=2, num_workers=0)
    _, first = train(spec, tmp_path / "log.txt")
    assert first["resumed_from"] == 0 and last_checkpoint(spec.output_dir)[1] == 2
    model_dir, second = train(replace(spec, steps=4), tmp_path / "log.txt")
    assert second["resumed_from"] == 2
    assert last_checkpoint(spec.output_dir)[1] == 4 and (model_dir / "model.safetensors").exists()
    _, third = train(replace(spec, steps=4), tmp_path / "log.txt")  # finished: nothing reruns
    assert third == {"resumed_from": 4, "train_seconds": 0.0}
