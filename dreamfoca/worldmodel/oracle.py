"""Oracle videos: what a perfect world model would return for a synthesis job.

For a job (a regime demo's initial scene, an instruction, a sample seed) the simulator is reset to exactly that
demo's initial state (its task and seed), retargeted to the job's instruction (a prompt variation pursues
another goal on the same layout), and the scripted expert runs it with a fresh style (speed, hover height,
noise) drawn from the job's seed. Both cameras and the hand's state are recorded and kept every `stride` control
steps: the keyframes a world-model rollout would have produced, first frame included, with the hand path the expert
took through them (what a world model's track regressor plans), actions dropped.
"""

from __future__ import annotations

import numpy as np

from dreamfoca.sim.env import CAMERAS, TabletopEnv
from dreamfoca.sim.experts import ScriptedExpert
from dreamfoca.sim.instructions import parse_instruction
from dreamfoca.sim.tasks import SCENES, TARGET_TASKS, Task


def instruction_task(source: str, instruction: str) -> Task:
    """The task that `instruction` describes in `source`'s scene (the source task itself for its own words)."""
    task = TARGET_TASKS[source]
    if instruction == task.instruction:
        return task
    goals = tuple(parse_instruction(instruction, SCENES[task.scene]))
    named = tuple(dict.fromkeys([*(g.obj for g in goals), *(g.target for g in goals if g.kind != "push")]))
    return Task(name=f"{source}:variation", family=task.family, instruction=instruction, scene=task.scene,
                subgoals=goals, named_objects=named, layout=task.layout)


def oracle_video(source: str, demo_seed: int, instruction: str, style_seed: int, image_size: int,
                 max_steps: int, stride: int, max_keyframes: int
                 ) -> tuple[dict[str, np.ndarray], np.ndarray, bool]:
    """(camera -> (1 + K, H, W, 3) uint8 keyframes, (1 + K, 4) the hand's recorded state (x, y, z, finger gap)
    at each keyframe, whether the expert achieved the instruction)."""
    env = TabletopEnv(source, image_size=image_size, max_steps=max_steps)
    try:
        obs, _ = env.reset(seed=demo_seed)
        env.retarget(instruction_task(source, instruction))
        agent = ScriptedExpert(env, style_seed)
        frames: dict[str, list[np.ndarray]] = {c: [obs["pixels"][c]] for c in CAMERAS}
        states = [obs["agent_pos"]]
        for _ in range(max_steps):
            action = agent.act()
            if agent.done:
                break
            obs, *_ = env.step(action)
            for c in CAMERAS:
                frames[c].append(obs["pixels"][c])
            states.append(obs["agent_pos"])
        success = bool(env.is_success())
    finally:
        env.close()
    keep = np.arange(0, len(frames[CAMERAS[0]]), stride)[: 1 + max_keyframes]
    return {c: np.stack(v)[keep] for c, v in frames.items()}, np.stack(states)[keep], success
