#!/usr/bin/env python
"""dreamfoca pipeline entry point: `python runner.py stage=NAME [profile=smoke] [key=value ...]`.

`list=true` shows every stage with the keys it reads; `dry_run=true` prints the plan; `force=true` reruns.
"""

import sys

import stages  # noqa: F401  (registers every stage's rule)
from dreamfoca.pipeline.cli import main

if __name__ == "__main__":
    sys.exit(main())
