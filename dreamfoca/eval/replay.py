"""Replay consistency: is the motion in a video physically executable?

A video's pseudo-actions (the IDM's labels of its frames) are replayed open loop in the simulator from the
initial state the video started from (its source demo's seed), pursuing the video's own instruction. The video
counts as consistent when the instruction's success predicate holds at some step of the replay. Pixel metrics
cannot tell a plausible-looking video from one whose motion no robot could make; this can. The same number for
the simulator's own videos of the same plan (oracle) and for real held-out demos is the ceiling that the IDM and
the open-loop replay allow.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from dreamfoca.sim.env import TabletopEnv
from dreamfoca.worldmodel.oracle import instruction_task


@dataclass(frozen=True)
class ReplayJob:
    """One labelled video: the target task whose scene it shows, the simulator seed of its first frame, the
    instruction it was made for, and its pseudo-actions (T, 4) at control rate."""

    source_task: str
    demo_seed: int
    instruction: str
    actions: np.ndarray


@dataclass(frozen=True)
class Replay:
    """What one open-loop replay did: whether it achieved its instruction, and the hand's height (m) when its
    first close command after an open one came (None when the gripper never closes that way, as in a push that
    starts closed, or the replay succeeded before): where the labelled motion grasps."""

    achieved: bool
    grasp_height: float | None


def replay(job: ReplayJob) -> Replay:
    """The job's actions open loop from its initial state, pursuing its instruction (the replay lasts as long
    as the video: no step limit beyond its actions); it stops at the first step where the instruction holds."""
    env = TabletopEnv(job.source_task, max_steps=max(1, len(job.actions)))
    try:
        env.reset_state(job.demo_seed)
        env.retarget(instruction_task(job.source_task, job.instruction))
        opened, grasp = False, None
        for action in job.actions:
            if action[3] <= 0:
                opened = True
            elif opened and grasp is None:
                grasp = float(env.hand_pos()[2])
            success, _ = env.advance(action)
            if success:
                return Replay(True, grasp)
        return Replay(False, grasp)
    finally:
        env.close()


def replay_consistency(jobs: Iterable[ReplayJob]) -> dict:
    """The share of videos whose replay achieves their instruction, overall and per instruction, and where the
    replayed hand grasps (`replay_summary`)."""
    return replay_summary((job.instruction, replay(job)) for job in jobs)


def replay_summary(outcomes: Iterable[tuple[str, Replay]]) -> dict:
    """`replay_consistency` of replays already run, (instruction, Replay) per video: how many achieved their
    instruction, overall and per instruction, and the replayed hand's grasp height (mean and sample std in cm
    over the videos that grasp)."""
    per: dict[str, list[bool]] = {}
    heights = []
    for instruction, r in outcomes:
        per.setdefault(instruction, []).append(r.achieved)
        if r.grasp_height is not None:
            heights.append(100 * r.grasp_height)
    achieved = [ok for oks in per.values() for ok in oks]
    return {"videos": len(achieved), "achieved": int(sum(achieved)),
            "share": round(sum(achieved) / len(achieved), 4) if achieved else None,
            "per_instruction": {k: {"videos": len(v), "achieved": int(sum(v))} for k, v in sorted(per.items())},
            "grasp_height_cm": {"videos": len(heights),
                                "mean": round(float(np.mean(heights)), 2) if heights else None,
                                "std": round(float(np.std(heights, ddof=1)), 2) if len(heights) > 1 else None}}
