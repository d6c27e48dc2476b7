"""The synthesis plan's options: `synth.extra_starts` (first frames of demos outside the regime widen the plan, and
nothing else) and `synth.variation_guidance` (a guidance weight for the variation rollouts alone)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dreamfoca.artifacts import Demos, Synthetic
from dreamfoca.data.regimes import extra_starts
from dreamfoca.pipeline.cli import main, stage_dir
from stages.synthesize import plan_jobs


def test_extra_starts_take_each_task_s_lowest_spare_episodes_and_borrow_its_regime_demos_round_robin():
    tasks = {0: "a", 1: "b", 2: "a", 3: "a", 4: "b", 5: "a", 6: "b", 7: "a"}
    regime = [2, 3, 4]
    got = extra_starts(tasks, regime, 2)
    assert got == {0: 2, 5: 3, 1: 4, 6: 4}
    assert all(tasks[ep] == tasks[t] and ep not in regime and t in regime for ep, t in got.items())
    assert extra_starts(tasks, regime, 0) == {}
    with pytest.raises(ValueError, match="synth.extra_starts=3, but b has only 2 demos outside the regime"):
        extra_starts(tasks, regime, 3)


def test_a_plan_with_extra_starts_keeps_every_regime_job_and_prompts_each_extra_start_with_its_own_setting():
    rows = {ep: {"task": f"do {t}", "task_name": t, "sections": {"Setting": f"scene of episode {ep}. More."}}
            for ep, t in {0: "a", 1: "a", 2: "b"}.items()}
    variations = [{"source": "a", "instruction": "do a differently"}]
    plain = plan_jobs(rows, [0, 2], variations, 2, 7)
    wider = plan_jobs(rows, [0, 2], variations, 2, 7, extra={1: 0})
    assert wider[:len(plain)] == plain
    added = wider[len(plain):]
    assert [j["instruction"] for j in added] == ["do a", "do a", "do a differently", "do a differently"]
    assert all(j["source_episode"] == 1 and j["template_episode"] == 0 for j in added)
    assert all("scene of episode 1" in j["prompt"] for j in added)
    assert len({j["id"] for j in wider}) == len(wider) and len({j["seed"] for j in wider}) == len(wider)


@pytest.mark.parametrize("source", ["oracle", "worldmodel"])
def test_synthesize_with_extra_starts_adds_their_videos_and_changes_no_other(smoke_synth, tmp_path, source):
    """Regime 10 of the smoke demos (one per task): one extra start per task rolls out from a first frame outside
    the regime, with its own initial state; the regime's videos are the plain plan's, score for score."""
    outputs = tmp_path / "outputs"
    shutil.copytree(smoke_synth, outputs, ignore=shutil.ignore_patterns("_locks"))
    args = ["stage=synthesize", "profile=smoke", "regime=10", f"synthesize.source={source}"]
    assert main([*args, f"outputs={outputs}"]) == 0
    assert main([*args, "synth.extra_starts=1", f"outputs={outputs}"]) == 0
    plain = Synthetic(stage_dir(args, "synthesize", outputs))
    wider = Synthetic(stage_dir([*args, "synth.extra_starts=1"], "synthesize", outputs))

    def records(syn: Synthetic) -> list[dict]:
        return [json.loads(line) for line in (syn.root / "all_rollouts.jsonl").read_text().splitlines()]

    before, after = records(plain), records(wider)
    assert after[:len(before)] == before
    added = after[len(before):]
    demos = Demos(next((outputs / "demos").iterdir()))
    regime, tasks = set(demos.regime(10)), {r["episode_index"]: r["task_name"] for r in demos.rows}
    assert {tasks[r["source_episode"]] for r in added} == {tasks[ep] for ep in regime}
    assert len({r["source_episode"] for r in added}) == len(regime)  # one extra start per task
    for r in added:
        assert r["source_episode"] not in regime and r["template_episode"] in regime
        assert tasks[r["template_episode"]] == tasks[r["source_episode"]] == r["source_task"]
    assert wider.stats["extra_starts"] == {"rollouts": len(added), "kept": sum(r["kept"] for r in added)}
    assert wider.stats["rollouts"] == len(after) and "extra_starts" not in plain.stats
    if source == "oracle":  # the simulator's videos start from the extra start's own state, and pass the critic
        assert sum(r["kept"] for r in added) > 0


def test_more_extra_starts_than_demos_outside_the_regime_is_a_one_line_error_before_anything_is_written(
        tmp_path, capsys):
    outputs = tmp_path / "outputs"
    # the smoke demos are 3 per task: regime 10 keeps 1 of them, so 2 are spare
    assert main(["stage=synthesize", "profile=smoke", "regime=10", "synth.extra_starts=3", f"outputs={outputs}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("synth.extra_starts=3: regime 10 leaves 2 of the 3 demos per task outside it; set 1..2, "
                            "or null for none")
    assert not outputs.exists() or not any(outputs.rglob("*.json"))


def test_variation_guidance_samples_the_variation_rollouts_and_only_them(smoke_synth, tmp_path):
    """Variations batch apart under their own weight: changing it changes every variation video and no other;
    changing worldmodel.guidance with it held changes every other video and no variation."""
    outputs = tmp_path / "outputs"
    shutil.copytree(smoke_synth, outputs, ignore=shutil.ignore_patterns("_locks"))
    runs = {"a": ["worldmodel.guidance=2", "synth.variation_guidance=3"],
            "b": ["worldmodel.guidance=2", "synth.variation_guidance=6"],
            "c": ["worldmodel.guidance=5", "synth.variation_guidance=3"]}
    videos = {}
    for name, extra in runs.items():
        args = ["stage=synthesize", "profile=smoke", *extra]
        assert main([*args, f"outputs={outputs}"]) == 0
        root = stage_dir(args, "synthesize", outputs)
        rows = [json.loads(line) for line in (root / "all_rollouts.jsonl").read_text().splitlines()]
        videos[name] = {r["id"]: (r["is_variation"], np.load(root / "rollouts" / f"{r['id']}.npz")["img_agentview"])
                        for r in rows}
    ids = list(videos["a"])
    assert any(videos["a"][i][0] for i in ids) and not all(videos["a"][i][0] for i in ids)

    def same(x: str, y: str, i: str) -> bool:
        return bool(np.array_equal(videos[x][i][1], videos[y][i][1]))

    for i in ids:
        variation = videos["a"][i][0]
        assert same("a", "b", i) != variation, i  # the variation weight reaches the variations alone
        assert same("a", "c", i) == variation, i  # and the plan's weight everything else
