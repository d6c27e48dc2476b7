"""Running many planned targets (an ablation's cells): in this process, or as Ray tasks on a laptop or a cluster.

Both executors build exactly the stages the plans name, through `dag.execute`, so results and hashes do not
depend on the executor. With Ray, the stages that two or more cells share are built first, here, in DAG order;
then each cell's remaining stages run as one Ray task with `cpus_per_cell` CPUs (and torch threads) and
`gpus_per_cell` GPUs. Workers must see the same outputs directory (one machine, or a shared filesystem on a
cluster). A worker that dies mid-cell is retried by Ray; its stages resume from their checkpoints, and the
stage lock keeps any stage dir to one builder at a time.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from dreamfoca.pipeline.dag import PlannedStage, execute, plan

log = logging.getLogger("dreamfoca")
EXECUTORS = ("local", "ray")
# environment a Ray worker needs to run stages as the runner does (headless rendering, no downloads)
_WORKER_ENV = ("MUJOCO_GL", "HF_HUB_OFFLINE", "HF_HOME", "HF_LEROBOT_HOME", "PYOPENGL_PLATFORM")


@dataclass(eq=False)
class Cell:
    """One target to build: a label for progress lines, the target stage, its config, its plan."""

    label: str
    target: str
    cfg: DictConfig
    planned: list[PlannedStage]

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


def shared_stages(cells: list[Cell]) -> dict[Path, Cell]:
    """The missing stages that two or more cells plan (dir -> the first cell planning it), in plan order."""
    count: dict[Path, int] = {}
    for cell in cells:
        for p in cell.todo:
            count[p.out_dir] = count.get(p.out_dir, 0) + 1
    shared: dict[Path, Cell] = {}
    for cell in cells:
        for p in cell.todo:
            if count[p.out_dir] > 1:
                shared.setdefault(p.out_dir, cell)
    return shared


def _run_on_ray(cells: list[Cell], report: Callable[[str], None], register: str, cpus_per_cell: int,
                gpus_per_cell: float, address: str) -> None:
    import ray

    shared = shared_stages(cells)
    for cell in dict.fromkeys(shared.values()):  # once, here, in DAG order, before any cell needs them
        mine = {d for d, c in shared.items() if c is cell}
        report(f"grid: {len(mine)} shared stage(s) with {cell.label}: "
               f"{', '.join(p.rule.name for p in cell.planned if p.out_dir in mine)}")
        execute(cell.planned, cell.cfg, only=mine)
    pending_cells = [c for c in cells if any(p.needs_run for p in _replan(c))]
    progress = Progress(len(cells), 1, report)
    for c in cells:
        if c not in pending_cells:
            progress.start()
            progress.finish(f"{c.label} (already done)")
    if not pending_cells:
        return
    env = {k: os.environ[k] for k in _WORKER_ENV if k in os.environ}
    # workers import this very checkout (a worktree, say), not whatever copy the interpreter would find first
    here = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join([here, *filter(None, [os.environ.get("PYTHONPATH")])])
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address or None, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": env})
    try:
        _submit(pending_cells, progress, report, register, cpus_per_cell, gpus_per_cell)
    finally:
        if started_here:
            ray.shutdown()


def _submit(pending_cells: list[Cell], progress: Progress, report: Callable[[str], None], register: str,
            cpus_per_cell: int, gpus_per_cell: float) -> None:
    """Every pending cell as a Ray task; waits for all, reporting each as it finishes."""
    import ray

    total_cpus = int(ray.cluster_resources().get("CPU", 1))
    progress.parallel = max(1, total_cpus // cpus_per_cell)
    task = ray.remote(_build_cell).options(num_cpus=cpus_per_cell, num_gpus=gpus_per_cell, max_retries=3,
                                           retry_exceptions=False)
    outputs = str(pending_cells[0].planned[-1].out_dir.parents[1])
    refs = {task.remote(register, c.target, OmegaConf.to_container(c.cfg, resolve=True), outputs, cpus_per_cell): c
            for c in pending_cells}
    progress.start(len(refs))
    report(f"grid: {len(refs)} cells on Ray ({total_cpus} CPUs, {cpus_per_cell} per cell)")
    waiting = list(refs)
    while waiting:
        ready, waiting = ray.wait(waiting, num_returns=1)
        seconds = ray.get(ready[0])  # a cell that failed for good raises here, with its stage's error
        progress.finish(refs[ready[0]].label, seconds)


def _replan(cell: Cell) -> list[PlannedStage]:
    return plan(cell.target, cell.cfg, cell.planned[-1].out_dir.parents[1])


def _build_cell(register: str, target: str, cfg: dict, outputs: str, threads: int) -> float:
    """A Ray task: plan `target` afresh (what is done is skipped) and build the rest; wall seconds."""
    import importlib

    import torch

    importlib.import_module(register)  # the stages' rules, registered in this worker
    torch.set_num_threads(threads)
    start = time.time()
    config = OmegaConf.create(cfg)
    execute(plan(target, config, Path(outputs)), config)
    return time.time() - start
