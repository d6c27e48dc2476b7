"""The conditioning prompt: the one template that fine-tuning and synthesis both render (prompts/caption.md).

Keeping a single function is the point: the reference DreamGen scripts add a prefix at training time and
drop it at inference, so the model is conditioned differently when it matters. Here the prompt for one
episode is byte-identical wherever it is rendered.
"""

from __future__ import annotations

import re

from dreamfoca.errors import UserFacingError
from dreamfoca.sim.instructions import InstructionError, parse_instruction
from dreamfoca.sim.scene import COLOURS
from dreamfoca.sim.tasks import SCENES, TARGET_TASKS, Task

_SENTENCE_END = re.compile(r"(?<=[.!?])\s")
OBJECT_KINDS = ("cube", "plate", "basket")
# words that may stand right before an object noun without being its colour
NEUTRAL_MODIFIERS = {"the", "a", "an", "other", "same", "second", "first", "small", "big", "left", "right", "front",
                     "back", "top", "empty", "one", "that", "this", "each", "of", "on", "in", "into"}


def first_sentence(text: str) -> str:
    text = " ".join(text.split())
    return _SENTENCE_END.split(text, maxsplit=1)[0].strip()


def conditioning_prompt(instruction: str, sections: dict[str, str]) -> str:
    """`{instruction}. Setting: {first sentence of section 1}` with whitespace collapsed."""
    instruction = " ".join(instruction.split()).rstrip(".")
    setting = first_sentence(sections["Setting"])
    return f"{instruction}. Setting: {setting}"


def mentioned_objects(instruction: str) -> list[tuple[str, str]]:
    """(colour or '', kind) pairs named in an instruction, e.g. 'the red cube' -> ('red', 'cube')."""
    words = re.findall(r"[a-z]+", instruction.lower())
    out = []
    for i, w in enumerate(words):
        if w in OBJECT_KINDS or w in ("cubes",):
            before = words[i - 1] if i > 0 else ""
            colour = "" if before in NEUTRAL_MODIFIERS else before  # an unknown colour stays, and fails later
            out.append((colour, w.rstrip("s") if w == "cubes" else w))
        elif w in COLOURS and (i + 1 >= len(words) or words[i + 1] not in OBJECT_KINDS):
            out.append((w, "?"))
    return out


class PromptVariationError(UserFacingError, ValueError):
    pass


def validate_variation(source_task: str, instruction: str) -> Task:
    """A variation's source must be a target task and every object it names must be in that scene."""
    if source_task not in TARGET_TASKS:
        raise PromptVariationError(f"prompt variation source {source_task!r} is not a target task; "
                                   f"valid: {', '.join(TARGET_TASKS)}")
    task = TARGET_TASKS[source_task]
    scene = SCENES[task.scene]
    present = {(o.colour, o.kind) for o in scene}
    described = ", ".join(sorted({f"{o.colour} {o.kind}" for o in scene}))
    named = mentioned_objects(instruction)
    if not named:
        raise PromptVariationError(f"prompt variation {instruction!r} names no object; the {task.scene} scene has: "
                                   f"{described}")
    for colour, kind in named:
        ok = any((colour in ("", c)) and kind in (k, "?") for c, k in present)
        if not ok:
            thing = f"{colour} {kind}".strip().replace(" ?", " object")
            raise PromptVariationError(f"prompt variation {instruction!r} names a {thing}, which is not in the "
                                       f"{task.scene} scene of {source_task}; the scene has: {described}")
    try:
        parse_instruction(instruction, scene)  # the critic must be able to read its goal
    except InstructionError as e:
        raise PromptVariationError(f"prompt variation: {e}") from e
    return task


def training_prompt(annotation: dict) -> str:
    """The prompt `finetune_video` conditions on for an annotated episode (a row of annotations.jsonl)."""
    return conditioning_prompt(annotation["task"], annotation["sections"])


def synthesis_prompt(annotation: dict, instruction: str | None = None) -> str:
    """The prompt `synthesize` uses on that episode's first frame; a variation only swaps the instruction."""
    return conditioning_prompt(instruction or annotation["task"], annotation["sections"])
