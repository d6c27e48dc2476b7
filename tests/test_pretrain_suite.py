"""The multitask pretraining suite: LIBERO-90's idea on our scenes. Target scenes, target grammar, and not one
target task in it, by instruction string or by what the sub-goals ask for."""

from __future__ import annotations

import json

import pytest

from dreamfoca.artifacts import Suite
from dreamfoca.data.recording import record_episode
from dreamfoca.pipeline.cli import main, stage_dir
from dreamfoca.pipeline.config import ConfigError, load_config
from dreamfoca.sim.env import TabletopEnv
from dreamfoca.sim.instructions import parse_instruction
from dreamfoca.sim.tasks import (
    NOVEL_TASKS,
    PLAY_TASKS,
    PRETRAIN_TASKS,
    SCENE_TASKS,
    SCENES,
    TARGET_TASKS,
    novel_tasks,
    pretraining_tasks,
    semantics,
)


def _read(task) -> list:
    """The sub-goals that the instruction's words say, in the target suite's grammar."""
    return parse_instruction(task.instruction, SCENES[task.scene])


def test_the_suite_has_thirty_tasks_and_more_in_every_target_scene():
    assert len(SCENE_TASKS) >= 30
    for scene in ("object", "spatial", "goal", "long"):
        assert sum(t.scene == scene for t in SCENE_TASKS.values()) >= 3, scene
        assert all(t.family == f"pretrain_{t.scene}" for t in SCENE_TASKS.values())
    kinds = {g.kind for t in SCENE_TASKS.values() for g in t.subgoals}
    assert kinds == {"on", "in", "stack", "push"}
    assert any(len(t.subgoals) == 2 for t in SCENE_TASKS.values())  # two-step compositions
    assert len(PRETRAIN_TASKS) == len(SCENE_TASKS) + len(PLAY_TASKS)  # no name collides


def test_no_pretraining_task_is_a_target_task_by_words_or_by_meaning():
    """Parses both suites: every target-grammar instruction says exactly its declared sub-goals, and no
    pretraining task shares a target's instruction or its set of sub-goals (order aside)."""
    target_words = {t.instruction for t in TARGET_TASKS.values()}
    target_meaning = {semantics(_read(t)) for t in TARGET_TASKS.values()}
    assert target_meaning == {semantics(t.subgoals) for t in TARGET_TASKS.values()}
    for t in TARGET_TASKS.values():
        assert _read(t) == list(t.subgoals), t.name
    for t in SCENE_TASKS.values():
        assert _read(t) == list(t.subgoals), t.name  # the words mean what the suite declares
    for t in PRETRAIN_TASKS.values():
        assert t.instruction not in target_words, t.name
        assert semantics(t.subgoals) not in target_meaning, t.name
    # a target's single steps may recur (as in LIBERO-90), its whole task never: e.g. the long suite's first step
    steps = {g for t in SCENE_TASKS.values() for g in t.subgoals}
    assert any(g in steps for t in TARGET_TASKS.values() if len(t.subgoals) == 2 for g in t.subgoals)


def test_novel_tasks_are_demonstrated_nowhere_yet_speak_the_target_grammar():
    """Prompts only: no target task (whose demos `demos` records) and no pretraining task shares a novel task's
    words or sub-goal set; each is in a target scene and says its sub-goals in the grammar."""
    assert len(NOVEL_TASKS) >= 4
    demonstrated = [*TARGET_TASKS.values(), *PRETRAIN_TASKS.values()]
    words = {t.instruction for t in demonstrated}
    meaning = {semantics(t.subgoals) for t in demonstrated}
    for t in NOVEL_TASKS.values():
        assert t.scene in ("object", "spatial", "goal", "long") and _read(t) == list(t.subgoals), t.name
        assert t.instruction not in words and semantics(t.subgoals) not in meaning, t.name
    assert not set(NOVEL_TASKS) & {t.name for t in demonstrated}


def test_novel_tasks_take_null_all_a_family_or_names():
    """`synth.novel_tasks` reads as the other task lists: one name is a name, not a string of letters."""
    assert novel_tasks(None) == [] and novel_tasks("all") == list(NOVEL_TASKS.values())
    goal = [t.name for t in novel_tasks("novel_goal")]
    assert goal and goal == [n for n, t in NOVEL_TASKS.items() if t.family == "novel_goal"]
    assert [t.name for t in novel_tasks("novel_goal_blue_basket")] == ["novel_goal_blue_basket"]
    assert [t.name for t in novel_tasks(["novel_goal_blue_basket"])] == ["novel_goal_blue_basket"]
    load_config({"synth.novel_tasks": "novel_goal"})


def test_play_tasks_all_stays_the_primitives_and_multitask_adds_the_scene_tasks():
    assert [t.name for t in pretraining_tasks("all")] == list(PLAY_TASKS)  # unchanged: play hashes stay valid
    assert [t.name for t in pretraining_tasks("multitask")] == list(PRETRAIN_TASKS)
    assert {t.name for t in pretraining_tasks("pretrain_spatial")} == {n for n in SCENE_TASKS if "spatial" in n}
    load_config({"play.tasks": "multitask"})
    with pytest.raises(ConfigError, match="play.tasks"):
        load_config({"play.tasks": "[object_red_plate]"})  # a target task is not a pretraining task


@pytest.mark.parametrize("task", ["pre_spatial_stack_right_left", "pre_goal_on_red_plate_in_blue_basket",
                                  "pre_object_push_red_front", "pre_long_in_green_basket_stack_blue_red"])
def test_the_expert_solves_pretraining_tasks_of_every_kind(task):
    env = TabletopEnv(task)
    assert all(record_episode(env, seed).success for seed in range(3))


def test_the_base_vla_pretrains_on_the_multitask_suite(tmp_path):
    """`stage=pretrain_policy profile=smoke play.tasks=multitask`: the play stage records every pretraining task
    (each in its own scene, the expert succeeding), V pretrains on it, and the base VLA trains on all of its
    episodes."""
    args = ["stage=pretrain_policy", "profile=smoke", "play.tasks=multitask"]
    assert main([*args, f"outputs={tmp_path}"]) == 0
    rows = Suite(stage_dir(args, "play", tmp_path)).rows
    assert sorted({r["task_name"] for r in rows}) == sorted(PRETRAIN_TASKS) and all(r["success"] for r in rows)
    assert {r["family"] for r in rows} == {"play", "pretrain_object", "pretrain_spatial", "pretrain_goal",
                                           "pretrain_long"}
    metrics = json.loads((stage_dir(args, "pretrain_policy", tmp_path) / "metrics.json").read_text())
    assert metrics["train_episodes"] == len(rows) and metrics["steps"] > 0
