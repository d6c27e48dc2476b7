"""The video world model: first frame (both views) + text -> a chunk of K future keyframes, in V's latent space.

Flow matching with clean-sample prediction: the network sees x_tau = tau * r + (1 - tau) * eps, where r is the
chunk's residual from the first frame (z_{t+k*stride} - z_t), and predicts r itself. Conditioning enters by
FiLM: flow time, the text embedding (dropped for classifier-free guidance), which view, and the noise level
added to the conditioning frame (chunk chaining conditions on generated frames, so training corrupts it).
Both views are processed as one batch with shared weights; each view also sees the other view's first frame.
With `grounding_channels` > 0 each view also sees both views' instruction grounding maps (where the objects
the instruction names are, see `grounding.py`); they are dropped together with the text for guidance.
With `attention_heads` each block also runs self-attention over the cells of both views together, so a cell
where the gripper is can read where the grounded object is however far apart they are (convolutions alone
must relay that across the grid, layer by layer). With `track` the model carries a gripper-track regressor
(`track.py`) and both views read its K agentview track maps: the model then draws the gripper where the track
puts it instead of deciding that itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import torch
from torch import nn

from dreamfoca.configuration import FromConfig
from dreamfoca.worldmodel.reprojection import reproject
from dreamfoca.worldmodel.text import make_text_encoder
from dreamfoca.worldmodel.track import HAND_DIMS, HAND_SCALE, GripperTrack, track_maps


@dataclass(frozen=True, kw_only=True)
class VideoModelConfig(FromConfig):
    """latent_channels: C of V's patch grid (vision.channels). keyframes: K keyframes predicted per chunk. stride:
    dataset frames between keyframes. hidden, blocks: the denoiser's width and depth. attention_heads: heads of a
    self-attention layer over both views' cells in every block, None for none (all worldmodel.*). The rest are
    constants, or set when a base is adapted: lora_rank > 0 adds LoRA adapters on every conv (attention layers
    stay frozen), grounding_channels > 0 reads per-view instruction grounding maps as extra input channels, track
    adds the gripper-track regressor (track_hidden wide, track_blocks deep) and reads its K maps, hand (with track)
    extends the track by the hand's state per keyframe (`track.py`), which both views read through FiLM, hand_delta
(with hand) has them read those states as changes from the chunk's start state, followed by that state (the wrist
view moves by how far the hand moves, which the future states alone do not say), motion (with track) has the
regressor also read the motion the episode's description states (`annotate/motion.py`), motion_dropout > 0 (with
motion) is the probability that a training sample's task timing is unknown (`annotate.motion.style_only`), and has
the regressor also read which features are known (so a rollout can tell it the style alone), wrist_prior (with
hand_delta) has the wrist view also read the chunk's start frame reprojected to each keyframe's hand position
(`reprojection.py`: how the table looks from where the hand will be)."""

    YAML: ClassVar[dict[str, str]] = {"latent_channels": "vision.channels", "keyframes": "worldmodel.keyframes",
                                      "stride": "worldmodel.stride", "hidden": "worldmodel.hidden",
                                      "blocks": "worldmodel.blocks", "attention_heads": "worldmodel.attention_heads"}

    latent_channels: int
    grid: int = 8
    keyframes: int
    stride: int
    hidden: int
    blocks: int
    attention_heads: int | None
    text_dim: int = 64
    text_encoder: str = "hashed_bag"
    cond_dim: int = 128
    lora_rank: int = 0
    grounding_channels: int = 0
    track: bool = False
    hand: bool = False
    hand_delta: bool = False
    motion: bool = False
    motion_dropout: float = 0.0
    wrist_prior: bool = False
    track_hidden: int = 64
    track_blocks: int = 4

    def __post_init__(self) -> None:
        if self.attention_heads and self.hidden % self.attention_heads:
            raise ValueError(f"worldmodel.attention_heads={self.attention_heads} must divide "
                             f"worldmodel.hidden={self.hidden}")
        if self.hand and not self.track:
            raise ValueError("a hand track extends the gripper track: hand needs track")
        if self.hand_delta and not self.hand:
            raise ValueError("hand_delta is how the hand track's states are read: hand_delta needs hand")
        if self.motion and not self.track:
            raise ValueError("the described motion is read by the track regressor: motion needs track")
        if self.motion_dropout and not self.motion:
            raise ValueError("motion_dropout drops described-motion features: it needs motion")
        if self.wrist_prior and not self.hand_delta:
            raise ValueError("the wrist prior reprojects the chunk's start frame from its hand state to the track's: "
                             "wrist_prior needs hand_delta")

    @property
    def partial_motion(self) -> bool:
        """Whether the track regressor can be told part of the described motion (trained with motion_dropout): it
        then also reads which features are known, and other instructions than the described one get the style
        alone."""
        return self.motion_dropout > 0


@dataclass(frozen=True, kw_only=True)
class Sampling(FromConfig):
    """How `VideoModel.sample` draws a chunk (all worldmodel.*). steps (sample_steps): Euler steps from noise to
    the residual. guidance: the classifier-free guidance weight on the instruction (text and grounding maps
    against neither; 1 = off). track_guidance: the same weight on the gripper track, against a branch without it
    (one more model call per step); None: the track is an ordinary input. noise (sample_noise): eta in [0, 1],
    the share of fresh noise each step draws; 0 (null in the YAML): the Euler step itself."""

    YAML: ClassVar[dict[str, str]] = {"steps": "worldmodel.sample_steps", "guidance": "worldmodel.guidance",
                                      "track_guidance": "worldmodel.track_guidance", "noise": "worldmodel.sample_noise"}

    steps: int
    guidance: float
    track_guidance: float | None
    noise: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "noise", float(self.noise or 0.0))  # null in the YAML: the Euler step

    @classmethod
    def euler(cls, steps: int, guidance: float = 1.0) -> Sampling:
        """Deterministic Euler steps without track guidance (and without any guidance unless given)."""
        return cls(steps=steps, guidance=guidance, track_guidance=None, noise=0.0)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t[:, None].float() * 1000.0 * freqs[None]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class LoRAConv2d(nn.Module):
    """A frozen conv plus a trainable low-rank update (zero at init, so fine-tuning starts at the base)."""

    def __init__(self, base: nn.Conv2d, rank: int):
        super().__init__()
        self.base = base
        for p in self.base.parameters():
            p.requires_grad_(False)
        self.down = nn.Conv2d(base.in_channels, rank, base.kernel_size, padding=base.padding, bias=False)
        self.up = nn.Conv2d(rank, base.out_channels, 1, bias=False)
        nn.init.zeros_(self.up.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + self.up(self.down(x))


class CellAttention(nn.Module):
    """Pre-norm self-attention over the cells of all views of a sample, with a learned embedding per (view,
    cell); its output projection starts at zero, so the block starts as its convolutional part alone."""

    def __init__(self, channels: int, heads: int, views: int, grid: int):
        super().__init__()
        self.views = views
        self.norm = nn.LayerNorm(channels)
        self.pos = nn.Parameter(torch.randn(views * grid * grid, channels) * 0.02)
        self.attn = nn.MultiheadAttention(channels, heads, batch_first=True)
        nn.init.zeros_(self.attn.out_proj.weight)
        nn.init.zeros_(self.attn.out_proj.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B * views, C, h, w), each sample's views consecutive (as `VideoModel` batches them)."""
        bv, c, h, w = x.shape
        b, v = bv // self.views, self.views
        tokens = x.reshape(b, v, c, h * w).permute(0, 1, 3, 2).reshape(b, v * h * w, c)
        q = self.norm(tokens) + self.pos
        out, _ = self.attn(q, q, q, need_weights=False)
        out = out.reshape(b, v, h * w, c).permute(0, 1, 3, 2).reshape(bv, c, h, w)
        return x + out


class FiLMBlock(nn.Module):
    def __init__(self, channels: int, cond_dim: int, attention: CellAttention | None = None):
        super().__init__()
        self.norm1 = nn.GroupNorm(8, channels)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.norm2 = nn.GroupNorm(8, channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.film = nn.Linear(cond_dim, 2 * channels)
        self.attention = attention
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.conv1(torch.nn.functional.silu(self.norm1(x)))
        scale, shift = self.film(cond)[:, :, None, None].chunk(2, dim=1)
        h = torch.nn.functional.silu(self.norm2(h) * (1 + scale) + shift)
        x = x + self.conv2(h)
        return x if self.attention is None else self.attention(x)


class VideoModel(nn.Module):
    def __init__(self, cfg: VideoModelConfig):
        super().__init__()
        self.cfg = cfg
        c, k, hdim = cfg.latent_channels, cfg.keyframes, cfg.hidden
        self.text = make_text_encoder(cfg.text_encoder, cfg.text_dim)
        self.null_text = nn.Parameter(torch.zeros(cfg.text_dim))
        self.view_emb = nn.Embedding(2, cfg.cond_dim)
        self.cond = nn.Sequential(nn.Linear(2 * 64 + cfg.text_dim, cfg.cond_dim), nn.SiLU(),
                                  nn.Linear(cfg.cond_dim, cfg.cond_dim))
        self.stem = nn.Conv2d(2 * c + 2 * cfg.grounding_channels + (k if cfg.track else 0)
                              + (k * c if cfg.wrist_prior else 0) + k * c, hdim, 3, padding=1)
        self.track = GripperTrack(c, cfg.grounding_channels, k, cfg.track_hidden, cfg.track_blocks, cfg.text_dim,
                                  cfg.grid, cfg.hand, cfg.motion, cfg.partial_motion) if cfg.track else None
        # the hand states of the K keyframes (with hand_delta: their changes and the start state) -> a conditioning
        # offset; zero at first, so adding it changes nothing
        self.hand = nn.Linear((k + cfg.hand_delta) * HAND_DIMS, cfg.cond_dim) if cfg.hand else None
        if self.hand is not None:
            nn.init.zeros_(self.hand.weight)
            nn.init.zeros_(self.hand.bias)
        self.blocks = nn.ModuleList([
            FiLMBlock(hdim, cfg.cond_dim,
                      CellAttention(hdim, cfg.attention_heads, 2, cfg.grid) if cfg.attention_heads else None)
            for _ in range(cfg.blocks)])
        self.head = nn.Sequential(nn.GroupNorm(8, hdim), nn.SiLU(), nn.Conv2d(hdim, k * c, 3, padding=1))
        if cfg.lora_rank > 0:
            self.add_lora(cfg.lora_rank)
        # channels-last weights and activations: oneDNN's convolutions on the small grid run faster in that
        # layout (bench/synth_speed.py); loading a state dict keeps it
        self.to(memory_format=torch.channels_last)

    def add_lora(self, rank: int) -> None:
        """Freeze every weight and wrap each conv with a LoRA adapter; a track regressor stays wholly trainable
        (it is new when a base is adapted)."""
        track, self.track = self.track, None
        for p in self.parameters():
            p.requires_grad_(False)
        for module in list(self.modules()):
            for name, child in list(module.named_children()):
                if isinstance(child, nn.Conv2d) and not isinstance(module, LoRAConv2d):
                    setattr(module, name, LoRAConv2d(child, rank).to(memory_format=torch.channels_last))
        self.track = track

    def text_embedding(self, prompts: list[str] | None, batch: int) -> torch.Tensor:
        if prompts is None:
            return self.null_text[None].expand(batch, -1)
        return self.text.encode(prompts)

    def grounding_input(self, grounding: torch.Tensor | None, b: int, h: int, w: int,
                        device: torch.device) -> list[torch.Tensor]:
        """[own view's maps, other view's maps] (B, 2, G, h, w) each, zeros when none; [] without grounding."""
        g = self.cfg.grounding_channels
        if g == 0:
            return []
        if grounding is None:
            grounding = torch.zeros(b, 2, g, h, w, device=device)
        return [grounding, grounding.flip(1)]

    def predict_track(self, first: torch.Tensor, text: torch.Tensor, grounding: torch.Tensor | None,
                      gripper: torch.Tensor, elapsed: torch.Tensor, motion: torch.Tensor | None = None) -> torch.Tensor:
        """The next chunk's gripper track (B, K, 2) from the episode's first frame (B, 2, C, h, w), the text
        embedding (B, D), the grounding maps (B, 2, G, h, w) or None, the gripper's current centroid (B, 2, NaN
        where unseen), the frames since the first frame (B,) and, for a model with `motion`, the described motion
        (B, MOTION_DIMS)."""
        if self.track is None:
            raise ValueError("this video model has no gripper-track regressor (worldmodel.track)")
        b, _, _, h, w = first.shape
        maps = self.grounding_input(grounding, b, h, w, first.device)  # zeros for None, [] without grounding
        return self.track(first, maps[0] if maps else None, gripper, elapsed, text, motion)

    def forward(self, x_tau: torch.Tensor, tau: torch.Tensor, z0: torch.Tensor, text: torch.Tensor,
                cond_sigma: torch.Tensor, grounding: torch.Tensor | None = None,
                track: torch.Tensor | None = None, start: torch.Tensor | None = None) -> torch.Tensor:
        """x_tau (B, 2, K, C, h, w), tau (B,), z0 (B, 2, C, h, w), text (B, D), cond_sigma (B,),
        grounding (B, 2, G, h, w) or None (ignored by a model without grounding channels), track (B, K, 2)
        agentview gripper centroids or None (read only with cfg.track; NaN or None: no map; with cfg.hand (B, K, 6),
        the hand states after them), start (B, 6): the track point the chunk starts from, which cfg.hand_delta
        reads with the track -> residual."""
        b, views, k, c, h, w = x_tau.shape
        other = z0.flip(1)
        maps = self.grounding_input(grounding, b, h, w, x_tau.device)
        if self.cfg.track:
            points = track if track is not None else torch.full((b, k, 2), float("nan"), device=x_tau.device)
            maps.append(track_maps(points[..., :2], self.cfg.grid)[:, None].expand(-1, views, -1, -1, -1))
        if self.cfg.wrist_prior:
            maps.append(self.wrist_prior(z0, track, start))
        parts = [z0, other, *maps, x_tau.reshape(b, views, k * c, h, w)]
        inp = torch.cat(parts, dim=2).reshape(b * views, -1, h, w).contiguous(memory_format=torch.channels_last)
        base = torch.cat([timestep_embedding(tau, 64), timestep_embedding(cond_sigma, 64), text], dim=-1)
        cond = self.cond(base)
        if self.hand is not None and track is not None:
            cond = cond + self.hand(self.hand_input(track, start).reshape(b, -1))
        cond = cond.repeat_interleave(views, dim=0)
        cond = cond + self.view_emb(torch.arange(views, device=x_tau.device).repeat(b))
        hid = self.stem(inp)
        for block in self.blocks:
            hid = block(hid, cond)
        return self.head(hid).reshape(b, views, k, c, h, w)

    def wrist_prior(self, z0: torch.Tensor, track: torch.Tensor | None, start: torch.Tensor | None) -> torch.Tensor:
        """(B, 2, K·C, h, w) the wrist view's channels of z0 (B, 2, C, h, w) reprojected from the `start` point's hand
        position to each of the (B, K, 6) hand track's (`reprojection.reproject`); zeros for the agentview, and for
        both views without a track (the branch of track guidance without it)."""
        b, _, c, h, w = z0.shape
        k = self.cfg.keyframes
        out = torch.zeros(b, 2, k * c, h, w, device=z0.device, dtype=z0.dtype)
        if track is None or start is None:
            return out
        moved = reproject(z0[:, 1], start[:, 2:5] / HAND_SCALE, track[..., 2:5] / HAND_SCALE)
        out[:, 1] = moved.reshape(b, k * c, h, w)
        return out

    def hand_input(self, track: torch.Tensor, start: torch.Tensor | None) -> torch.Tensor:
        """What the hand FiLM reads of a (B, K, 6) hand track: its K hand states, or with cfg.hand_delta their
        changes from the (B, 6) `start` point's, then that state ((B, K + 1, 4))."""
        hand = track[..., 2:]
        if not self.cfg.hand_delta:
            return hand
        if start is None:
            raise ValueError("this video model reads the hand track's changes from the chunk's start; pass start=")
        now = start[:, None, 2:]
        return torch.cat([hand - now, now], dim=1)

    @torch.no_grad()
    def sample(self, z0: torch.Tensor, prompts: list[str], sampling: Sampling,
               generator: torch.Generator | None = None, grounding: torch.Tensor | None = None,
               track: torch.Tensor | None = None, start: torch.Tensor | None = None) -> torch.Tensor:
        """Integration of the flow from noise to a residual chunk in `sampling.steps` steps; returns absolute
        latents (B, 2, K, C, h, w). `sampling.noise` (eta in [0, 1]) makes each step stochastic: the next point is
        tau' x-hat + (1 - tau') n, where n mixes fresh noise (share eta) with the noise the current point implies
        (the rest, sqrt(1 - eta^2)); 0 is the Euler step itself. Fresh noise lets each step correct where the
        previous x-hat averaged over outcomes. `sampling.guidance` weighs the instruction (text and grounding
        against none); `track` (B, K, 2) conditions both of its branches alike (it is where the gripper is, not the
        text), and `start` (B, 6) is the track point it starts from (`forward`). `sampling.track_guidance` weighs
        the track the same way, against a third branch without it: the prediction is uncond + guidance (cond -
        uncond) + (track_guidance - 1)(cond - no track); None or 1 costs nothing and leaves the track an ordinary
        input. Runs on z0's device; the noise comes from the CPU
        `generator`, the same on every device."""
        b, device = z0.shape[0], z0.device
        cfg = self.cfg
        steps, guidance, track_guidance, noise = sampling.steps, sampling.guidance, sampling.track_guidance, \
            sampling.noise
        x = torch.randn(b, 2, cfg.keyframes, cfg.latent_channels, cfg.grid, cfg.grid, generator=generator).to(device)
        text = self.text_embedding(prompts, b)
        null = self.text_embedding(None, b)
        sigma = torch.zeros(b, device=device)
        taus = torch.linspace(0.0, 1.0, steps + 1, device=device)
        for i in range(steps):
            tau = taus[i].expand(b)
            cond = self(x, tau, z0, text, sigma, grounding, track, start)
            pred = cond
            if guidance != 1.0:
                uncond = self(x, tau, z0, null, sigma, None, track, start)
                pred = uncond + guidance * (cond - uncond)
            if track_guidance is not None and track_guidance != 1.0 and track is not None:
                pred = pred + (track_guidance - 1.0) * (cond - self(x, tau, z0, text, sigma, grounding, None))
            if noise and i < steps - 1:  # the last step lands on x-hat either way
                implied = (x - taus[i] * pred) / (1.0 - taus[i]).clamp_min(0.05)
                fresh = torch.randn(x.shape, generator=generator).to(device)
                x = taus[i + 1] * pred + (1.0 - taus[i + 1]) * (noise * fresh + (1.0 - noise ** 2) ** 0.5 * implied)
                continue
            velocity = (pred - x) / (1.0 - taus[i]).clamp_min(0.05)
            x = x + (taus[i + 1] - taus[i]) * velocity
        return z0[:, :, None] + x


def _widened(base: VideoModel, cfg: VideoModelConfig, at: int, channels: int) -> VideoModel:
    """A model of `cfg` with `base`'s weights whose stem reads `channels` more inputs from index `at`, their
    weights zero, so before any training it predicts exactly what `base` does; new modules keep their init."""
    if base.cfg.lora_rank or isinstance(base.stem, LoRAConv2d):
        raise ValueError("adapt the base before adding LoRA adapters (with_grounding / with_track, then add_lora)")
    model = VideoModel(cfg)
    state = {**model.state_dict(), **base.state_dict()}
    old = state["stem.weight"]
    new = torch.zeros(old.shape[0], old.shape[1] + channels, *old.shape[2:])
    new[:, :at] = old[:, :at]
    new[:, at + channels:] = old[:, at:]
    state["stem.weight"] = new
    model.load_state_dict(state)
    return model


def with_grounding(base: VideoModel, channels: int) -> VideoModel:
    """A copy of `base` that also reads `channels` grounding maps per view (fine-tuning adds grounding to a base
    pretrained without it); before any training it predicts exactly what `base` does."""
    if base.cfg.grounding_channels:
        raise ValueError(f"the model already reads {base.cfg.grounding_channels} grounding channels")
    if base.cfg.track:
        raise ValueError("add grounding before the gripper track (with_grounding, then with_track)")
    c = base.cfg.latent_channels
    return _widened(base, replace(base.cfg, grounding_channels=channels), 2 * c, 2 * channels)


def with_track(base: VideoModel, hand: bool = False, motion: bool = False, hand_delta: bool = False,
               motion_dropout: float = 0.0, wrist_prior: bool = False) -> VideoModel:
    """A copy of `base` with a new gripper-track regressor whose K maps both views read (`track.py`), with `hand`
    a track that also carries the hand's states (with `hand_delta` read as changes from the chunk's start, and
    with `wrist_prior` the wrist view reprojected to them), with `motion` a regressor that also reads the described
    motion (trained with the task's timing unknown with probability `motion_dropout`); before any training its
    video prediction is exactly `base`'s."""
    if base.cfg.track:
        raise ValueError("the model already follows a gripper track")
    c, g, k = base.cfg.latent_channels, base.cfg.grounding_channels, base.cfg.keyframes
    return _widened(base, replace(base.cfg, track=True, hand=hand, hand_delta=hand_delta, motion=motion,
                                      motion_dropout=motion_dropout, wrist_prior=wrist_prior),
                    2 * c + 2 * g, k + (k * c if wrist_prior else 0))
