"""Executors: one builder per stage dir across processes, grid progress, and the ablation on a Ray cluster."""

from __future__ import annotations

import csv
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dreamfoca.pipeline.cli import main, stage_dir
from dreamfoca.pipeline.config import load_config
from dreamfoca.pipeline.dag import build_seconds, stage_lock
from dreamfoca.pipeline.executor import Cell, Progress, StageProgress, built_seconds, ready_stages, stage_graph

GRID = ["stage=ablate", "profile=smoke", "ablate.methods=[baseline,foca_imp,foca_full]"]


def test_a_stage_dir_has_one_builder_and_a_dead_builders_lock_is_free(tmp_path):
    out = tmp_path / "outputs" / "baseline" / "abc123"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from pathlib import Path; from dreamfoca.pipeline.dag import stage_lock\n"
        f"with stage_lock(Path({str(out)!r})):\n    print('held', flush=True); time.sleep(600)")],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    from filelock import FileLock, Timeout

    lock = FileLock(str(tmp_path / "outputs" / "_locks" / "baseline-abc123.lock"))
    with pytest.raises(Timeout):
        lock.acquire(timeout=0.5)  # another process is building it
    holder.send_signal(signal.SIGKILL)  # the builder dies without releasing
    holder.wait()
    start = time.time()
    with stage_lock(out):
        assert time.time() - start < 5  # the kernel dropped the dead holder's lock


def test_grid_progress_counts_cells_and_estimates_the_rest():
    lines = []
    p = Progress(total=5, parallel=2, report=lines.append)
    p.start(5)  # all five submitted, two run at a time
    p.finish("a", 60.0)
    assert "cells done 1 / running 2 / left 2 of 5" in lines[-1]
    assert "ETA 2m00s" in lines[-1]  # 4 cells left at 60 s each, 2 at a time
    p.finish("b", 120.0)
    assert "cells done 2 / running 2 / left 1 of 5" in lines[-1] and "ETA 2m15s" in lines[-1]
    p.finish("c", 90.0)
    p.finish("d", 90.0)
    assert "cells done 4 / running 1 / left 0 of 5" in lines[-1] and "ETA 1m30s" in lines[-1]  # one left, alone


def test_stage_progress_estimates_each_stage_left_from_the_built_ones_of_its_kind():
    lines = []
    p = StageProgress(["idm", "idm", "policy", "policy", "policy", "evaluate"], parallel=2, report=lines.append)
    assert p.eta() is None  # nothing built: no estimate
    p.built("idm", "igm 0", 100.0, running=2)
    # left: idm 100 + 3 policies and an evaluate at the only mean there is (100 s) = 500 s over 2 slots
    assert "stages built 1 / running 2 / left 3 of 6, ETA 4m10s" in lines[-1]
    p.built("policy", "baseline 0", 400.0, running=2)
    # left: idm 100 + 2 policies at 400 + evaluate at the mean of all (250) = 1150 s over 2 slots
    assert "built policy of baseline 0 in 6m40s" in lines[-1] and "ETA 9m35s" in lines[-1]
    for kind in ("idm", "policy", "policy"):
        p.built(kind, "x", 300.0, running=1)
    # the evaluate at the mean of all five built (280 s), on its own
    assert "stages built 5 / running 1 / left 0 of 6" in lines[-1] and "ETA 4m40s" in lines[-1]
    p.built("evaluate", "x", 60.0, running=0)
    assert lines[-1].endswith("left 0 of 6")  # done: no ETA
    # a rerun of the grid: what an earlier run built gives each kind's estimate before anything is built now
    p = StageProgress(["idm", "policy", "evaluate"], parallel=1, report=lines.append,
                      prior={"idm": [2400.0], "policy": [500.0, 700.0]})
    assert p.eta() == 2400 + 600 + 1200  # the evaluate at the mean of the three earlier stages
    p.built("idm", "igm 1", 2000.0, running=0)
    assert "ETA 33m20s" in lines[-1]  # a policy at 600 s + the evaluate at the mean of all four (1400 s)


def test_a_resumed_stage_counts_the_seconds_of_its_interrupted_attempts(tmp_path):
    """A stage killed twice and then finished: each interrupted attempt counts from its start line to its last
    log line, the finishing one with done.json's seconds; lines of other stages' format are ignored."""
    out = tmp_path / "evaluate" / "abc123"
    out.mkdir(parents=True)
    (out / "log.txt").write_text(
        "2026-12-15 10:00:00,000 INFO start evaluate abc123\n"
        "2026-12-15 10:01:40,500 INFO evaluate: 50/500 trials\n"       # killed after this line: 100.5 s
        "2026-12-15 11:00:00,000 INFO start evaluate abc123\n"
        "2026-12-15 11:00:20,000 INFO evaluate: start 50/500 trials\n"  # not a start line: 20 s
        "a traceback line without a stamp\n"
        "2026-12-15 12:00:00,000 INFO start evaluate abc123\n")
    (out / "done.json").write_text('{"seconds": 300.0}')
    assert build_seconds(out) == 420.5
    (out / "log.txt").write_text("2026-12-15 12:00:00,000 INFO start evaluate abc123\n")
    assert build_seconds(out) == 300.0  # built in one go: done.json's seconds


def test_the_ray_grid_builds_each_missing_stage_once_when_its_needs_are_built(tmp_path):
    """The grid's stage graph for two seeds of baseline, IGM and FOCA(D.G.) from nothing: shared upstream stages
    are one node listing every cell that plans them, a node needs exactly the missing stages its rule reads, and
    one training seed's stages all go before the next seed's, and within a seed the ready stage with the most
    stages waiting on it goes first (IDM and phase 1 before a cell's own training)."""
    from stages.ablate import grid

    cfg, _ = load_config({"profile": "smoke", "seeds": "2", "ablate.methods": "[baseline,igm,foca_dg]"})
    cells = [Cell(f"{m} {seed}", planned[-1].rule.name, c, planned, round=seed)
             for m, _, seed, _, c, planned in grid(cfg, tmp_path)]
    nodes = stage_graph(cells)
    planned_dirs = [p.out_dir for c in cells for p in c.planned]
    assert sorted(nodes) == sorted(set(planned_dirs))  # nothing is built yet: every planned dir, once
    assert built_seconds(cells) == {}  # and no earlier run's times to estimate from
    demos = next(n for n in nodes.values() if n.stage.rule.name == "demos")
    assert len(demos.cells) == 6 and demos.owner is cells[0]  # every cell needs the demos; the first one builds
    idms = [n for n in nodes.values() if n.stage.rule.name == "idm"]
    assert len(idms) == 2 and all(len(n.cells) == 1 for n in idms)  # one IDM per training seed, for IGM only
    for node in nodes.values():
        dirs = {p.rule.name: p.out_dir for p in node.owner.planned}
        assert node.needs == {dirs[n] for n in node.stage.rule.needs_for(node.owner.cfg)}
    built: set = set()
    order = []
    while len(built) < len(nodes):  # build in the order the scheduler picks, one at a time
        ready = ready_stages(nodes, built, built)
        assert ready, "a DAG always has a ready stage"
        assert all(n.needs <= built for n in ready)
        order.append(ready[0].stage.out_dir)
        built.add(ready[0].stage.out_dir)
    names = [nodes[d].stage.rule.name for d in order]
    assert names.index("idm") < names.index("baseline") and names.index("phase1") < names.index("baseline")
    assert names[-1] == "evaluate"
    rounds = [min(c.round for c in nodes[d].cells) for d in order]
    assert rounds == sorted(rounds) and rounds.count(0) > rounds.count(1) > 0  # seed 0's table (and upstream) first
    assert order.index(idms[1].stage.out_dir) > max(k for k, r in enumerate(rounds) if r == 0)


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def _cells_removed(src: Path, dst: Path) -> Path:
    """A copy of an outputs tree without the grid cells' own stages (the shared upstream stays built)."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("_locks"))
    for stage in ("baseline", "foca", "evaluate", "ablate"):
        shutil.rmtree(dst / stage, ignore_errors=True)
    return dst


def _descends_from_us(proc) -> bool:
    import psutil

    try:
        return any(p.pid == os.getpid() for p in proc.parents())
    except psutil.NoSuchProcess:
        return False


def test_ray_grid_equals_the_local_one_and_survives_a_killed_worker(smoke_synth, tmp_path, monkeypatch):
    """A local 2-CPU Ray cluster runs three cells of the smoke grid (shared stages reused, the cells' own stages
    rebuilt) while one worker is killed mid-training: Ray retries the cell, training resumes from its state,
    and results.csv equals the local executor's at the same torch thread count, every stage dir done."""
    ray = pytest.importorskip("ray")
    local = _cells_removed(smoke_synth, tmp_path / "local")
    assert main([*GRID, "threads=1", f"outputs={local}"]) == 0  # the local executor, one thread like a Ray cell
    reference = _rows(stage_dir(GRID, "ablate", local) / "results.csv")
    outputs = _cells_removed(smoke_synth, tmp_path / "ray")
    killed: list[int] = []
    stop = threading.Event()

    def kill_one_worker_mid_training() -> None:
        import psutil

        while not stop.is_set() and not killed:
            if any(outputs.glob("*/*/train_state.pt")):
                for proc in psutil.process_iter(["pid", "cmdline"]):
                    # a worker of this test's own cluster (under this process), never another Ray on the machine
                    if "_build_stage" in " ".join(proc.info["cmdline"] or []) and _descends_from_us(proc):
                        os.kill(proc.info["pid"], signal.SIGKILL)
                        killed.append(proc.info["pid"])
                        break
            time.sleep(0.01)

    from dreamfoca.pipeline.executor import start_ray

    # the executor's own cluster, at the driver's niceness: Ray's default of 15 starves it on a busy machine
    monkeypatch.delenv("RAY_worker_niceness", raising=False)
    start_ray("", {}, num_cpus=2)
    watcher = threading.Thread(target=kill_one_worker_mid_training, daemon=True)
    watcher.start()
    try:
        # checkpoint every step (a runtime key): the kill finds a resume state, whenever it lands
        assert main([*GRID, "ablate.executor=ray", "ablate.cpus_per_cell=1", "policy.checkpoint_every=1",
                     f"outputs={outputs}"]) == 0
    finally:
        stop.set()
        ray.shutdown()
    assert killed, "no worker was caught mid-training"
    ablate = stage_dir([*GRID, "policy.checkpoint_every=1"], "ablate", outputs)  # ablate hashes every section
    got = _rows(ablate / "results.csv")
    assert got == reference
    for d in [p for stage in ("baseline", "foca", "evaluate") for p in (outputs / stage).iterdir()]:
        assert (d / "done.json").exists() and not (d / "train_state.pt").exists(), d
    log = (ablate / "log.txt").read_text()
    assert "3 cells, " in log and "stages to build on Ray" in log and "cells done 3 / running 0 / left 0 of 3" in log
    assert "ETA" in log.split("stages to build on Ray")[1].splitlines()[0]  # from the shared stages built before
    assert re.search(r"stages built (\d+) / running 0 / left 0 of \1\n", log)  # the last stage's line
    assert not re.search(r"finished; cells done .*ETA", log)  # cells finish in bursts here: only stages estimate


def test_a_ray_cluster_started_here_runs_its_workers_at_the_drivers_priority(monkeypatch):
    """Ray starts workers at niceness 15 by default, which starves a grid beside any other process; the
    cluster the executor starts on this machine runs them at the driver's niceness instead."""
    ray = pytest.importorskip("ray")
    from dreamfoca.pipeline.executor import start_ray

    monkeypatch.delenv("RAY_worker_niceness", raising=False)
    start_ray("", {})
    try:
        # a lambda travels by value: the workers cannot import this test module
        niceness = ray.remote(lambda: os.nice(0)).options(num_cpus=0)
        assert ray.get(niceness.remote()) == os.nice(0)
    finally:
        ray.shutdown()
