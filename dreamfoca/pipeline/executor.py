"""Running many planned targets (an ablation's cells): in this process, or as Ray tasks on a laptop or a cluster.

Both executors build exactly the stages the plans name, through `dag.execute`, so results and hashes do not
depend on the executor. With Ray, every missing stage of the grid becomes one node (a stage two cells share is
built once) and one Ray task with `cpus_per_cell` CPUs (and torch threads) and `gpus_per_cell` GPUs, submitted
when the stages it needs are built; no more tasks are in flight than the cluster has slots, and the ready stage
with the most stages waiting on it goes first. Workers must see the same outputs directory (one machine, or a
shared filesystem on a cluster). A worker that dies mid-stage is retried by Ray; the stage resumes from its
checkpoints, and the stage lock keeps any stage dir to one builder at a time.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from dreamfoca.pipeline.dag import PlannedStage, build_seconds, execute, plan

log = logging.getLogger("dreamfoca")
EXECUTORS = ("local", "ray")
# environment a Ray worker needs to run stages as the runner does (headless rendering, no downloads)
_WORKER_ENV = ("MUJOCO_GL", "HF_HUB_OFFLINE", "HF_HOME", "HF_LEROBOT_HOME", "PYOPENGL_PLATFORM")


@dataclass(eq=False)
class Cell:
    """One target to build: a label for progress lines, the target stage, its config, its plan, and its round:
    the Ray executor finishes the cells of a lower round first (one training seed's whole table before the next
    seed's), so a grid stopped part-way leaves complete rounds rather than a scatter of cells."""

    label: str
    target: str
    cfg: DictConfig
    planned: list[PlannedStage]
    round: int = 0

    @property
    def todo(self) -> list[PlannedStage]:
        return [p for p in self.planned if p.needs_run]


class Progress:
    """Cells done / running / left, and an ETA from the cells finished so far (wall time per finished cell,
    divided over the cells that run at once). Of the cells started and not finished, at most `parallel` run."""

    def __init__(self, total: int, parallel: int, report: Callable[[str], None]):
        self.total, self.parallel, self.report = total, max(1, parallel), report
        self.done, self.in_flight, self.started = 0, 0, time.time()
        self.finished_work: list[float] = []

    def start(self, n: int = 1) -> None:
        self.in_flight += n

    def finish(self, label: str, seconds: float | None = None) -> str:
        self.in_flight -= 1
        self.done += 1
        if seconds is not None:
            self.finished_work.append(seconds)
        running = min(self.in_flight, self.parallel)
        left = self.total - self.done
        eta = ""
        if self.finished_work and left:
            per_cell = sum(self.finished_work) / len(self.finished_work)
            eta = f", ETA {_clock(per_cell * left / min(self.parallel, left))}"
        line = (f"grid: {label} finished; cells done {self.done} / running {running} / left {left - running} of "
                f"{self.total} ({_clock(time.time() - self.started)} elapsed{eta})")
        self.report(line)
        return line


class StageProgress:
    """Stages built / running / left of a stage-level grid, and an ETA: an unbuilt stage is expected to take the
    mean wall time of the stages of its kind built so far, by this run or (`prior`, as their `done.json` recorded
    it) by an earlier one of the same grid; of every such stage while none of its kind is. The stages left share
    `parallel` slots. Cells finish late on such a grid (their evaluations wait for the trainings most cells
    need), so this is the line that shows how far it is."""

    def __init__(self, kinds: list[str], parallel: int, report: Callable[[str], None],
                 prior: dict[str, list[float]] | None = None):
        self.left = {k: kinds.count(k) for k in dict.fromkeys(kinds)}
        self.total, self.parallel, self.report = len(kinds), max(1, parallel), report
        self.seconds: dict[str, list[float]] = {k: list(v) for k, v in (prior or {}).items()}

    def eta(self) -> float | None:
        """Seconds until every stage is built, or None while no stage of the grid has been built."""
        times = [t for ts in self.seconds.values() for t in ts]
        if not times:
            return None
        mean = sum(times) / len(times)
        work = sum(n * (sum(self.seconds[k]) / len(self.seconds[k]) if self.seconds.get(k) else mean)
                   for k, n in self.left.items())
        return work / min(self.parallel, max(1, sum(self.left.values())))

    def built(self, kind: str, label: str, seconds: float, running: int) -> str:
        self.left[kind] -= 1
        self.seconds.setdefault(kind, []).append(seconds)
        done = self.total - sum(self.left.values())
        eta = self.eta()
        line = (f"grid: built {kind} of {label} in {_clock(seconds)}; stages built {done} / running {running} / "
                f"left {self.total - done - running} of {self.total}"
                + (f", ETA {_clock(eta)}" if eta and done < self.total else ""))
        self.report(line)
        return line


def built_seconds(cells: list[Cell]) -> dict[str, list[float]]:
    """Wall seconds of the stages the cells plan that are already built (every attempt, `build_seconds`), per
    kind, once per stage dir: what an earlier run of the same grid measured, for the ETA of the stages left."""
    seen: dict[Path, tuple[str, float]] = {}
    for cell in cells:
        for p in cell.planned:
            if not p.needs_run and p.out_dir not in seen:
                seen[p.out_dir] = (p.rule.name, build_seconds(p.out_dir))
    out: dict[str, list[float]] = {}
    for kind, seconds in seen.values():
        out.setdefault(kind, []).append(seconds)
    return out


def _clock(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def run_cells(cells: list[Cell], executor: str, report: Callable[[str], None], register: str, cpus_per_cell: int = 1,
              gpus_per_cell: float = 0, address: str = "") -> None:
    """Build every cell's missing stages with the given executor (`local` or `ray`). `register` names the module
    whose import registers the stages' rules (a Ray worker imports it before planning)."""
    if executor not in EXECUTORS:
        raise ValueError(f"executor {executor!r} is not one of {EXECUTORS}")
    if executor == "local":
        progress = Progress(len(cells), 1, report)
        for cell in cells:
            start = time.time()
            progress.start()
            execute(cell.planned, cell.cfg)
            progress.finish(cell.label, time.time() - start if cell.todo else None)
        return
    _run_on_ray(cells, report, register, cpus_per_cell, gpus_per_cell, address)


@dataclass(eq=False)
class StageNode:
    """One missing stage dir of the grid: the first cell planning it (whose config builds it), every cell
    planning it, and the missing stage dirs it needs."""

    stage: PlannedStage
    owner: Cell
    cells: list[Cell]
    needs: set[Path]


def stage_graph(cells: list[Cell]) -> dict[Path, StageNode]:
    """The grid's missing stages, once each (two cells planning the same dir share one node), in plan order."""
    nodes: dict[Path, StageNode] = {}
    for cell in cells:
        todo = {p.out_dir for p in cell.todo}
        dirs = {p.rule.name: p.out_dir for p in cell.planned}
        for p in cell.todo:
            needs = {dirs[n] for n in p.rule.needs_for(cell.cfg) if dirs[n] in todo}
            nodes.setdefault(p.out_dir, StageNode(p, cell, [], needs)).cells.append(cell)
    return nodes


def ready_stages(nodes: dict[Path, StageNode], built: set[Path], submitted: set[Path]) -> list[StageNode]:
    """The nodes not yet submitted whose needed stages are all built: those of the earliest round first (the
    lowest of the cells planning them), within a round those with the most stages waiting on them (the IDM and
    phase 1 that whole families of cells need), then in plan order."""
    below: dict[Path, set[Path]] = {}

    def downstream(d: Path) -> set[Path]:
        if d not in below:
            below[d] = set()
            for other, n in nodes.items():
                if d in n.needs:
                    below[d] |= {other} | downstream(other)
        return below[d]

    ready = [n for d, n in nodes.items() if d not in submitted and n.needs <= built]
    return sorted(ready, key=lambda n: (min(c.round for c in n.cells), -len(downstream(n.stage.out_dir))))


def start_ray(address: str, env: dict[str, str], num_cpus: int | None = None) -> None:
    """Connect to the cluster at `address`, or start one on this machine when it is empty (with `num_cpus`, all
    of the machine's when None). A cluster started here owns the machine: Ray's default worker niceness (15)
    would starve every stage beside any other process, so its workers run at the driver's priority unless
    `RAY_worker_niceness` says otherwise."""
    import ray

    own = {"worker_niceness": 0} if not address and "RAY_worker_niceness" not in os.environ else None
    ray.init(address=address or None, num_cpus=None if address else num_cpus, include_dashboard=False,
             log_to_driver=False, runtime_env={"env_vars": env}, _system_config=own)


def _run_on_ray(cells: list[Cell], report: Callable[[str], None], register: str, cpus_per_cell: int,
                gpus_per_cell: float, address: str) -> None:
    import ray

    nodes = stage_graph(cells)
    progress = Progress(len(cells), 1, report)
    for c in cells:
        if not c.todo:
            progress.start()
            progress.finish(f"{c.label} (already done)")
    if not nodes:
        return
    env = {k: os.environ[k] for k in _WORKER_ENV if k in os.environ}
    # workers import this very checkout (a worktree, say), not whatever copy the interpreter would find first
    here = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join([here, *filter(None, [os.environ.get("PYTHONPATH")])])
    started_here = not ray.is_initialized()
    if started_here:
        start_ray(address, env)
    try:
        _submit(nodes, [c for c in cells if c.todo], progress, report, register, cpus_per_cell, gpus_per_cell)
    finally:
        if started_here:
            ray.shutdown()


def _submit(nodes: dict[Path, StageNode], pending_cells: list[Cell], progress: Progress,
            report: Callable[[str], None], register: str, cpus_per_cell: int, gpus_per_cell: float) -> None:
    """Every missing stage as a Ray task, submitted as soon as the stages it needs are built, so independent
    stages (two seeds' IDMs, one cell's training beside another's phase 1) run side by side. A cell is finished
    when its last stage is; its line carries no ETA (cells finish in bursts at the end here: the stage line's ETA
    is the one that holds)."""
    import ray

    total_cpus = int(ray.cluster_resources().get("CPU", 1))
    progress.parallel = max(1, total_cpus // cpus_per_cell)
    task = ray.remote(_build_stage).options(num_cpus=cpus_per_cell, num_gpus=gpus_per_cell, max_retries=3,
                                            retry_exceptions=False)
    outputs = str(pending_cells[0].planned[-1].out_dir.parents[1])
    stages = StageProgress([n.stage.rule.name for n in nodes.values()], progress.parallel, report,
                           built_seconds(pending_cells))
    eta = stages.eta()
    report(f"grid: {len(pending_cells)} cells, {len(nodes)} stages to build on Ray ({total_cpus} CPUs, "
           f"{cpus_per_cell} per stage)" + (f", ETA {_clock(eta)} from the stages already built" if eta else ""))
    progress.start(len(pending_cells))
    built: set[Path] = set()
    refs: dict = {}
    left = {id(c): {p.out_dir for p in c.todo} for c in pending_cells}

    def submit_ready() -> None:  # no more at once than the cluster runs, so the order above holds
        free = progress.parallel - len(waiting)
        for node in ready_stages(nodes, built, {refs[r].stage.out_dir for r in refs})[:max(0, free)]:
            cfg = OmegaConf.to_container(node.owner.cfg, resolve=True)
            ref = task.remote(register, node.stage.rule.name, cfg, outputs, cpus_per_cell)
            refs[ref] = node
            waiting.append(ref)

    waiting: list = []
    submit_ready()
    while waiting:
        ready, waiting = ray.wait(waiting, num_returns=1)
        node = refs[ready[0]]
        seconds = ray.get(ready[0])  # a stage that failed for good raises here, with its error
        built.add(node.stage.out_dir)
        stages.built(node.stage.rule.name, node.owner.label, seconds, len(waiting))
        for cell in node.cells:
            left[id(cell)].discard(node.stage.out_dir)
            if not left[id(cell)]:
                progress.finish(cell.label)
        submit_ready()
    if len(built) < len(nodes):  # cannot happen for a DAG; a scheduling bug must not pass as a finished grid
        raise RuntimeError(f"grid stopped with {len(nodes) - len(built)} stage(s) unbuilt")


def _build_stage(register: str, target: str, cfg: dict, outputs: str, threads: int) -> float:
    """A Ray task: plan `target` afresh (what is done is skipped) and build what is missing; wall seconds."""
    import importlib

    import torch

    importlib.import_module(register)  # the stages' rules, registered in this worker
    torch.set_num_threads(threads)
    start = time.time()
    config = OmegaConf.create(cfg)
    execute(plan(target, config, Path(outputs)), config)
    return time.time() - start
