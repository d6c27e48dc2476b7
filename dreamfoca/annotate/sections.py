"""The seven-section structured description: titles, rendering and a strict parser.

Any backend's text goes through `parse_sections`; a reply that misses, reorders or leaves empty a
section is rejected with an error that names exactly what is wrong, so a retry can be asked for.
"""

from __future__ import annotations

import re

SECTION_TITLES: tuple[str, ...] = (
    "Setting", "Robotic Arm", "Task", "Action Sequence", "Environment Interaction", "Focus on Details", "Purpose",
)
_HEADER = re.compile(
    r"^[\s>*#_-]*(?P<num>[1-7])\s*[.):]\s*[*_]*\s*(?P<title>" + "|".join(re.escape(t) for t in SECTION_TITLES)
    + r")\s*[*_]*\s*:?\s*[*_]*\s*(?P<rest>.*)$",
    re.IGNORECASE,
)


class AnnotationFormatError(ValueError):
    """A description that does not have the seven sections; `problems` lists what is missing or wrong."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("; ".join(problems))


def parse_sections(text: str) -> dict[str, str]:
    """Title -> section text, in order. Raises AnnotationFormatError naming every problem."""
    found: list[tuple[int, str, list[str]]] = []
    for line in text.splitlines():
        m = _HEADER.match(line)
        if m:
            num, title = int(m["num"]), m["title"]
            canonical = next(t for t in SECTION_TITLES if t.lower() == title.lower())
            found.append((num, canonical, [m["rest"]]))
        elif found:  # continuation of the current section; text before section 1 is ignored
            found[-1][2].append(line)
    problems: list[str] = []
    titles = [t for _, t, _ in found]
    missing = [f"{i + 1}. {t}" for i, t in enumerate(SECTION_TITLES) if t not in titles]
    if missing:
        problems.append(f"missing sections: {', '.join(missing)}")
    for num, title, _ in found:
        expected = SECTION_TITLES.index(title) + 1
        if num != expected:
            problems.append(f"section {title!r} is numbered {num}, expected {expected}")
    duplicates = sorted({t for t in titles if titles.count(t) > 1})
    if duplicates:
        problems.append(f"repeated sections: {', '.join(duplicates)}")
    if not missing and not duplicates and titles != list(SECTION_TITLES):
        problems.append(f"sections out of order: {', '.join(titles)}")
    bodies = {t: " ".join(" ".join(lines).split()).strip(" *_") for _, t, lines in found}
    empty = [t for t in SECTION_TITLES if t in bodies and not bodies[t]]
    if empty:
        problems.append(f"empty sections: {', '.join(empty)}")
    if problems:
        raise AnnotationFormatError(problems)
    return {t: bodies[t] for t in SECTION_TITLES}


def render_sections(sections: dict[str, str]) -> str:
    """The canonical text form: one numbered line per section (parses back to the same dict)."""
    return "\n".join(f"{i + 1}. {t}: {sections[t]}" for i, t in enumerate(SECTION_TITLES))
