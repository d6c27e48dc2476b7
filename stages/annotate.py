"""Stage `annotate`: a structured seven-section description and conditioning prompt for every demo."""

from __future__ import annotations

import json

from dreamfoca.annotate.annotate_dataset import annotate_dataset, read_jsonl, system_prompt, variation_prompts
from dreamfoca.annotate.grounded import GroundedAnnotator
from dreamfoca.annotate.openai_backend import OpenAIAnnotator, OpenAIConfig
from dreamfoca.atomic import write_jsonl_atomic
from dreamfoca.pipeline.dag import Rule, StageContext, register, write_json_atomic


def make_annotator(ctx: StageContext):
    c = ctx.cfg.annotate
    if c.annotator == "grounded":
        return GroundedAnnotator(), 1
    o = c.openai
    cfg = OpenAIConfig(base_url=o.base_url, model=o.model, api_key_env=o.api_key_env, frames=o.frames,
                       timeout_s=o.timeout_s, max_retries=o.max_retries, backoff_s=o.backoff_s,
                       concurrency=o.concurrency)
    # the reply cache lives beside the stage dirs, so changing e.g. the timeout does not lose it
    cache = ctx.out_dir.parents[1] / "_cache" / "annotate_openai"
    return OpenAIAnnotator(cfg, system_prompt(), cache), o.concurrency


def run(ctx: StageContext) -> None:
    demos = ctx.inputs["demos"]
    annotator, concurrency = make_annotator(ctx)
    variations = [dict(v) for v in ctx.cfg.annotate.prompt_variations]
    variation_prompts(variations, [])  # validate before spending time on the episodes
    rows = annotate_dataset(demos / "dataset", read_jsonl(demos / "episodes.jsonl"), annotator,
                            concurrency=concurrency, log=ctx.logger.info)
    write_json_atomic(ctx.out_dir / "prompt_variations.json", variation_prompts(variations, rows))
    write_jsonl_atomic(ctx.out_dir / "annotations.jsonl", rows)
    ctx.logger.info("example: %s", json.dumps(rows[0]["conditioning_prompt"]))


register(Rule(
    name="annotate", run=run, needs=("demos",), version="2",
    doc="seven-section structured descriptions and conditioning prompts for every demo episode",
    keys=("annotate.annotator", "annotate.openai.model", "annotate.openai.frames", "annotate.prompt_variations"),
    runtime_keys=("annotate.openai.base_url", "annotate.openai.timeout_s", "annotate.openai.max_retries",
                  "annotate.openai.backoff_s", "annotate.openai.concurrency", "annotate.openai.api_key_env"),
    outputs=("annotations.jsonl", "prompt_variations.json"),
    files=("prompts/structured_annotation.md", "prompts/caption.md"),
))
