"""The policy's configs: the VLA's architecture (`PolicyConfig`), FOCA's knobs (`FocaConfig`) and loss terms.

`FocaConfig` is the `foca:` section: the token counts and the explicit decoder the model builds, the loss
weights and InfoNCE temperature the objective uses, and the future-offset distribution the sampler draws
from all read this one object. `Terms` is a parsed `losses=` string (`fm+exp+imp`); every consumer asks it
what is on instead of re-parsing the text.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from omegaconf import DictConfig

from dreamfoca.configuration import ConfigValueError, FromConfig
from dreamfoca.errors import UserFacingError
from dreamfoca.sim.scene import CAMERAS

LOSS_NAMES = ("fm", "exp", "imp")
VIEWS = len(CAMERAS)


class LossSpecError(UserFacingError, ValueError):
    """A losses= value that names no valid combination of terms."""


class Terms(frozenset):
    """The loss terms a policy trains with: a subset of fm (flow matching), exp (explicit), imp (implicit)."""

    @classmethod
    def parse(cls, spec: str) -> Terms:
        """'fm+exp+imp' -> Terms({'fm', 'exp', 'imp'}); an unknown or empty term names the valid ones."""
        terms = frozenset(t.strip() for t in str(spec).split("+") if t.strip())
        bad = sorted(terms - set(LOSS_NAMES))
        if bad or not terms:
            raise LossSpecError(f"losses={spec!r}: unknown terms {bad}; use '+'-joined terms from "
                                f"{list(LOSS_NAMES)}, e.g. fm+imp or fm+exp+imp")
        return cls(terms)

    @classmethod
    def of(cls, *names: str) -> Terms:
        return cls(names)

    @property
    def explicit(self) -> bool:
        return "exp" in self

    @property
    def implicit(self) -> bool:
        return "imp" in self

    @property
    def foca(self) -> bool:
        """Any future-oriented term: the model needs FOCA tokens and the sampler future frames."""
        return self.explicit or self.implicit

    @property
    def label(self) -> str:
        return "+".join(sorted(self))


FM = Terms.of("fm")


@dataclass(frozen=True)
class FocaConfig(FromConfig):
    """The `foca:` section (its `losses` key is the `foca` stage's terms, read by the stage).

    n_exp: explicit tokens in total, n_exp / 2 per camera view. exp_width: width of P_exp, the 2-block decoder
    that reads N_p = roi_grid² box queries per view from r_exp's outputs. exp_init: adaptive (e_j + W_exp of V's
    pooled features) or random (learnable e_j only). exp_weight, imp_weight: λ_exp, λ_imp in L_fm + λ_exp L_exp
    + λ_imp L_imp. temperature: InfoNCE's τ. gamma, k_max: the future offset k ~ truncated Geometric(1 - gamma)
    on 1..k_max. future_frames: 1 for the single future frame t+k; 3 for t+k, t+2k, t+3k (the multi-frame
    variant). roi_grid: N_p = roi_grid² future patch features per view."""

    SECTION: ClassVar[str] = "foca"

    n_exp: int
    exp_width: int
    exp_init: str
    exp_weight: float
    imp_weight: float
    temperature: float
    gamma: float
    k_max: int
    future_frames: int
    roi_grid: int

    def __post_init__(self) -> None:
        if self.n_exp % VIEWS:
            raise ConfigValueError(f"foca.n_exp={self.n_exp} must be a multiple of the {VIEWS} camera views")


@dataclass(frozen=True, kw_only=True)
class PolicyConfig(FromConfig):
    """The VLA's architecture (saved in every policy checkpoint).

    From the config: channels (V's feature dim C, vision.channels), chunk (actions predicted per call), hidden
    (width d), heads, layers (F's depth), expert_layers (the flow-matching action expert's depth), and with
    FOCA tokens on, n_exp / exp_init / exp_width / roi_grid (see `FocaConfig`; None without them). `implicit`
    (one r_imp token per view) follows the loss terms. The rest are architecture constants: V's patch grid,
    the two views, 4-d state and action, text length and vocabulary, P_exp's depth, spatial-softmax keypoints."""

    YAML: ClassVar[dict[str, str]] = {
        "channels": "vision.channels", "chunk": "policy.chunk", "hidden": "policy.hidden",
        "heads": "policy.heads", "layers": "policy.layers", "expert_layers": "policy.expert_layers"}
    GIVEN: ClassVar[dict[str, Any]] = {"n_exp": 0, "implicit": False, "exp_init": None, "exp_width": None,
                                       "roi_grid": None}

    channels: int
    grid: int = 8
    views: int = VIEWS
    state_dim: int = 4
    action_dim: int = 4
    chunk: int
    hidden: int
    heads: int
    layers: int
    expert_layers: int
    text_len: int = 16
    vocab: int = 1024
    n_exp: int
    implicit: bool
    exp_init: str | None
    roi_grid: int | None
    exp_blocks: int = 2
    exp_width: int | None
    keypoints: int = 16

    def __post_init__(self) -> None:
        if self.hidden % self.heads:
            raise ConfigValueError(f"policy.hidden={self.hidden} must be divisible by policy.heads={self.heads}")
        if self.exp_width is not None and self.exp_width % self.heads:
            raise ConfigValueError(f"foca.exp_width={self.exp_width} must be divisible by policy.heads={self.heads}")
        if self.n_exp % self.views:
            raise ConfigValueError(f"foca.n_exp={self.n_exp} must be a multiple of the {self.views} camera views")

    @classmethod
    def check(cls, cfg: DictConfig) -> None:
        cls.for_terms(cfg, Terms(LOSS_NAMES))

    @classmethod
    def for_terms(cls, cfg: DictConfig, terms: Terms, foca: FocaConfig | None = None) -> PolicyConfig:
        """The architecture that trains `terms`: FOCA's tokens and heads only where a FOCA term is on."""
        if not terms.foca:
            return cls.from_cfg(cfg, **cls.GIVEN)
        foca = FocaConfig.from_cfg(cfg) if foca is None else foca
        return cls.from_cfg(cfg, n_exp=foca.n_exp if terms.explicit else 0, implicit=terms.implicit,
                            exp_init=foca.exp_init, exp_width=foca.exp_width, roi_grid=foca.roi_grid)

    @property
    def terms(self) -> Terms:
        """The FOCA terms this architecture can train (plus fm, which every VLA can)."""
        return Terms({"fm", *(("exp",) if self.n_exp else ()), *(("imp",) if self.implicit else ())})

    @property
    def image_tokens(self) -> int:
        return self.views * ((self.grid // 2) ** 2 + (1 if self.keypoints else 0))

    @property
    def sequence_length(self) -> int:
        """F's tokens: text + image prefix, then r_exp, then one r_imp per view."""
        return self.text_len + self.image_tokens + self.n_exp + (self.views if self.implicit else 0)
