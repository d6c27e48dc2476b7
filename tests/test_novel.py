"""New behaviours from prompts alone: novel tasks in the synthesis plan, and every ablation cell scored on them."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

from dreamfoca.artifacts import Evaluation, Synthetic
from dreamfoca.data.lerobot_io import open_dataset
from dreamfoca.pipeline.cli import main, stage_dir
from dreamfoca.sim.tasks import NOVEL_TASKS, TARGET_TASKS
from stages.ablate import NOVEL_TITLE

METHODS = "[baseline,igm,foca_dg,foca_dg_oracle]"


def test_a_smoke_ablation_learns_novel_tasks_from_their_videos_only(smoke_synth, tmp_path):
    """`stage=ablate profile=smoke synth.novel_tasks=all`: every novel instruction is rolled out on its scene's
    regime demos (world model and oracle), kept videos carry it as their LeRobot task, each cell is evaluated on
    the target tasks and again on the novel ones, and report.md has the novel section with paired rows."""
    outputs = tmp_path / "outputs"
    shutil.copytree(smoke_synth, outputs, ignore=shutil.ignore_patterns("_locks"))
    args = ["stage=ablate", "profile=smoke", "synth.novel_tasks=all", f"ablate.methods={METHODS}"]
    assert main([*args, f"outputs={outputs}"]) == 0
    novel_sets = [Synthetic(d) for d in (outputs / "synthesize").iterdir() if "novel" in Synthetic(d).stats]
    assert {s.stats["source"] for s in novel_sets} == {"worldmodel", "oracle"}
    for syn in novel_sets:
        planned = [json.loads(line) for line in (syn.root / "all_rollouts.jsonl").read_text().splitlines()]
        for name, t in NOVEL_TASKS.items():
            mine = [r for r in planned if r.get("novel_task") == name]
            assert mine and all(r["instruction"] == t.instruction for r in mine), name
            assert all(TARGET_TASKS[r["source_task"]].scene == t.scene for r in mine)  # its scene's first frames
            assert syn.stats["novel"][name]["rollouts"] == len(mine)
        assert (syn.root / "contact_sheet_novel.png").exists()
        kept = [r for r in syn.rows if "novel_task" in r]
        if kept:  # the dataset's task strings are the videos' instructions
            ds = open_dataset(syn.dataset)
            assert {r["instruction"] for r in kept} <= set(map(str, ds.meta.tasks.index))
    plain_args = ["stage=synthesize", "profile=smoke"]
    assert main([*plain_args, f"outputs={outputs}"]) == 0  # done already, unless another test changed the tree
    plain = Synthetic(stage_dir(plain_args, "synthesize", outputs))
    with_novel = Synthetic(stage_dir(["stage=synthesize", "profile=smoke", "synth.novel_tasks=all"], "synthesize",
                                     outputs))

    def scores(syn: Synthetic) -> dict[str, dict]:
        lines = (syn.root / "all_rollouts.jsonl").read_text().splitlines()
        return {r["id"]: r["critic"] for r in map(json.loads, lines)}

    before, after = scores(plain), scores(with_novel)
    assert before and all(after[i] == c for i, c in before.items())  # adding novel tasks changed no other video
    oracle = next(s for s in novel_sets if s.stats["source"] == "oracle")
    assert sum(v["kept"] for v in oracle.stats["novel"].values()) > 0  # the expert's videos of them pass the critic
    ablate = stage_dir(args, "ablate", outputs)
    cells = json.loads((ablate / "cells.json").read_text())
    novel_cells = [c for c in cells if c["overrides"].get("evaluate.suite") == "novel"]
    assert len(novel_cells) == 4 and len(cells) == 8
    for c in novel_cells:
        metrics = Evaluation(outputs / c["evaluate_dir"]).metrics
        assert metrics["suite"] == "novel" and set(metrics["per_task"]) == set(NOVEL_TASKS)
        target = next(t for t in cells if t["method"] == c["method"] and t is not c)
        assert target["policy_dir"] == c["policy_dir"]  # the same policy, scored on other tasks
    # a target-task evaluation ignores synth.novel_tasks, so a policy that reads no videos keeps its evaluation
    baseline = next(c for c in cells if c["method"] == "baseline" and c not in novel_cells)
    eval_args = ["stage=evaluate", "profile=smoke",
                 *(f"{k}={'null' if v is None else v}" for k, v in baseline["overrides"].items())]
    assert stage_dir(eval_args, "evaluate", outputs) == outputs / baseline["evaluate_dir"]
    assert stage_dir([*eval_args, "synth.novel_tasks=all"], "evaluate", outputs) == outputs / baseline["evaluate_dir"]
    # that evaluation was built in the fixture's outputs and copied here: its policy is found under this root
    assert (outputs / baseline["policy_dir"]).is_dir() and baseline["policy_dir"].startswith("baseline/")
    with open(ablate / "results_novel.csv") as f:
        assert {r["task"] for r in csv.DictReader(f)} == set(NOVEL_TASKS)
    report = (ablate / "report.md").read_text()
    novel = report[report.index(NOVEL_TITLE):]
    assert "| FOCA(D.G.) | baseline | " in novel and "| FOCA(D.G.) | FOCA(D.G.) oracle videos | " in novel
    # evaluation videos of chosen trials: the replay reproduces each recorded outcome, and the outputs are untouched
    igm = next(c for c in novel_cells if c["method"] == "igm")
    recorded = Evaluation(outputs / igm["evaluate_dir"]).trials()
    before = sorted(p.relative_to(outputs) for p in outputs.rglob("*"))
    videos = tmp_path / "videos"
    script = Path(__file__).resolve().parents[1] / "bench" / "eval_videos.py"
    subprocess.run([sys.executable, str(script), "--outputs", str(outputs), "--evaluate", igm["evaluate_dir"],
                    "--successes", "1", "--failures", "1", "--out", str(videos)], check=True)
    summary = json.loads((videos / "videos.json").read_text())
    assert summary["policy_dir"] == igm["policy_dir"]
    wanted = {(t, w) for (t, _), w in recorded.items()}  # every task's outcomes that occurred, one trial each
    assert {(r["task"], int(r["recorded_success"])) for r in summary["trials"]} == wanted
    for r in summary["trials"]:
        assert recorded[r["task"], r["seed"]] == r["recorded_success"] == r["replayed_success"], r
        assert (videos / r["video"]).stat().st_size > 0
    assert summary["reproduced"] == len(summary["trials"]) and (videos / "filmstrip.png").exists()
    assert sorted(p.relative_to(outputs) for p in outputs.rglob("*")) == before
