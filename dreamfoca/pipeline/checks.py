"""Value checks for every config key, run when the config loads, before anything is planned or written.

`VALUE_CHECKS` maps a key to a check that returns None for a good value or a short phrase saying what is wrong
("must be positive"); `_cross` relates keys that no one config class holds (the regime among the demo regimes);
the typed configs check their own fields' relations in `__post_init__` (`configuration.check_all`: a policy's
width divisible by its heads). Stages add checks of their own through `Rule.check` (ablate: method names).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

from omegaconf import DictConfig, OmegaConf

from dreamfoca.configuration import check_all
from dreamfoca.idm import IGM_LABELS, PLAN
from dreamfoca.tracking import BACKENDS
from dreamfoca.training import PRECISIONS

Check = Callable[[Any], str | None]


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def at_least(lo: float) -> Check:
    return lambda v: None if _number(v) and v >= lo else f"must be a number >= {lo}"


def positive(v: Any) -> str | None:
    return None if _number(v) and v > 0 else "must be positive"


def positive_or_null(v: Any) -> str | None:
    return None if v is None or positive(v) is None else "must be positive, or null"


def flag_or_null(v: Any) -> str | None:
    return None if v in (None, True, False) else "must be true, false or null"


def fraction(v: Any) -> str | None:
    return None if _number(v) and 0 <= v <= 1 else "must be between 0 and 1"


def multiple_of(k: int, lo: int) -> Check:
    msg = f"must be a multiple of {k}, at least {lo}"
    return lambda v: None if isinstance(v, int) and v >= lo and v % k == 0 else msg


def one_of(*choices: Any) -> Check:
    return lambda v: None if v in choices else f"must be one of {list(choices)}"


def open_unit(v: Any) -> str | None:
    return None if _number(v) and 0 < v < 1 else "must be strictly between 0 and 1"


def _losses(v: Any) -> str | None:
    from dreamfoca.policy.configuration import LossSpecError, Terms

    try:
        Terms.parse(v)
    except LossSpecError as e:
        return "names " + str(e).split(": ", 1)[1]
    return None


def _task_spec(v: Any) -> str | list[str]:
    """A task-list config value as `sim.tasks` takes it: a name / family string, or a plain list of names."""
    return v if isinstance(v, str) else list(v)


def _tasks(suite_name: str) -> Check:
    def check(v: Any) -> str | None:
        from dreamfoca.sim.tasks import TARGET_TASKS, pretraining_tasks, resolve_tasks

        try:
            spec = _task_spec(v)
            resolve_tasks(spec, TARGET_TASKS) if suite_name == "target" else pretraining_tasks(spec)
        except ValueError as e:
            return f"names {e}"
        return None
    return check


def _novel(v: Any) -> str | None:
    from dreamfoca.sim.tasks import novel_tasks

    if v is not None and not isinstance(v, (str, list)):
        return "must be null, all or a list of novel task names"
    try:
        novel_tasks(None if v is None else _task_spec(v))
    except ValueError as e:
        return f"names {e}"
    return None


def _percent(v: Any) -> str | None:
    return None if isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 100 else "must be a percentage in 1..100"


def _regimes(v: Any) -> str | None:
    ok = isinstance(v, list) and v and all(_percent(g) is None for g in v)
    return None if ok else "must be a non-empty list of percentages in 1..100"


def _prompt_variations(v: Any) -> str | None:
    from dreamfoca.sim.tasks import TARGET_TASKS

    for item in v:
        if not (isinstance(item, dict) and set(item) == {"source", "instruction"}):
            return "must be a list of {source: TASK, instruction: TEXT} entries"
        if item["source"] not in TARGET_TASKS:
            return (f"must name sources among the target tasks ({item['source']!r} is not one: "
                    f"{', '.join(TARGET_TASKS)})")
        if not str(item["instruction"]).strip():
            return "must give every entry a non-empty instruction"
    return None


def _device(v: Any) -> str | None:
    return None if re.fullmatch(r"cpu|mps|cuda(:\d+)?", str(v)) else "must be cpu, cuda, cuda:N or mps"


def _seed(v: Any) -> str | None:
    return None if isinstance(v, int) and not isinstance(v, bool) and v >= 0 else "must be a non-negative integer"


def _train_seed(v: Any) -> str | None:
    return None if v is None or _seed(v) is None else "must be a non-negative integer, or null to follow seed"


NONNEG, POS = at_least(0), at_least(1)
VALUE_CHECKS: dict[str, Check] = {
    "seed": _seed, "train_seed": _train_seed, "regime": _percent,
    "sim.image_size": multiple_of(16, 32), "sim.max_steps": POS,
    "demos.tasks": _tasks("target"), "demos.episodes_per_task": POS, "demos.seed_start": NONNEG,
    "demos.max_attempts_factor": POS, "demos.regimes": _regimes,
    "play.tasks": _tasks("play"), "play.episodes_per_task": POS, "play.explore_episodes": NONNEG,
    "play.seed_start": NONNEG,
    "eval.seed_start": NONNEG, "eval.n_seeds": POS,
    "annotate.annotator": one_of("grounded", "openai"), "annotate.openai.frames": POS,
    "annotate.openai.timeout_s": positive, "annotate.openai.max_retries": NONNEG, "annotate.openai.backoff_s": NONNEG,
    "annotate.openai.concurrency": POS, "annotate.prompt_variations": _prompt_variations,
    "vision.channels": POS, "vision.width": multiple_of(8, 8), "vision.steps": POS, "vision.batch": POS,
    "vision.lr": positive,
    "worldmodel.keyframes": POS, "worldmodel.stride": POS, "worldmodel.hidden": multiple_of(8, 8),
    "worldmodel.blocks": POS, "worldmodel.batch": POS, "worldmodel.pretrain_steps": POS,
    "worldmodel.pretrain_lr": positive, "worldmodel.variant": one_of("full", "lora"), "worldmodel.lora_rank": POS,
    "worldmodel.finetune_steps": POS, "worldmodel.finetune_lr": positive, "worldmodel.sample_steps": POS,
    "worldmodel.guidance": NONNEG, "worldmodel.heldout_per_task": POS, "worldmodel.heldout_seed_start": NONNEG,
    "worldmodel.eval_keyframes": POS,
    "worldmodel.attention_heads": lambda v: None if v is None or (isinstance(v, int) and v >= 1)
    else "must be a positive integer (heads), or null for none",
    "worldmodel.track_guidance": positive_or_null,
    "worldmodel.precision": lambda v: None if v is None or v in PRECISIONS
    else f"must be one of {sorted(PRECISIONS)}, or null for float32",
    "worldmodel.composite": positive_or_null,
    "worldmodel.sample_noise": lambda v: None if v is None or fraction(v) is None
    else "must be between 0 and 1, or null",
    "worldmodel.base_grounding": lambda v: None if v in (None, True, False) else "must be true, false or null",
    "worldmodel.track": lambda v: None if v in (None, True, False) else "must be true, false or null",
    "worldmodel.track_play": lambda v: None if v in (None, True, False) else "must be true, false or null",
    "worldmodel.track_hand": lambda v: None if v in (None, True, False) else "must be true, false or null",
    "worldmodel.track_hand_delta": lambda v: None if v in (None, True, False) else "must be true, false or null",
    "worldmodel.track_wrist_prior": lambda v: None if v in (None, True, False) else "must be true, false or null",
    "worldmodel.track_motion": lambda v: None if v in (None, True, False) else "must be true, false or null",
    "worldmodel.track_motion_dropout": lambda v: None if v is None or (_number(v) and 0 < v < 1)
    else "must be in (0, 1), or null for none",
    "worldmodel.finetune_play_share": lambda v: None if v is None or (_number(v) and 0 < v < 1)
    else "must be in (0, 1), or null for the demos only",
    "synthesize.source": one_of("worldmodel", "oracle"),
    "synth.novel_tasks": _novel,
    "synth.rollouts_per_episode": POS, "synth.max_keyframes": POS, "synth.batch": POS, "synth.previews": NONNEG,
    "critic.threshold": fraction,
    "policy.hidden": POS, "policy.heads": POS, "policy.layers": POS, "policy.expert_layers": POS, "policy.chunk": POS,
    "policy.execute": POS, "policy.flow_steps": POS, "policy.batch": POS, "policy.lr": positive,
    "policy.pretrain_lr": positive, "policy.steps": POS, "policy.pretrain_steps": POS,
    "policy.init": one_of("pretrained", "scratch"), "policy.checkpoint_every": POS,
    "foca.losses": _losses, "foca.n_exp": NONNEG, "foca.exp_width": POS, "foca.exp_init": one_of("adaptive", "random"),
    "foca.exp_weight": NONNEG, "foca.imp_weight": NONNEG, "foca.temperature": positive, "foca.gamma": open_unit,
    "foca.k_max": POS, "foca.future_frames": one_of(1, 3), "foca.roi_grid": POS,
    "phase1.losses": _losses, "phase1.steps": POS, "phase1.anchor": positive_or_null, "phase2.losses": _losses,
    "phase2.synthetic_fraction": lambda v: None if _number(v) and 0 <= v < 1 else "must be in [0, 1)",
    "evaluate.policy": one_of("pretrain_policy", "baseline", "foca", "phase1", "phase2", "igm"),
    "evaluate.suite": one_of("target", "play", "novel"), "evaluate.horizon_factor": positive, "evaluate.videos": NONNEG,
    "evaluate.envs": POS,
    "idm.horizon": POS, "idm.objective": one_of("regression", "flow"), "idm.steps": POS, "idm.batch": POS,
    "idm.lr": positive, "idm.heldout_per_task": POS, "idm.blur": positive_or_null,
    "igm.synthetic_fraction": fraction, "igm.pseudo_source": one_of("synthetic", "real"),
    "igm.labels": one_of(*IGM_LABELS), "igm.replay_filter": flag_or_null, "phase1.replay_filter": flag_or_null,
    "seeds": POS,
    "ablate.regimes": lambda v: None if v == [] else _regimes(v),
    "ablate.executor": one_of("local", "ray"), "ablate.cpus_per_cell": POS, "ablate.gpus_per_cell": NONNEG,
    "peer.steps": NONNEG, "peer.batch": NONNEG, "peer.lr": positive, "peer.chunk_size": POS,
    "peer.n_action_steps": POS, "peer.dim_model": POS, "peer.n_heads": POS, "peer.dim_feedforward": POS,
    "peer.n_encoder_layers": POS, "peer.n_vae_encoder_layers": POS, "peer.num_workers": NONNEG,
    "peer.device": _device,
    "device": lambda v: None if re.fullmatch(r"auto|cpu|cuda(:\d+)?", str(v)) else "must be auto, cpu, cuda or cuda:N",
    "tracking.backend": one_of(*BACKENDS), "tracking.wandb_mode": one_of("offline", "online"),
    "tracking.project": lambda v: None if str(v).strip() else "must be a non-empty project name",
}


def _cross(cfg: DictConfig) -> list[tuple[str, str]]:
    """(key, what its value must be) for every rule relating two or more keys that the config breaks."""
    bad = []
    regimes = list(cfg.demos.regimes)
    if cfg.regime not in regimes:
        bad.append(("regime", f"one of demos.regimes {regimes}"))
    for g in cfg.ablate.regimes:
        if g not in regimes:
            bad.append(("ablate.regimes", f"a subset of demos.regimes {regimes} ({g} is not in it)"))
    if cfg.policy.execute > cfg.policy.chunk:
        bad.append(("policy.execute", f"at most policy.chunk={cfg.policy.chunk} (actions executed per chunk)"))
    if cfg.worldmodel.base_grounding and not cfg.worldmodel.grounding:
        bad.append(("worldmodel.grounding", "true when worldmodel.base_grounding is (fine-tuning reads the maps)"))
    if cfg.idm.horizon % cfg.worldmodel.stride:
        bad.append(("idm.horizon", f"a multiple of worldmodel.stride={cfg.worldmodel.stride}"))
    for key in ("finetune_play_share", "track_play"):
        if cfg.worldmodel[key] and not _play_scenes_overlap(cfg):
            bad.append((f"worldmodel.{key}", "null unless play.tasks has tasks in the demos' scenes "
                                             "(play.tasks=multitask has)"))
    if cfg.worldmodel.track_play and not cfg.worldmodel.track:
        bad.append(("worldmodel.track", "true when worldmodel.track_play is (play teaches the track regressor)"))
    if cfg.worldmodel.track_guidance is not None and not cfg.worldmodel.track:
        bad.append(("worldmodel.track", "true when worldmodel.track_guidance is set (it weighs the gripper track)"))
    if cfg.worldmodel.track_hand and not cfg.worldmodel.track:
        bad.append(("worldmodel.track", "true when worldmodel.track_hand is (the hand extends the gripper track)"))
    if cfg.worldmodel.track_hand_delta and not cfg.worldmodel.track_hand:
        bad.append(("worldmodel.track_hand", "true when worldmodel.track_hand_delta is (it says how the hand states "
                                             "are read)"))
    if cfg.worldmodel.track_wrist_prior and not cfg.worldmodel.track_hand_delta:
        bad.append(("worldmodel.track_hand_delta", "true when worldmodel.track_wrist_prior is (the prior reprojects "
                                                   "the wrist view from each chunk's start)"))
    if cfg.worldmodel.track_motion and not cfg.worldmodel.track:
        bad.append(("worldmodel.track", "true when worldmodel.track_motion is (the track regressor reads the motion)"))
    if cfg.worldmodel.track_motion_dropout is not None and not cfg.worldmodel.track_motion:
        bad.append(("worldmodel.track_motion", "true when worldmodel.track_motion_dropout is set (it drops part of "
                                               "the described motion)"))
    if cfg.igm.labels == PLAN and not cfg.worldmodel.track_hand and cfg.synthesize.source != "oracle":
        bad.append(("igm.labels", "chunk, state or grasp unless worldmodel.track_hand=true or synthesize.source=oracle "
                                  "(only those videos carry the hand path they were made from)"))
    return bad


def _play_scenes_overlap(cfg: DictConfig) -> bool:
    from dreamfoca.sim.tasks import TARGET_TASKS, pretraining_tasks, resolve_tasks
    demo_scenes = {t.scene for t in resolve_tasks(_task_spec(cfg.demos.tasks), TARGET_TASKS)}
    return any(t.scene in demo_scenes for t in pretraining_tasks(_task_spec(cfg.play.tasks)))


def cross_errors(cfg: DictConfig) -> list[str]:
    """One message per broken rule relating keys (`_cross`) or fields of a typed config (`check_all`)."""
    return [f"{key}={OmegaConf.select(cfg, key)!r} must be {why}" for key, why in _cross(cfg)] + check_all(cfg)


def value_errors(flat: dict[str, Any], cfg: DictConfig) -> list[str]:
    """One message per bad value: its key, the value, what it must be."""
    errors = []
    for key, check in VALUE_CHECKS.items():
        if key in flat and (why := check(flat[key])) is not None:
            errors.append(f"{key}={flat[key]!r} {why}")
    return errors or cross_errors(cfg)  # cross rules assume every single value is sane
