"""Parse an instruction into sub-goals over a scene's objects (for new prompts that are not suite tasks).

The critic must judge videos generated from edited instructions ("put the blue cube in the basket"), so
goals are read from the text with the suite's own grammar: put ... on the plate / in the basket, stack ...
on ..., push ... to the <region>, joined by "and" (a second clause may reuse the first verb).
"""

from __future__ import annotations

import re

from dreamfoca.errors import UserFacingError
from dreamfoca.sim.scene import SceneObject
from dreamfoca.sim.tasks import REGIONS, SubGoal

_CUBE = r"(?:the )?(?P<{n}>\w+) cube(?: on the (?P<{n}side>left|right))?"
_PATTERNS = [
    ("stack", re.compile(r"^stack " + _CUBE.format(n="a") + r" on " + _CUBE.format(n="b") + r"$")),
    ("on", re.compile(r"^(?:put )?" + _CUBE.format(n="a") + r" on the plate$")),
    ("in", re.compile(r"^(?:put )?" + _CUBE.format(n="a") + r" in(?:to)? the basket$")),
    ("push", re.compile(r"^push " + _CUBE.format(n="a") + r" to the (?P<region>\w+)(?: of the table)?$")),
]


class InstructionError(UserFacingError, ValueError):
    pass


def _cube(scene: tuple[SceneObject, ...], colour: str, side: str | None, instruction: str) -> str:
    cubes = [o.name for o in scene if o.kind == "cube" and o.colour == colour]
    if not cubes:
        have = sorted({o.colour for o in scene if o.kind == "cube"})
        raise InstructionError(f"{instruction!r}: no {colour} cube in this scene (cubes: {', '.join(have)})")
    if len(cubes) > 1:
        if side is None:
            raise InstructionError(f"{instruction!r}: there are {len(cubes)} {colour} cubes; say which "
                                   f"('the {colour} cube on the left')")
        return f"@{side}_{colour}"
    return cubes[0]


def parse_instruction(instruction: str, scene: tuple[SceneObject, ...]) -> list[SubGoal]:
    text = " ".join(re.findall(r"[a-z]+", instruction.lower()))
    clauses = [c.strip() for c in re.split(r"\band\b", text) if c.strip()]
    goals: list[SubGoal] = []
    verb = ""
    for clause in clauses:
        if verb and not clause.startswith(("put", "stack", "push")):
            clause = f"{verb} {clause}"
        kind, m = next(((k, p.match(clause)) for k, p in _PATTERNS if p.match(clause)), ("", None))
        if m is None:
            raise InstructionError(f"cannot read a goal from {clause!r} in {instruction!r}; the suite's forms are "
                                   f"'put the X cube on the plate / in the basket', 'stack the X cube on the Y cube', "
                                   f"'push the X cube to the front'")
        verb = clause.split()[0]
        obj = _cube(scene, m["a"], m["aside"], instruction)
        if kind == "stack":
            goals.append(SubGoal("stack", obj, _cube(scene, m["b"], m["bside"], instruction)))
        elif kind == "push":
            if m["region"] not in REGIONS:
                raise InstructionError(f"{instruction!r}: unknown region {m['region']!r}; valid: {', '.join(REGIONS)}")
            goals.append(SubGoal("push", obj, m["region"]))
        else:
            receptacle = "plate" if kind == "on" else "basket"
            if not any(o.name == receptacle for o in scene):
                raise InstructionError(f"{instruction!r}: this scene has no {receptacle}")
            goals.append(SubGoal(kind, obj, receptacle))
    return goals
