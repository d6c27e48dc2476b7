"""Gym ids `dreamfoca/<task>` for `lerobot-eval`, registered on import.

LeRobot's `make_env` builds `gym.make(cfg.gym_id)` envs in a SyncVectorEnv and then reads
`task_description` and `_max_episode_steps` straight off `env.envs[0]`; gymnasium wrappers (OrderEnforcing,
TimeLimit) would hide them. So the ids are registered without wrappers and the env enforces its own step
limit (TabletopEnv truncates at `max_steps`).
"""

from __future__ import annotations

import gymnasium as gym

from dreamfoca.sim.env import TabletopEnv
from dreamfoca.sim.tasks import EXPLORE_TASK, PLAY_TASKS, TARGET_TASKS

NAMESPACE = "dreamfoca"
# the tasks with a success predicate: the target suite and the play skills (the explorer has no goal)
EVAL_TASKS: tuple[str, ...] = (*TARGET_TASKS, *(t for t in PLAY_TASKS if t != EXPLORE_TASK))


class LeRobotTabletopEnv(TabletopEnv):
    """TabletopEnv as LeRobot's rollout loop expects it: the step limit under TimeLimit's attribute name."""

    @property
    def _max_episode_steps(self) -> int:
        return self.max_steps


def gym_id(task: str) -> str:
    return f"{NAMESPACE}/{task}"


def register_gym_envs() -> None:
    """Register one unwrapped gym id per task (idempotent)."""
    for task in EVAL_TASKS:
        if gym_id(task) not in gym.registry:
            gym.register(id=gym_id(task), entry_point=LeRobotTabletopEnv, kwargs={"task": task},
                         order_enforce=False, disable_env_checker=True)


register_gym_envs()
