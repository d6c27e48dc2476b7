"""Stage `annotate`: a structured seven-section description and conditioning prompt for every demo."""

from __future__ import annotations

import json

from dreamfoca.annotate.annotate_dataset import annotate_dataset, system_prompt, variation_prompts
from dreamfoca.annotate.grounded import GroundedAnnotator
from dreamfoca.annotate.openai_backend import OpenAIAnnotator, OpenAIConfig
from dreamfoca.artifacts import Demos
from dreamfoca.atomic import write_json_atomic, write_jsonl_atomic
from dreamfoca.pipeline.dag import Rule, StageContext, register

# what a VLM's replies depend on (the model, the frames it sees); the server, key and retries do not
REPLY_KEYS = ("annotate.openai.model", "annotate.openai.frames")


def make_annotator(ctx: StageContext):
    c = ctx.cfg.annotate
    if c.annotator == "grounded":
        return GroundedAnnotator(), 1
    cfg = OpenAIConfig.from_cfg(ctx.cfg)
    # the reply cache lives beside the stage dirs, so changing e.g. the timeout does not lose it
    return OpenAIAnnotator(cfg, system_prompt(), ctx.outputs / "_cache" / "annotate_openai"), cfg.concurrency


def run(ctx: StageContext) -> None:
    demos = Demos(ctx.inputs["demos"])
    annotator, concurrency = make_annotator(ctx)
    variations = [dict(v) for v in ctx.cfg.annotate.prompt_variations]
    variation_prompts(variations, [])  # validate before spending time on the episodes
    rows = annotate_dataset(demos.dataset, demos.rows, annotator, concurrency=concurrency, log=ctx.logger.info)
    write_json_atomic(ctx.out_dir / "prompt_variations.json", variation_prompts(variations, rows))
    write_jsonl_atomic(ctx.out_dir / "annotations.jsonl", rows)
    ctx.logger.info("example: %s", json.dumps(rows[0]["conditioning_prompt"]))


register(Rule(
    name="annotate", run=run, needs=("demos",), version="2",
    doc="seven-section structured descriptions and conditioning prompts for every demo episode",
    keys=("annotate.annotator", *REPLY_KEYS, "annotate.prompt_variations"),
    runtime_keys=tuple(k for k in OpenAIConfig.keys() if k not in REPLY_KEYS),
    outputs=("annotations.jsonl", "prompt_variations.json"),
    files=("prompts/structured_annotation.md", "prompts/caption.md"),
))
