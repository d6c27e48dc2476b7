"""Fresh expert episodes for held-out metrics (video model, IDM), from a seed range no other stage uses."""

from __future__ import annotations

from dreamfoca.annotate.caption import conditioning_prompt
from dreamfoca.annotate.grounded import GroundedAnnotator
from dreamfoca.data.recording import Episode, record_episode
from dreamfoca.sim.env import TabletopEnv
from dreamfoca.sim.tasks import TARGET_TASKS


def heldout_episodes(task_names: list[str], n: int, seed_start: int, image_size: int,
                     max_steps: int) -> list[tuple[Episode, str, dict]]:
    """Per task, the expert's episodes from seeds seed_start..seed_start+n-1: (episode, conditioning prompt,
    its structured sections)."""
    annotator = GroundedAnnotator()
    out = []
    for name in task_names:
        env = TabletopEnv(name, image_size=image_size, max_steps=max_steps)
        for seed in range(seed_start, seed_start + n):
            ep = record_episode(env, seed)
            sections = annotator.annotate(TARGET_TASKS[name], seed, ep.state, ep.action)
            out.append((ep, conditioning_prompt(ep.instruction, sections), sections))
    return out
