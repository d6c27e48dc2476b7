"""The VLM annotator: any OpenAI-compatible chat-completions server (vLLM, SGLang, Ollama, a hosted API).

k frames sampled evenly across the episode (both cameras) go as base64 JPEG `image_url` parts with the
system prompt. Every reply is parsed strictly; a malformed reply or a transport error is retried with
exponential backoff, and after the last retry the episode fails with an error naming what was wrong.
Replies are cached by (episode content hash, prompt hash, model, k), so a rerun asks only for what is
missing. Only the standard library is used for HTTP.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from dreamfoca.annotate.sections import AnnotationFormatError, parse_sections
from dreamfoca.atomic import write_text_atomic
from dreamfoca.configuration import FromConfig
from dreamfoca.errors import UserFacingError


class AnnotationError(UserFacingError, RuntimeError):
    """An episode that could not be annotated; the message says which and why."""


def jpeg_b64(image: np.ndarray, quality: int = 90) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def sample_indices(length: int, k: int) -> list[int]:
    """k frame indices spread evenly from the first to the last frame."""
    if length <= 0:
        raise ValueError("cannot sample frames from an empty episode")
    return sorted({int(round(i)) for i in np.linspace(0, length - 1, num=min(k, length))})


@dataclass(frozen=True)
class OpenAIConfig(FromConfig):
    """The `annotate.openai:` section: base_url and model of any OpenAI-compatible server, api_key_env (the name of
    the environment variable holding the key, never the key itself), frames sampled per camera, timeout_s,
    max_retries with exponential backoff from backoff_s, and concurrency (requests in flight). temperature and
    max_tokens are the request's fixed sampling settings."""

    SECTION: ClassVar[str] = "annotate.openai"

    base_url: str
    model: str
    api_key_env: str
    frames: int
    timeout_s: float
    max_retries: int
    backoff_s: float
    concurrency: int
    temperature: float = 0.2
    max_tokens: int = 1200


class OpenAIAnnotator:
    name = "openai"

    def __init__(self, cfg: OpenAIConfig, system_prompt: str, cache_dir: Path):
        if not cfg.base_url:
            raise AnnotationError("annotator=openai needs annotate.openai.base_url, e.g. "
                                  "annotate.openai.base_url=http://localhost:8000/v1")
        if not cfg.model:
            raise AnnotationError("annotator=openai needs annotate.openai.model (the served model's name)")
        self.cfg = cfg
        self.model = cfg.model
        self.system_prompt = system_prompt
        self.prompt_hash = hashlib.sha256(system_prompt.encode()).hexdigest()[:16]
        self.cache_dir = cache_dir
        cache_dir.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ cache
    def cache_key(self, content_hash: str) -> str:
        blob = json.dumps([content_hash, self.prompt_hash, self.cfg.model, self.cfg.frames])
        return hashlib.sha256(blob.encode()).hexdigest()[:24]

    def _cache_path(self, content_hash: str) -> Path:
        return self.cache_dir / f"{self.cache_key(content_hash)}.json"

    def cached(self, content_hash: str) -> dict[str, str] | None:
        path = self._cache_path(content_hash)
        if not path.exists():
            return None
        return parse_sections(json.loads(path.read_text())["reply"])

    # ------------------------------------------------------------------ request
    def _request_body(self, instruction: str, frames: dict[str, list[np.ndarray]]) -> dict:
        cams = list(frames)
        n = len(frames[cams[0]])
        content: list[dict] = [{"type": "text", "text": (
            f"Instruction given to the robot: \"{instruction}\". Below are {n} frames in time order from each "
            f"camera ({', '.join(cams)}), interleaved: frame 1 of every camera, then frame 2, and so on. "
            f"Write the seven-section description.")}]
        for i in range(n):
            for cam in cams:
                content.append({"type": "image_url",
                                "image_url": {"url": f"data:image/jpeg;base64,{jpeg_b64(frames[cam][i])}"}})
        return {"model": self.cfg.model, "temperature": self.cfg.temperature, "max_tokens": self.cfg.max_tokens,
                "messages": [{"role": "system", "content": self.system_prompt},
                             {"role": "user", "content": content}]}

    def _post(self, body: dict) -> str:
        url = self.cfg.base_url.rstrip("/") + "/chat/completions"
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.cfg.api_key_env, "")
        if key:
            headers["Authorization"] = f"Bearer {key}"
        req = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers, method="POST")
        with urllib.request.urlopen(req, timeout=self.cfg.timeout_s) as resp:
            payload = json.loads(resp.read().decode())
        try:
            return payload["choices"][0]["message"]["content"] or ""
        except (KeyError, IndexError, TypeError) as e:
            raise AnnotationFormatError([f"reply is not a chat completion (no choices[0].message.content): "
                                         f"{str(payload)[:200]}"]) from e

    def annotate(self, episode_label: str, instruction: str, content_hash: str,
                 frames: dict[str, list[np.ndarray]]) -> dict[str, str]:
        """Seven sections for one episode, from the cache or the server (with retries)."""
        hit = self.cached(content_hash)
        if hit is not None:
            return hit
        body = self._request_body(instruction, frames)
        problems: list[str] = []
        for attempt in range(self.cfg.max_retries + 1):
            if attempt:
                time.sleep(self.cfg.backoff_s * 2 ** (attempt - 1))
            try:
                reply = self._post(body)
                sections = parse_sections(reply)
            except AnnotationFormatError as e:
                problems.append(f"attempt {attempt + 1}: malformed reply ({e})")
                continue
            except (urllib.error.URLError, TimeoutError, ConnectionError, json.JSONDecodeError, OSError) as e:
                problems.append(f"attempt {attempt + 1}: {type(e).__name__}: {e}")
                continue
            path = self._cache_path(content_hash)
            write_text_atomic(path, json.dumps({"reply": reply, "model": self.cfg.model,
                                                "prompt_hash": self.prompt_hash}))
            return sections
        raise AnnotationError(f"{episode_label}: no valid description from {self.cfg.base_url} (model "
                              f"{self.cfg.model}) after {self.cfg.max_retries + 1} attempts: " + " | ".join(problems))
