"""IDM labelling, the IGM branch and the ablation grid on the smoke profile."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dreamfoca.idm.label import LabellingError, label_video
from dreamfoca.idm.model import IDMConfig, InverseDynamics
from dreamfoca.pipeline.cli import main


class WindowIndexIDM(InverseDynamics):
    """Predicts, for the window starting at keyframe j, the constant action (j, 10j, -j, 1): a known answer."""

    def predict(self, pair, steps=10, generator=None):
        j = torch.arange(len(pair), dtype=torch.float32)
        row = torch.stack([j, 10 * j, -j, torch.ones_like(j)], dim=1)
        return row[:, None].expand(-1, self.cfg.horizon, -1).clone()

    def predict_state(self, pair):
        return torch.arange(len(pair), dtype=torch.float32)[:, None].expand(-1, 4).clone()


def test_sliding_window_labels_average_the_overlapping_windows():
    idm = WindowIndexIDM(IDMConfig(horizon=4))
    keyframes = torch.zeros(5, 2, 32, 8, 8)
    actions, states = label_video(idm, keyframes, stride=2)
    assert actions.shape == (9, 4) and states.shape == (9, 4)
    # control step c is covered by windows j with 2j <= c < 2j + 4 (and j < 5): the mean of those j
    for c in range(8):
        covering = [j for j in range(5) if 2 * j <= c < 2 * j + 4]
        assert actions[c, 0] == pytest.approx(np.mean(covering))
        assert actions[c, 1] == pytest.approx(10 * np.mean(covering))
    assert np.array_equal(actions[8], actions[7])  # the last frame repeats the previous action
    assert states[:, 0].tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4]  # held between keyframes


def test_labelling_rejects_a_horizon_between_keyframes():
    with pytest.raises(LabellingError, match="multiple of the video stride"):
        label_video(InverseDynamics(IDMConfig(horizon=5)), torch.zeros(4, 2, 32, 8, 8), stride=2)


def test_idm_learns_actions_from_frame_pairs():
    """Regression IDM on a toy world where the future feature is the present plus the summed actions."""
    torch.manual_seed(0)
    idm = InverseDynamics(IDMConfig(horizon=2, hidden=32, heads=2, layers=1))
    opt = torch.optim.Adam(idm.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)

    def sample(n):
        x0 = torch.randn(n, 2, 32, 8, 8, generator=g)
        a = torch.rand(n, 2, 4, generator=g) * 2 - 1
        x1 = x0.clone()
        x1[:, :, :4] += a.sum(1)[:, None, :, None, None]
        return torch.stack([x0, x1], 1), a
    for _ in range(400):
        pair, a = sample(64)
        loss = idm.loss(pair, a, torch.ones(64, 2, dtype=torch.bool))
        opt.zero_grad()
        loss.backward()
        opt.step()
    pair, a = sample(256)
    err = (idm.predict(pair).sum(1) - a.sum(1)).abs().mean()
    assert float(err) < 0.25 * float(a.sum(1).abs().mean())


def _done(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if (p / "done.json").exists())


def test_smoke_ablation_report_traces_every_number_to_a_cell(smoke_synth):
    outputs = smoke_synth
    assert main(["stage=ablate", "profile=smoke", f"outputs={outputs}"]) == 0
    (ab,) = _done(outputs / "ablate")
    with open(ab / "results.csv") as f:
        rows = list(csv.DictReader(f))
    methods = {"baseline", "igm", "foca_imp", "foca_dg", "foca_full"}
    assert {r["method"] for r in rows} == methods
    assert len(rows) == 5 * 10  # five methods x ten tasks, one regime, one seed
    cells = json.loads((ab / "cells.json").read_text())
    assert len(cells) == 5
    for r in rows:
        ev = json.loads((Path(r["evaluate_dir"]) / "metrics.json").read_text())
        task = ev["per_task"][r["task"]]
        assert int(r["successes"]) == task["successes"] and int(r["trials"]) == task["trials"]
        assert r["policy_dir"] == ev["policy_dir"]
    # the five methods are five different trained policies
    assert len({c["policy_dir"] for c in cells}) == 5
    report = (ab / "report.md").read_text()
    for label in ("baseline", "IGM (DreamGen)", "FOCA(Imp)", "FOCA(D.G.)", "FOCA(full)"):
        assert f"| {label} |" in report
    for c in cells:
        assert c["evaluate_dir"] in report
    # every method against the baseline on the same trials, and FOCA(D.G.) against FOCA(Imp)
    paired = [ln for ln in report.split("## Paired differences")[1].split("\n## ")[0].splitlines()
              if ln.startswith("| ") and "verdict" not in ln]
    assert [ln.split(" | ")[:2] for ln in paired] == [
        ["| IGM (DreamGen)", "baseline"], ["| FOCA(Imp)", "baseline"], ["| FOCA(D.G.)", "baseline"],
        ["| FOCA(full)", "baseline"], ["| FOCA(D.G.)", "FOCA(Imp)"]]
    assert all(any(v in ln for v in ("better", "worse", "not separated")) and "| 50 |" in ln for ln in paired)
    # compute: each cell lists the stages it planned with the seconds their done.json recorded; the total counts
    # every distinct stage dir once (shared upstream stages are not double-counted)
    for c in cells:
        assert c["stages"][-1]["dir"] == c["evaluate_dir"] and c["stages"][-1]["stage"] == "evaluate"
        for st in c["stages"]:
            assert st["seconds"] == json.loads((Path(st["dir"]) / "done.json").read_text())["seconds"] > 0
    distinct = {st["dir"]: st["seconds"] for c in cells for st in c["stages"]}
    assert len(distinct) < sum(len(c["stages"]) for c in cells)
    assert f"total from nothing: {sum(distinct.values()) / 60:.1f} min." in report
    assert (ab / "success_by_method.png").stat().st_size > 0 and (ab / "per_task_regime100.png").exists()
    igm = json.loads((Path([c for c in cells if c["method"] == "igm"][0]["policy_dir"]) / "metrics.json").read_text())
    assert igm["pseudo_episodes"] > 0 and igm["synthetic_fraction"] == 0.5
    idm = json.loads((_done(outputs / "idm")[0] / "metrics.json").read_text())
    for split in ("heldout_real", "heldout_reconstructed"):
        assert np.isfinite(idm[split]["mae_xyz"]) and idm[split]["magnitude_ratio_xyz"] >= 0
    # rerunning the grid reuses every cell: every stage of every cell is planned as done
    assert main(["stage=ablate", "profile=smoke", f"outputs={outputs}", "force=true"]) == 0
    cell_lines = [ln for ln in (ab / "log.txt").read_text().splitlines() if " cell " in ln]
    assert len(cell_lines) == 5
    assert all("=missing" not in ln and "=stale" not in ln and "evaluate=done" in ln for ln in cell_lines)


def test_ablate_dry_run_lists_cells_and_seeds_share_the_upstream(smoke_synth, capfd):
    assert main(["stage=ablate", "profile=smoke", f"outputs={smoke_synth}"]) == 0  # seed 0's grid (cached)
    capfd.readouterr()
    assert main(["stage=ablate", "profile=smoke", "seeds=2", "dry_run=true", f"outputs={smoke_synth}"]) == 0
    lines = [ln for ln in capfd.readouterr().out.splitlines() if ln.startswith("cell ")]
    assert len(lines) == 10
    seed1 = [ln for ln in lines if " seed 1:" in ln]
    assert len(seed1) == 5
    for ln in seed1:
        for shared in ("pretrain=done", "demos=done", "pretrain_policy=done"):
            assert shared in ln, ln
        assert "evaluate=missing" in ln
    assert "synthesize=done" in next(ln for ln in seed1 if ln.startswith("cell foca_dg"))
    assert "idm=missing" in next(ln for ln in seed1 if ln.startswith("cell igm"))
