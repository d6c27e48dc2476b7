"""Stage `play`: the pretraining suite as a LeRobot dataset, disjoint from the target tasks."""

from __future__ import annotations

import json

from dreamfoca.data.lerobot_io import open_dataset
from dreamfoca.pipeline.cli import main
from dreamfoca.sim.tasks import EXPLORE_TASK, PLAY_TASKS, TARGET_TASKS


def test_play_stage_writes_skills_and_exploration(tmp_path):
    assert main(["stage=play", "profile=smoke", f"outputs={tmp_path}", "play.episodes_per_task=1",
                 "play.tasks=[play_reach_red,play_lift_green,play_push_blue_left,play_place_yellow_back,"
                 f"{EXPLORE_TASK}]", "play.explore_episodes=2"]) == 0
    (stage_dir,) = (tmp_path / "play").iterdir()
    ds = open_dataset(stage_dir / "dataset", required=["action", "observation.roi.wrist"])
    rows = [json.loads(line) for line in (stage_dir / "episodes.jsonl").read_text().splitlines()]
    assert [r["task_name"] for r in rows].count(EXPLORE_TASK) == 2
    assert ds.num_episodes == len(rows) == 6
    instructions = set(ds.meta.tasks.index)
    assert instructions == {PLAY_TASKS[r["task_name"]].instruction for r in rows}
    assert not instructions & {t.instruction for t in TARGET_TASKS.values()}
    stats = json.loads((stage_dir / "expert_stats.json").read_text())
    assert set(stats) == {r["task_name"] for r in rows}
