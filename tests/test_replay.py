"""Replay consistency on cases whose answer is known: the expert's own actions, the same motion stripped of
its hand movement, and an instruction the motion does not serve."""

from __future__ import annotations

import numpy as np

from dreamfoca.data.recording import record_episode
from dreamfoca.eval.replay import ReplayJob, replay_consistency, replay_success
from dreamfoca.sim.env import TabletopEnv
from dreamfoca.sim.experts import ScriptedExpert
from dreamfoca.worldmodel.oracle import instruction_task

OWN = "put the red cube on the plate"
OTHER = "put the blue cube on the plate"


def _retargeted_expert_actions(source: str, seed: int, instruction: str) -> np.ndarray:
    """The actions an oracle video of `instruction` is made of: the expert on `source`'s layout, retargeted."""
    env = TabletopEnv(source, max_steps=200)
    env.reset_state(seed)
    env.retarget(instruction_task(source, instruction))
    agent = ScriptedExpert(env, seed + 1)
    actions = []
    while len(actions) < 200:
        a = agent.act()
        if agent.done:
            break
        actions.append(a)
        env.advance(a)
    env.close()
    return np.asarray(actions, np.float32)


def test_replay_passes_the_experts_motion_and_fails_a_motion_without_it():
    ep = record_episode(TabletopEnv("object_red_plate", max_steps=200), seed=5)
    assert ep.success and ep.instruction == OWN
    assert replay_success(ReplayJob("object_red_plate", 5, OWN, ep.action))
    still = ep.action.copy()
    still[:, :3] = 0.0  # the gripper opens and closes where it starts: nothing is moved
    assert not replay_success(ReplayJob("object_red_plate", 5, OWN, still))
    assert not replay_success(ReplayJob("object_red_plate", 5, OTHER, ep.action))  # the red cube is not blue
    late = ReplayJob("object_red_plate", 6, OWN, ep.action)  # another layout: the motion misses the cube
    assert not replay_success(late)
    # a prompt variation on the same layout, as an oracle video of it would show it
    variation = _retargeted_expert_actions("object_red_plate", 5, OTHER)
    assert replay_success(ReplayJob("object_red_plate", 5, OTHER, variation))
    summary = replay_consistency([ReplayJob("object_red_plate", 5, OWN, ep.action),
                                  ReplayJob("object_red_plate", 5, OWN, still),
                                  ReplayJob("object_red_plate", 5, OTHER, variation)])
    assert summary["videos"] == 3 and summary["achieved"] == 2 and summary["share"] == round(2 / 3, 4)
    assert summary["per_instruction"] == {OTHER: {"videos": 1, "achieved": 1}, OWN: {"videos": 2, "achieved": 1}}
