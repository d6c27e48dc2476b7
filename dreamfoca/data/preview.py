"""Contact sheets people look at: first and last frames of one episode per task, both cameras."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np

from dreamfoca.atomic import atomic_path
from dreamfoca.data.lerobot_io import quiet_ffmpeg
from dreamfoca.data.recording import Episode
from dreamfoca.sim.env import CAMERAS


def first_last_montage(episodes: list[Episode], path: Path, title: str = "", scale: int = 3) -> None:
    """One row per episode: agentview and wrist at the first and last frame, captioned with the task."""
    from PIL import Image, ImageDraw

    h, w = episodes[0].images[CAMERAS[0]].shape[1:3]
    pw, ph, cap = w * scale, h * scale, 14
    sheet = Image.new("RGB", (4 * pw + 5 * 4, len(episodes) * (ph + cap + 4) + 20), "white")
    draw = ImageDraw.Draw(sheet)
    draw.text((4, 4), title + "   [agentview first | wrist first | agentview last | wrist last]", fill="black")
    for r, ep in enumerate(episodes):
        y = 20 + r * (ph + cap + 4)
        draw.text((4, y), f"{ep.task_name} (seed {ep.seed}): {ep.instruction}", fill="black")
        panels = [ep.images[c][t] for t in (0, len(ep) - 1) for c in CAMERAS]
        for col, img in enumerate(panels):
            tile = Image.fromarray(img).resize((pw, ph), Image.NEAREST)
            sheet.paste(tile, (4 + col * (pw + 4), y + cap))
    with atomic_path(path, keep_suffix=True) as tmp:
        sheet.save(tmp)


def filmstrip(rows: list[tuple[str, np.ndarray]], path: Path, title: str = "", frames: int = 8,
              scale: int = 2) -> None:
    """One captioned row per (caption, (T, H, W, 3) video): `frames` evenly spaced frames, first and last
    included."""
    from PIL import Image, ImageDraw

    h, w = rows[0][1].shape[1:3]
    pw, ph, cap = w * scale, h * scale, 14
    sheet = Image.new("RGB", (frames * (pw + 4) + 4, len(rows) * (ph + cap + 4) + 20), "white")
    draw = ImageDraw.Draw(sheet)
    draw.text((4, 4), title, fill="black")
    for r, (caption, video) in enumerate(rows):
        y = 20 + r * (ph + cap + 4)
        draw.text((4, y), caption, fill="black")
        for col, t in enumerate(np.linspace(0, len(video) - 1, frames).round().astype(int)):
            sheet.paste(Image.fromarray(video[t]).resize((pw, ph), Image.NEAREST), (4 + col * (pw + 4), y + cap))
    with atomic_path(path, keep_suffix=True) as tmp:
        sheet.save(tmp)


def frame_grid(frames: list[np.ndarray], cols: int) -> np.ndarray:
    """Tile equally sized HWC frames into one image (rows filled left to right)."""
    h, w, c = frames[0].shape
    rows = -(-len(frames) // cols)
    grid = np.zeros((rows * h, cols * w, c), dtype=frames[0].dtype)
    for i, f in enumerate(frames):
        grid[(i // cols) * h:(i // cols + 1) * h, (i % cols) * w:(i % cols + 1) * w] = f
    return grid


def write_preview_mp4(frames: dict[str, np.ndarray], path, fps: int, scale: int = 3) -> None:
    """Side-by-side agentview | wrist video, upscaled for viewing (H.264)."""
    both = np.concatenate([frames[c] for c in CAMERAS], axis=2).repeat(scale, 1).repeat(scale, 2)
    with quiet_ffmpeg(), atomic_path(path, keep_suffix=True) as tmp, av.open(str(tmp), "w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = both.shape[2], both.shape[1], "yuv420p"
        for f in both:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
