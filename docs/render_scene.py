"""Render the README's scene picture: every target-task scene from both cameras at 192x192.

    python docs/render_scene.py docs/scene.png
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from dreamfoca.sim.env import TabletopEnv  # noqa: E402

TASKS = ["object_red_plate", "spatial_left_basket", "goal_stack_red_blue", "long_red_plate_green_basket"]


def main(path: str) -> None:
    rows = []
    for task in TASKS:
        env = TabletopEnv(task, image_size=192)
        obs, _ = env.reset(seed=4)
        rows.append(np.concatenate([obs["pixels"]["agentview"], obs["pixels"]["wrist"]], axis=0))
        env.close()
    Image.fromarray(np.concatenate(rows, axis=1)).save(path)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/scene.png")
