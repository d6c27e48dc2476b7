"""Stage `annotate`: grounded descriptions, the strict parser, prompts, and a real local VLM server."""

from __future__ import annotations

import base64
import io
import json
import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dreamfoca.annotate.caption import (
    PromptVariationError,
    conditioning_prompt,
    synthesis_prompt,
    training_prompt,
    validate_variation,
)
from dreamfoca.annotate.grounded import gripper_events, motion_stats
from dreamfoca.annotate.motion import MOTION_SCALE, described_motion
from dreamfoca.annotate.sections import SECTION_TITLES, AnnotationFormatError, parse_sections, render_sections
from dreamfoca.artifacts import Demos
from dreamfoca.pipeline.cli import main
from dreamfoca.sim.env import CONTROL_HZ
from dreamfoca.worldmodel.data import state_action_columns

REPO = Path(__file__).resolve().parents[1]
SYSTEM_PROMPT = (REPO / "prompts" / "structured_annotation.md").read_text()


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _annotate(outputs: Path, *extra: str) -> int:
    return main(["stage=annotate", "profile=smoke", f"outputs={outputs}", *extra])


@pytest.fixture(scope="module")
def grounded(smoke_demos) -> Path:
    outputs = smoke_demos.parents[1]
    assert _annotate(outputs) == 0
    (stage_dir,) = (outputs / "annotate").iterdir()
    return stage_dir


def test_grounded_annotations_cover_every_demo_and_parse(grounded, smoke_demos):
    rows = _rows(grounded / "annotations.jsonl")
    demo_rows = _rows(smoke_demos / "episodes.jsonl")
    assert [r["episode_index"] for r in rows] == [d["episode_index"] for d in demo_rows]
    for r, d in zip(rows, demo_rows, strict=True):
        assert parse_sections(r["description"]) == r["sections"]
        assert list(r["sections"]) == list(SECTION_TITLES)
        assert r["task"] == d["instruction"] and r["backend"] == "grounded"
        assert r["conditioning_prompt"].startswith(d["instruction"] + ". Setting: ")
    # two episodes of one task read differently where their motions differ; the setting names every object of
    # the scene where its slot puts it (target scenes jitter objects by centimetres, below the wording's grain)
    same = [r for r in rows if r["task_name"] == "object_red_plate"]
    assert len(same) >= 2
    for title in ("Action Sequence", "Focus on Details"):
        assert same[0]["sections"][title] != same[1]["sections"][title], title
    for r in same:
        setting = r["sections"]["Setting"]
        assert all(f"{c} cube" in setting for c in ("red", "green", "blue")) and "plate" in setting


def test_grounded_facts_match_the_episode(grounded):
    rows = {r["task_name"]: r for r in _rows(grounded / "annotations.jsonl")}
    stack = rows["long_stack_blue_red_then_plate"]["sections"]
    assert "blue cube" in stack["Task"] and "red cube" in stack["Task"] and "white plate" in stack["Task"]
    assert stack["Action Sequence"].count("closes the fingers") == 2  # two grasps for two sub-goals
    push = rows["goal_push_blue_front"]["sections"]
    assert "push" in push["Action Sequence"] and "closes the fingers" not in push["Action Sequence"]


def test_the_described_motion_is_the_recorded_one(grounded, smoke_demos):
    """The motion numbers parsed from each demo's description are the recording's own (peak speed and travelling
    height to the cm, the first gripper event and the duration to 0.1 s), and a description that does not state
    them is a clear error."""
    states, actions = state_action_columns(Demos(smoke_demos).dataset)
    rows = _rows(grounded / "annotations.jsonl")
    for r in rows:
        state, action = states[r["episode_index"]], actions[r["episode_index"]]
        stats, events = motion_stats(state), gripper_events(state, action)
        duration = round(stats["duration_s"], 1)
        recorded = [round(stats["peak_speed_cms"]), round(stats["max_height_cm"]),
                    round(events[0].step / CONTROL_HZ, 1) if events else duration, duration]
        np.testing.assert_allclose(described_motion(r["sections"]) * MOTION_SCALE, recorded, atol=1e-4)
    assert len({tuple(described_motion(r["sections"])) for r in rows}) > 1  # the style varies per episode
    sections = dict(rows[0]["sections"])
    sections["Action Sequence"] = sections["Action Sequence"].replace("peak speed", "top speed")
    with pytest.raises(ValueError, match="'Action Sequence' section does not state its peak speed"):
        described_motion(sections)


def test_finetune_and_synthesis_prompts_are_byte_identical(grounded):
    for r in _rows(grounded / "annotations.jsonl"):
        assert training_prompt(r).encode() == synthesis_prompt(r).encode() == r["conditioning_prompt"].encode()
        assert synthesis_prompt(r, r["task"]) == training_prompt(r)
    variations = json.loads((grounded / "prompt_variations.json").read_text())
    v = next(v for v in variations if v["source"] == "object_red_plate")
    assert v["episodes"] and all(e["conditioning_prompt"].startswith(v["instruction"]) for e in v["episodes"])


def test_parser_is_strict_and_names_the_problem():
    good = render_sections({t: f"Sentence about {t.lower()}." for t in SECTION_TITLES})
    assert parse_sections("Sure! Here it is.\n" + good)["Purpose"] == "Sentence about purpose."
    bold = good.replace("1. Setting:", "**1. Setting:**").replace("4. Action Sequence:", "### 4. Action Sequence")
    assert parse_sections(bold)["Setting"] == "Sentence about setting."
    with pytest.raises(AnnotationFormatError, match=r"missing sections: 5\. Environment Interaction"):
        parse_sections("\n".join(line for line in good.splitlines() if "Environment" not in line))
    with pytest.raises(AnnotationFormatError, match="empty sections: Purpose"):
        parse_sections(good.replace("Sentence about purpose.", ""))
    lines = good.splitlines()
    with pytest.raises(AnnotationFormatError, match="numbered"):
        parse_sections("\n".join([lines[1].replace("2.", "1."), lines[0].replace("1.", "2."), *lines[2:]]))


def test_prompt_variations_are_checked_against_the_scene():
    assert validate_variation("goal_red_basket", "put the blue cube in the basket").scene == "goal"
    with pytest.raises(PromptVariationError, match="purple cube.*the scene has: blue cube, brown basket, red cube"):
        validate_variation("goal_red_basket", "put the purple cube in the basket")
    with pytest.raises(PromptVariationError, match="basket"):
        validate_variation("object_red_plate", "put the red cube in the basket")
    assert conditioning_prompt("  do   it. ", {"Setting": "A table.  More."}) == "do it. Setting: A table."


# ---------------------------------------------------------------------------- a real chat-completions server
class FakeVLM:
    """A stdlib HTTP server speaking /v1/chat/completions. `malformed_first` bad replies per episode first."""

    def __init__(self, malformed_first: int = 0, always_bad_for: str = ""):
        self.malformed_first = malformed_first
        self.always_bad_for = always_bad_for
        self.requests: list[dict] = []
        self.seen: dict[str, int] = {}
        vlm = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                vlm.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
                text = body["messages"][1]["content"][0]["text"]
                key = json.dumps(body["messages"][1]["content"])  # one episode = one set of frames
                n = vlm.seen.get(key, 0)
                vlm.seen[key] = n + 1
                bad = n < vlm.malformed_first or (vlm.always_bad_for and vlm.always_bad_for in text)
                sections = {t: f"The {t.lower()} as seen in the frames." for t in SECTION_TITLES}
                content = "1. Setting: only one section" if bad else render_sections(sections)
                data = json.dumps({"choices": [{"message": {"role": "assistant", "content": content}}]}).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


def _openai_args(url: str, tmp_outputs: Path, max_retries: int = 2) -> list[str]:
    return ["annotate.annotator=openai", f"annotate.openai.base_url={url}", "annotate.openai.model=test-vlm",
            "annotate.openai.frames=4", "annotate.openai.backoff_s=0.01", f"annotate.openai.max_retries={max_retries}",
            "annotate.openai.concurrency=3", "annotate.openai.api_key_env=DREAMFOCA_TEST_KEY"]


def _link_demos(smoke_demos: Path, outputs: Path) -> None:
    """Reuse the session's demos stage dir under a fresh outputs root (same hash, so it is `done`)."""
    (outputs / "demos").mkdir(parents=True)
    (outputs / "demos" / smoke_demos.name).symlink_to(smoke_demos)


def test_openai_backend_sends_prompt_and_images_retries_and_caches(smoke_demos, tmp_path, monkeypatch):
    monkeypatch.setenv("DREAMFOCA_TEST_KEY", "sk-test")
    outputs = tmp_path / "outputs"
    _link_demos(smoke_demos, outputs)
    n_episodes = len(_rows(smoke_demos / "episodes.jsonl"))
    with FakeVLM(malformed_first=1) as vlm:
        assert _annotate(outputs, *_openai_args(vlm.url, outputs)) == 0
        assert len(vlm.requests) == 2 * n_episodes  # every malformed first reply was retried once
        req = vlm.requests[0]
        assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer sk-test"
        assert req["body"]["model"] == "test-vlm"
        system, user = req["body"]["messages"]
        assert system == {"role": "system", "content": SYSTEM_PROMPT}
        images = [p for p in user["content"] if p["type"] == "image_url"]
        assert len(images) == 4 * 2  # k frames from each of the two cameras
        url = images[0]["image_url"]["url"]
        assert url.startswith("data:image/jpeg;base64,")
        img = np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))))
        assert img.shape == (64, 64, 3) and img.std() > 5
    (stage_dir,) = (outputs / "annotate").iterdir()
    rows = _rows(stage_dir / "annotations.jsonl")
    assert len(rows) == n_episodes and all(r["backend"] == "openai" and r["model"] == "test-vlm" for r in rows)
    assert rows[0]["sections"]["Purpose"] == "The purpose as seen in the frames."

    # a forced rerun is served from the cache: no request reaches the server
    with FakeVLM() as vlm:
        assert _annotate(outputs, *_openai_args(vlm.url, outputs), "force=true") == 0
        assert vlm.requests == []


def test_openai_persistent_failure_is_a_clear_error_and_leaves_nothing_partial(smoke_demos, tmp_path, capsys):
    outputs = tmp_path / "outputs"
    _link_demos(smoke_demos, outputs)
    with FakeVLM(always_bad_for="stack the red cube on the blue cube") as vlm:
        assert _annotate(outputs, *_openai_args(vlm.url, outputs)) == 2
    err = capsys.readouterr().err
    assert re.search(r"episode \d+: no valid description .*missing sections: 2\. Robotic Arm", err), err
    (stage_dir,) = (outputs / "annotate").iterdir()
    assert not (stage_dir / "annotations.jsonl").exists() and not (stage_dir / "done.json").exists()
    # the fixed server completes the run, asked only for the episodes that failed
    with FakeVLM() as vlm:
        assert _annotate(outputs, *_openai_args(vlm.url, outputs)) == 0
        asked = {r["body"]["messages"][1]["content"][0]["text"] for r in vlm.requests}
        assert asked and all("stack the red cube on the blue cube" in t for t in asked)
    assert (stage_dir / "done.json").exists()


def test_openai_server_down_is_a_clear_error(smoke_demos, tmp_path, capsys):
    outputs = tmp_path / "outputs"
    _link_demos(smoke_demos, outputs)
    args = _openai_args("http://127.0.0.1:9/v1", outputs, max_retries=1)
    assert _annotate(outputs, *args) == 2
    assert re.search("no valid description from http://127.0.0.1:9/v1.*URLError", capsys.readouterr().err)


def test_unknown_object_in_prompt_variations_is_a_clear_error(smoke_demos, tmp_path, capsys):
    outputs = tmp_path / "outputs"
    _link_demos(smoke_demos, outputs)
    bad = "annotate.prompt_variations=[{source: object_red_plate, instruction: put the purple cube on the plate}]"
    assert _annotate(outputs, bad) == 2
    err = capsys.readouterr().err
    assert "purple cube" in err and "the scene has: blue cube, green cube, red cube, white plate" in err
