"""The motion an episode's description states, as numbers a model can read.

The structured description says how the hand moves, not only what it does: the Action Sequence gives the
duration, when the first gripper event happens and the peak speed, and Environment Interaction the height the
hand travels at. These are the expert's style (its speed and hover height vary per episode), which a first frame
and an instruction cannot tell. A hashed word bag cannot read numbers, so `described_motion` parses them out of a
description's text: an annotated demo's, a held-out episode's, a synthesis job's source demo's, or the grounded
sections play episodes are described by.
"""

from __future__ import annotations

import re

import numpy as np

MOTION_NAMES = ("peak_speed_cms", "travel_height_cm", "first_event_s", "duration_s")
MOTION_DIMS = len(MOTION_NAMES)
# the numbers that follow from where the described task's objects are, not from the expert's style: a rollout
# of another instruction from the same first frame (a prompt variation) keeps the style and not these
TASK_TIMING = ("first_event_s", "duration_s")
# each number over a typical value of it, so that the features are about 1
MOTION_SCALE = np.array([20.0, 20.0, 2.0, 5.0], dtype=np.float32)

_NUMBER = r"(\d+(?:\.\d+)?)"
_PATTERNS = {  # (section, pattern) per number; the first event defaults to the duration (no event)
    "peak_speed_cms": ("Action Sequence", re.compile(rf"peak speed {_NUMBER} cm/s")),
    "travel_height_cm": ("Environment Interaction", re.compile(rf"travelling at up to {_NUMBER} cm")),
    "first_event_s": ("Action Sequence", re.compile(rf"\bat {_NUMBER} s\b")),
    "duration_s": ("Action Sequence", re.compile(rf"\bOver {_NUMBER} s\b")),
}


def _features(values: dict[str, float]) -> np.ndarray:
    return np.array([values[n] for n in MOTION_NAMES], dtype=np.float32) / MOTION_SCALE


def described_motion(sections: dict[str, str]) -> np.ndarray:
    """(MOTION_DIMS,) features of the motion a structured description states (see the module docstring)."""
    values: dict[str, float] = {}
    for name, (section, pattern) in _PATTERNS.items():
        found = pattern.search(sections.get(section, ""))
        if found:
            values[name] = float(found.group(1))
        elif name != "first_event_s":
            raise ValueError(f"the description's {section!r} section does not state its {name.replace('_', ' ')} "
                             f"(expected {pattern.pattern!r}); annotate with annotate.backend=grounded, or set "
                             f"worldmodel.track_motion=null")
    values.setdefault("first_event_s", values["duration_s"])
    return _features(values)


def style_only(features: np.ndarray) -> np.ndarray:
    """Described-motion features (..., MOTION_DIMS) with the task's timing (`TASK_TIMING`) unknown (NaN): what a
    description of one task says about a rollout of another instruction from the same first frame."""
    out = np.array(features, dtype=np.float32, copy=True)
    out[..., [MOTION_NAMES.index(n) for n in TASK_TIMING]] = np.nan
    return out
