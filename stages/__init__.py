"""One module per pipeline stage; importing this package registers every implemented stage."""

from stages import annotate, demos, play  # noqa: F401
