"""Test set-up: offline, headless EGL rendering, HF caches inside a temp dir, one shared smoke demos run."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["HF_HUB_OFFLINE"] = "1"
_HF = tempfile.mkdtemp(prefix="dreamfoca-hf-")
atexit.register(shutil.rmtree, _HF, ignore_errors=True)  # the session's own temp dir, nothing else
os.environ.setdefault("HF_HOME", _HF)
os.environ.setdefault("HF_LEROBOT_HOME", os.path.join(_HF, "lerobot"))

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

import stages  # noqa: E402, F401  (registers every stage's rule, as runner.py does)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def smoke_demos(tmp_path_factory) -> Path:
    """`python runner.py stage=demos profile=smoke`, run once for the session; returns the stage dir."""
    from dreamfoca.pipeline.cli import main

    outputs = tmp_path_factory.mktemp("outputs")
    assert main(["stage=demos", "profile=smoke", f"outputs={outputs}"]) == 0
    (stage_dir,) = (outputs / "demos").iterdir()
    return stage_dir


@pytest.fixture(scope="session")
def smoke_synth(smoke_demos) -> Path:
    """`python runner.py stage=synthesize profile=smoke` in the session's outputs (reuses its demos)."""
    from dreamfoca.pipeline.cli import main

    outputs = smoke_demos.parents[1]
    assert main(["stage=synthesize", "profile=smoke", f"outputs={outputs}"]) == 0
    return outputs
