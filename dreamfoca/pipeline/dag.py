"""A Snakefile-like DAG: rules declare what they need, which config keys they read and what they write.

A stage's output directory is `outputs/<stage>/<hash>/`, the hash covering the rule's version, the
values of its declared keys and its upstream hashes. `done.json` is written last, atomically, and only
after every declared output exists; a directory without it is an interrupted run that the stage resumes.
A rule's `measure_keys` change only what it measures of what it trains: a run that differs from a finished one
in those alone is handed that run's directory (`StageContext.trained`) and may take its trained files instead of
training again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from dreamfoca.atomic import write_json_atomic
from dreamfoca.distributed import barrier, world
from dreamfoca.pipeline.config import select
from dreamfoca.tracking import Tracker, make_tracker

log = logging.getLogger("dreamfoca")


@dataclass(frozen=True)
class Rule:
    name: str
    run: Callable[[StageContext], None]
    needs: tuple[str, ...] = ()
    keys: tuple[str, ...] = ()
    # keys a stage may read that cannot change its results (server address, timeouts): not hashed
    runtime_keys: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    files: tuple[str, ...] = ()  # repo files (e.g. prompt templates) whose content the outputs depend on
    version: str = "1"
    doc: str = ""
    # runs on every rank under torchrun (DDP training); other stages run on rank 0 while the rest wait
    distributed: bool = False
    # needs that depend on the config (evaluate's policy=..., init=scratch): cfg -> extra/replacement needs
    dynamic_needs: Callable[[DictConfig], tuple[str, ...]] | None = None
    # keys read only under some configs (evaluate reads synth.novel_tasks on the novel suite alone): cfg -> keys
    # hashed and shown to the stage beyond `keys`, so a config the stage ignores there re-keys nothing
    dynamic_keys: Callable[[DictConfig], tuple[str, ...]] | None = None
    # what a dry run of this stage would also run, beyond its needs (ablate: its cells): (cfg, outputs) -> lines
    dry_run_lines: Callable[[DictConfig, Path], list[str]] | None = None
    # checks of the stage's own values (ablate: its method names), run on the whole config when it loads
    check: Callable[[DictConfig], None] | None = None
    # keys (of `keys`) that change what the stage measures of what it trained, not the training itself
    # (finetune_video's sampling knobs): runs equal in every other key and upstream share a training hash
    measure_keys: tuple[str, ...] = ()

    def needs_for(self, cfg: DictConfig) -> tuple[str, ...]:
        return self.dynamic_needs(cfg) if self.dynamic_needs is not None else self.needs

    def keys_for(self, cfg: DictConfig) -> tuple[str, ...]:
        return (*self.keys, *(self.dynamic_keys(cfg) if self.dynamic_keys is not None else ()))


@dataclass
class StageContext:
    """What a stage's `run` receives: its config subset, output dir and upstream output dirs."""

    rule: Rule
    cfg: DictConfig
    out_dir: Path
    inputs: dict[str, Path]
    device: str  # where our trainers, encoders and policies compute: the runtime `device` key, resolved
    workers: int = 1
    logger: logging.Logger = field(default_factory=lambda: log)
    tracker: Tracker = field(default_factory=Tracker.off)  # experiment logger (runtime `tracking:` keys)
    # a finished run of this stage that trained what this one trains (`Rule.measure_keys` apart), or None
    trained: Path | None = None

    @property
    def outputs(self) -> Path:
        """The outputs root holding every `<stage>/<hash>/` dir."""
        return self.out_dir.parents[1]

    @property
    def feature_cache(self) -> Path:
        """V features of the datasets, keyed by V's and the dataset's hashes: shared by every stage."""
        return self.outputs / "_cache" / "features"


RULES: dict[str, Rule] = {}


def check_rules(cfg: DictConfig) -> None:
    """Every registered stage's own config check, so a bad value fails before any stage is planned."""
    for rule in RULES.values():
        if rule.check is not None:
            rule.check(cfg)


def register(rule: Rule) -> Rule:
    if not set(rule.measure_keys) <= set(rule.keys):
        raise ValueError(f"rule {rule.name}: measure_keys {sorted(set(rule.measure_keys) - set(rule.keys))} "
                         f"are not among its keys")
    if rule.name in RULES:
        raise ValueError(f"stage {rule.name!r} registered twice")
    RULES[rule.name] = rule
    return rule


def get_rule(name: str) -> Rule:
    if name not in RULES:
        raise KeyError(f"unknown stage {name!r}; valid stages: {', '.join(sorted(RULES))}")
    return RULES[name]


REPO_ROOT = Path(__file__).resolve().parents[2]


def file_digest(relpath: str) -> str:
    path = REPO_ROOT / relpath
    if not path.exists():
        raise FileNotFoundError(f"stage input file {path} is missing; restore it from the repository")
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _drop_nulls(values: Any) -> Any:
    """Without null keys, and without sections that held only null keys (so they hash like absent ones)."""
    if isinstance(values, dict):
        kept = {k: _drop_nulls(v) for k, v in values.items() if v is not None}
        return {k: v for k, v in kept.items() if not (isinstance(v, dict) and not v and values[k])}
    return values


def stage_hash(rule: Rule, cfg: DictConfig, upstream: dict[str, str], exclude: tuple[str, ...] = ()) -> str:
    """Of the stage's name, version, declared key values (but `exclude`) and upstream hashes. A null key hashes
    like an absent one, so adding an optional key (default null) to a stage keeps every existing result valid."""
    keys = [k for k in rule.keys_for(cfg) if k not in exclude]
    values = _drop_nulls(OmegaConf.to_container(select(cfg, keys), resolve=True))
    files = {f: file_digest(f) for f in rule.files}
    blob = json.dumps({"stage": rule.name, "version": rule.version, "config": values, "upstream": upstream,
                       **({"files": files} if files else {})}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def training_hash(rule: Rule, cfg: DictConfig, upstream: dict[str, str]) -> str | None:
    """The hash of what a stage with `measure_keys` trains: its stage hash without them; None without any."""
    return stage_hash(rule, cfg, upstream, exclude=rule.measure_keys) if rule.measure_keys else None


def trained_before(rule: Rule, out_dir: Path, trained: str | None) -> Path | None:
    """A finished sibling of `out_dir` whose `done.json` records the training hash `trained`, or None."""
    if trained is None or not out_dir.parent.is_dir():
        return None
    for other in sorted(out_dir.parent.iterdir()):
        if other != out_dir and is_complete(rule, other) and done_record(other).get("training_hash") == trained:
            return other
    return None


@dataclass
class PlannedStage:
    rule: Rule
    hash: str
    out_dir: Path
    status: str  # done | missing | stale | forced

    @property
    def needs_run(self) -> bool:
        return self.status != "done"


def done_record(out_dir: Path) -> dict:
    """What `done.json` recorded of a finished stage run: its hash, config, upstream, the wall seconds of the
    attempt that finished it, finish time."""
    return json.loads((out_dir / "done.json").read_text())


_LOG_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


def _start_message(stage: str, stage_hash: str) -> str:
    """The first line every attempt at a stage writes to its log (`build_seconds` counts attempts by it)."""
    return f"start {stage} {stage_hash}"


def build_seconds(out_dir: Path) -> float:
    """Wall seconds a finished stage took over all its attempts: `done.json`'s seconds for the attempt that
    finished it, plus every interrupted attempt of the same build (its `start` line in the stage's log to its
    last line; what a killed attempt did after its last line is not counted). A forced or stale rebuild starts
    a fresh dir and log, so the log holds one build's attempts only."""
    start_line = f"INFO {_start_message(out_dir.parent.name, out_dir.name)}"
    starts: list[float] = []
    last: list[float] = []
    log_path = out_dir / "log.txt"
    for line in log_path.read_text(errors="replace").splitlines() if log_path.exists() else []:
        m = _LOG_STAMP.match(line)
        if not m:
            continue
        t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
        if line[m.end():] == start_line:
            starts.append(t)
            last.append(t)
        elif starts:
            last[-1] = t
    interrupted = sum(b - a for a, b in zip(starts[:-1], last[:-1], strict=True))
    return round(interrupted + float(done_record(out_dir).get("seconds", 0.0)), 2)


def is_complete(rule: Rule, out_dir: Path) -> bool:
    return (out_dir / "done.json").exists() and all((out_dir / o).exists() for o in rule.outputs)


def plan(target: str, cfg: DictConfig, outputs: Path, force: bool = False) -> list[PlannedStage]:
    """Topologically ordered stages needed for `target`, each marked done / missing / stale / forced."""
    order: list[str] = []

    def visit(name: str, trail: tuple[str, ...]) -> None:
        if name in trail:
            raise ValueError(f"cycle in stage needs: {' -> '.join(trail + (name,))}")
        if name in order:
            return
        for need in get_rule(name).needs_for(cfg):
            visit(need, trail + (name,))
        order.append(name)

    visit(target, ())
    hashes: dict[str, str] = {}
    planned: list[PlannedStage] = []
    for name in order:
        rule = RULES[name]
        h = stage_hash(rule, cfg, {n: hashes[n] for n in rule.needs_for(cfg)})
        hashes[name] = h
        out_dir = outputs / name / h
        if force and name == target:
            status = "forced"
        elif is_complete(rule, out_dir):
            status = "done"
        elif (out_dir / "done.json").exists():
            status = "stale"  # marked done but an output has gone missing
        else:
            status = "missing"
        planned.append(PlannedStage(rule, h, out_dir, status))
    return planned


def _file_logger(out_dir: Path, name: str) -> logging.Logger:
    logger = logging.getLogger(f"dreamfoca.{name}")
    logger.setLevel(logging.INFO)
    for h in list(logger.handlers):
        logger.removeHandler(h)
        h.close()
    handler = logging.FileHandler(out_dir / "log.txt")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logger.addHandler(handler)
    logger.propagate = False  # per-episode lines go to the stage's log file; the console shows tqdm
    return logger


def execute(planned: list[PlannedStage], cfg: DictConfig, workers: int = 1, only: set[Path] | None = None) -> None:
    """Run the planned stages in order (those whose dir is in `only`, when given), one builder per stage dir
    (`stage_lock`): a stage another process finished meanwhile is skipped. Under torchrun, rank 0 owns the
    files; `distributed` rules train on every rank, the others run on rank 0 while the remaining ranks wait at
    a barrier."""
    rank, size = world()
    dirs = {p.rule.name: p.out_dir for p in planned}
    for p in planned:
        if only is not None and p.out_dir not in only:
            continue
        if not p.needs_run:
            if rank == 0:
                log.info("skip %s (done: %s)", p.rule.name, p.out_dir)
            continue
        if size == 1:
            with stage_lock(p.out_dir):
                if p.status != "forced" and is_complete(p.rule, p.out_dir):
                    log.info("skip %s (built meanwhile by another process: %s)", p.rule.name, p.out_dir)
                    continue
                _prepare(p)
                _run_stage(p, cfg, dirs, workers, rank)
            continue
        if rank == 0:
            _prepare(p)
        barrier()
        if rank == 0 or p.rule.distributed:
            _run_stage(p, cfg, dirs, workers, rank)
        barrier()


def _prepare(p: PlannedStage) -> None:
    if p.status in ("forced", "stale") and p.out_dir.exists():
        shutil.rmtree(p.out_dir)
    p.out_dir.mkdir(parents=True, exist_ok=True)
    sweep_temporaries(p.out_dir)


@contextmanager
def stage_lock(out_dir: Path) -> Iterator[None]:
    """Exclusive right to build one stage dir, across the processes (and machines) sharing the outputs root.

    An flock on `<outputs>/_locks/<stage>-<hash>.lock`: the kernel drops it when its holder dies, so a crashed
    builder never blocks a rerun, and the rerun resumes what the crashed one left."""
    from filelock import FileLock, Timeout

    locks = out_dir.parents[1] / "_locks"
    locks.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(locks / f"{out_dir.parent.name}-{out_dir.name}.lock"))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        log.info("waiting for another process building %s", out_dir)
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


# `atomic.atomic_path` temp files (`.NAME.tmpPID[.suffix]`) and the old copy of a dataset being replaced
# (`.NAME.oldPID`): what a killed writer leaves behind, never a finished output
_TEMPORARY = re.compile(r"^\..+\.(tmp|old)\d+(\.[^.]+)?$")


def sweep_temporaries(out_dir: Path) -> list[Path]:
    """Remove what killed writers left in a stage dir about to (re)run; the resumable caches stay."""
    swept = [p for p in out_dir.rglob(".*") if _TEMPORARY.match(p.name)]
    for p in swept:
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    return swept


def _run_stage(p: PlannedStage, cfg: DictConfig, dirs: dict[str, Path], workers: int, rank: int) -> None:
    needs = p.rule.needs_for(cfg)
    logger = _file_logger(p.out_dir, p.rule.name) if rank == 0 else logging.getLogger(f"dreamfoca.rank{rank}")
    view = select(cfg, [*p.rule.keys_for(cfg), *p.rule.runtime_keys])
    tracker = make_tracker(cfg.get("tracking") if rank == 0 else None, p.out_dir.parents[1], p.rule.name, p.hash,
                           OmegaConf.to_container(view, resolve=True))
    from dreamfoca.devices import resolve

    trained = training_hash(p.rule, cfg, {n: dirs[n].name for n in needs})  # upstream dirs are named by hash
    ctx = StageContext(rule=p.rule, cfg=view, out_dir=p.out_dir, inputs={n: dirs[n] for n in needs},
                       workers=workers, logger=logger, tracker=tracker, device=str(resolve(cfg.get("device"))),
                       trained=trained_before(p.rule, p.out_dir, trained))
    if rank == 0:
        log.info("run %s -> %s", p.rule.name, p.out_dir)
        ctx.logger.info(_start_message(p.rule.name, p.hash))
    start = time.time()
    try:
        p.rule.run(ctx)
    finally:
        tracker.close()
    if rank != 0:
        return
    missing = [o for o in p.rule.outputs if not (p.out_dir / o).exists()]
    if missing:
        raise RuntimeError(f"stage {p.rule.name} finished without writing {missing}; not marking it done")
    write_json_atomic(p.out_dir / "done.json", {
        "stage": p.rule.name, "hash": p.hash, "version": p.rule.version,
        **({"training_hash": trained} if trained else {}),
        "config": OmegaConf.to_container(ctx.cfg, resolve=True),
        "upstream": {n: str(dirs[n]) for n in needs},
        "outputs": list(p.rule.outputs), "seconds": round(time.time() - start, 2),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
    })
    log.info("done %s in %.1fs", p.rule.name, time.time() - start)


def describe_rules() -> str:
    lines = []
    for name in sorted(RULES):
        r = RULES[name]
        lines.append(f"{name}: {r.doc}")
        dyn = " (+ depends on the config)" if r.dynamic_needs else ""
        lines.append(f"  needs:   {', '.join(r.needs) or '-'}{dyn}")
        lines.append(f"  keys:    {', '.join(r.keys) or '-'}{' (+ depends on the config)' if r.dynamic_keys else ''}")
        if r.runtime_keys:
            lines.append(f"  runtime: {', '.join(r.runtime_keys)} (not hashed)")
        lines.append(f"  outputs: {', '.join(r.outputs) or '-'}")
        if r.files:
            lines.append(f"  files:   {', '.join(r.files)}")
    return "\n".join(lines)
