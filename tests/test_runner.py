"""The DAG runner and configuration: validation errors, hashing, skip / force / stale, dry runs."""

from __future__ import annotations

import json

import pytest
from omegaconf import OmegaConf

from dreamfoca.pipeline import dag
from dreamfoca.pipeline.cli import main
from dreamfoca.pipeline.config import ConfigError, load_config, parse_cli, select


def test_unknown_key_lists_valid_keys(capsys):
    assert main(["stage=demos", "demos.episodes_per_tsk=3"]) == 2
    err = capsys.readouterr().err
    assert "unknown config key 'demos.episodes_per_tsk'" in err and "demos.episodes_per_task" in err


def test_wrong_type_names_expected_type(capsys):
    assert main(["stage=demos", "demos.episodes_per_task=many"]) == 2
    assert "expects int" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="expects bool"):
        load_config(parse_cli(["force=maybe"]))
    with pytest.raises(ConfigError, match="must be one of"):
        load_config(parse_cli(["regime=30"]))


def test_unknown_stage_and_profile(capsys):
    assert main(["stage=dmeos"]) == 2
    err = capsys.readouterr().err
    assert "unknown stage 'dmeos'" in err and "valid stages:" in err and "demos" in err and "play" in err
    assert main(["stage=demos", "profile=huge"]) == 2
    assert "valid profiles: paper, quick, smoke" in capsys.readouterr().err
    assert main(["stage"]) == 2


def test_overlapping_seed_ranges_are_refused():
    with pytest.raises(ConfigError, match="seed ranges overlap"):
        load_config(parse_cli(["eval.seed_start=10"]))


def test_profile_and_override_precedence():
    args = ["profile=quick", "demos.episodes_per_task=7", "demos.tasks=[object_red_plate]"]
    cfg, control = load_config(parse_cli(args))
    assert cfg.demos.episodes_per_task == 7 and list(cfg.demos.tasks) == ["object_red_plate"]
    assert cfg.play.episodes_per_task == 20  # from quick.yaml
    assert control["profile"] == "quick"


def test_stage_config_view_refuses_undeclared_keys():
    cfg, _ = load_config({})
    view = select(cfg, ["demos.episodes_per_task"])
    assert view.demos.episodes_per_task == cfg.demos.episodes_per_task
    with pytest.raises(Exception):  # noqa: B017 - OmegaConf raises its own key error type
        _ = view.play


def test_list_and_dry_run(tmp_path, capsys):
    assert main(["list=true"]) == 0
    out = capsys.readouterr().out
    assert "demos:" in out and "demos.episodes_per_task" in out and "play:" in out
    assert main(["stage=demos", "dry_run=true", f"outputs={tmp_path}"]) == 0
    assert "missing  demos" in capsys.readouterr().out
    assert not (tmp_path / "demos").exists()
    # ablate's dry run plans its cells too, so a bad method name is caught before anything runs
    assert main(["stage=ablate", "profile=smoke", "ablate.methods=[nope]", "dry_run=true", f"outputs={tmp_path}"]) == 2
    assert "ablate.methods has unknown ['nope']" in capsys.readouterr().err
    assert main(["stage=ablate", "profile=smoke", "dry_run=true", f"outputs={tmp_path}"]) == 0
    assert capsys.readouterr().out.count("\ncell ") == 5 and not (tmp_path / "ablate").exists()


@pytest.fixture
def toy_rules(monkeypatch):
    """Two real rules over the real DAG machinery: `up` writes a number, `down` doubles it."""
    calls: list[str] = []

    def run_up(ctx):
        calls.append("up")
        (ctx.out_dir / "value.txt").write_text(str(ctx.cfg.seed))

    def run_down(ctx):
        calls.append("down")
        v = int((ctx.inputs["up"] / "value.txt").read_text())
        (ctx.out_dir / "double.txt").write_text(str(2 * v))

    rules = {"up": dag.Rule("up", run_up, keys=("seed",), outputs=("value.txt",)),
             "down": dag.Rule("down", run_down, needs=("up",), keys=("sim.image_size",), outputs=("double.txt",))}
    monkeypatch.setattr(dag, "RULES", rules)
    return calls


def test_dag_runs_upstream_skips_done_and_reruns_on_change(tmp_path, toy_rules):
    cfg, _ = load_config({"seed": "21"})
    planned = dag.plan("down", cfg, tmp_path)
    assert [(p.rule.name, p.status) for p in planned] == [("up", "missing"), ("down", "missing")]
    dag.execute(planned, cfg)
    assert toy_rules == ["up", "down"]
    down_dir = planned[1].out_dir
    assert (down_dir / "double.txt").read_text() == "42"
    done = json.loads((down_dir / "done.json").read_text())
    assert done["config"] == {"sim": {"image_size": 64}} and done["upstream"]["up"] == str(planned[0].out_dir)

    again = dag.plan("down", cfg, tmp_path)
    assert [p.status for p in again] == ["done", "done"]
    dag.execute(again, cfg)
    assert toy_rules == ["up", "down"]  # nothing reran

    # a key read upstream changes both hashes; a key nobody reads changes none
    cfg2, _ = load_config({"seed": "5"})
    changed = dag.plan("down", cfg2, tmp_path)
    assert changed[0].hash != planned[0].hash and changed[1].hash != planned[1].hash
    cfg3, _ = load_config({"seed": "21", "play.seed_start": "700000"})
    assert [p.hash for p in dag.plan("down", cfg3, tmp_path)] == [p.hash for p in planned]

    forced = dag.plan("down", cfg, tmp_path, force=True)
    assert [p.status for p in forced] == ["done", "forced"]
    dag.execute(forced, cfg)
    assert toy_rules == ["up", "down", "down"]

    (planned[0].out_dir / "value.txt").unlink()  # an output vanished: the stage is stale, not done
    stale = dag.plan("down", cfg, tmp_path)
    assert stale[0].status == "stale"


def test_stage_that_misses_an_output_is_not_marked_done(tmp_path, monkeypatch):
    def run_bad(ctx):
        (ctx.out_dir / "a.txt").write_text("only a")

    monkeypatch.setattr(dag, "RULES", {"bad": dag.Rule("bad", run_bad, outputs=("a.txt", "b.txt"))})
    cfg = OmegaConf.create({})
    planned = dag.plan("bad", cfg, tmp_path)
    with pytest.raises(RuntimeError, match="without writing"):
        dag.execute(planned, cfg)
    assert not (planned[0].out_dir / "done.json").exists()


def test_idm_heldout_episodes_count_in_the_heldout_seed_range():
    """The IDM's held-out episodes share worldmodel.heldout_seed_start: their count must be checked too."""
    load_config(parse_cli(["worldmodel.heldout_seed_start=999990", "idm.heldout_per_task=2"]))
    with pytest.raises(ConfigError, match="worldmodel.heldout"):
        load_config(parse_cli(["worldmodel.heldout_seed_start=999990", "idm.heldout_per_task=20"]))


def _hashes(args: dict[str, str], target: str) -> dict[str, str]:
    import stages  # noqa: F401  (registers the real rules)

    cfg, _ = load_config({"profile": "quick", **args})
    return {p.rule.name: p.hash for p in dag.plan(target, cfg, dag.REPO_ROOT / "unused-outputs")}


def test_train_seed_varies_the_training_stages_and_shares_every_upstream():
    """ablate's seeds are training seeds: data, V, the base policy and the video model are built once."""
    null, one = _hashes({}, "evaluate"), _hashes({"train_seed": "1"}, "evaluate")
    assert {n for n in null if null[n] != one[n]} == {"baseline", "evaluate"}
    dg_null = _hashes({"evaluate.policy": "phase2"}, "evaluate")
    dg_one = _hashes({"evaluate.policy": "phase2", "train_seed": "1"}, "evaluate")
    assert {n for n in dg_null if dg_null[n] != dg_one[n]} == {"phase1", "phase2", "evaluate"}
    igm_null, igm_one = _hashes({"evaluate.policy": "igm"}, "evaluate"), \
        _hashes({"evaluate.policy": "igm", "train_seed": "1"}, "evaluate")
    assert {n for n in igm_null if igm_null[n] != igm_one[n]} == {"idm", "igm", "evaluate"}
    # the global seed still re-seeds everything, data included
    glob = _hashes({"seed": "1"}, "evaluate")
    assert glob["demos"] != null["demos"] and glob["pretrain"] != null["pretrain"]


def test_a_null_key_hashes_like_an_absent_one():
    rule = dag.Rule("r", lambda ctx: None, keys=("seed", "train_seed"))
    without = dag.Rule("r", lambda ctx: None, keys=("seed",))
    cfg, _ = load_config({})
    assert cfg.train_seed is None
    assert dag.stage_hash(rule, cfg, {}) == dag.stage_hash(without, cfg, {})
    cfg1, _ = load_config({"train_seed": "3"})
    assert dag.stage_hash(rule, cfg1, {}) != dag.stage_hash(without, cfg1, {})


def test_train_seed_must_be_an_integer(capsys):
    assert main(["stage=baseline", "train_seed=abc", "dry_run=true"]) == 2
    assert "train_seed='abc' must be an integer" in capsys.readouterr().err
