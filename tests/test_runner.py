"""The DAG runner and configuration: validation errors, hashing, skip / force / stale, dry runs."""

from __future__ import annotations

import json
import shutil

import pytest
from omegaconf import OmegaConf

from dreamfoca.configuration import CONFIG_DIR
from dreamfoca.pipeline import dag
from dreamfoca.pipeline.cli import main
from dreamfoca.pipeline.config import ConfigError, flatten, load_config, parse_cli, select


def test_unknown_key_names_the_closest_keys(capsys):
    assert main(["stage=demos", "demos.episodes_per_tsk=3"]) == 2
    err = capsys.readouterr().err
    assert "unknown config key 'demos.episodes_per_tsk'" in err and "did you mean demos.episodes_per_task" in err
    assert len(err) < 300  # the closest keys, not every valid key
    assert main(["stage=demos", "demo.tasks=all"]) == 2  # a misspelt section: the same leaf elsewhere
    assert "did you mean demos.tasks" in capsys.readouterr().err
    assert main(["stage=demos", "dry_rn=true"]) == 2  # runner flags are suggested too
    assert "did you mean dry_run" in capsys.readouterr().err


@pytest.mark.parametrize("arg,message", [
    ("demos.tasks=objekt", "demos.tasks='objekt' names unknown tasks ['objekt']; did you mean object?"),
    ("demos.episodes_per_task=-1", "demos.episodes_per_task=-1 must be a number >= 1"),
    ("sim.image_size=-4", "sim.image_size=-4 must be a multiple of 16, at least 32"),
    ("play.tasks=[play_reach_red, play_lift_purple]", "names unknown tasks ['play_lift_purple']"),
    ("synth.novel_tasks=bogus", "synth.novel_tasks='bogus' names unknown tasks ['bogus']"),
    ("synth.novel_tasks=novel_goal_blue_baskt", "did you mean novel_goal_blue_basket,"),
    ("critic.threshold=1.5", "critic.threshold=1.5 must be between 0 and 1"),
    ("foca.losses=fm+xp", "foca.losses='fm+xp' names unknown terms ['xp']"),
    ("foca.gamma=1.0", "foca.gamma=1.0 must be strictly between 0 and 1"),
    ("policy.execute=9", "policy.execute=9 must be at most policy.chunk=8"),
    ("foca.n_exp=3", "foca.n_exp=3 must be a multiple of the 2 camera views"),
    ("regime=30", "regime=30 must be one of demos.regimes [10, 40, 100]"),
    ("ablate.regimes=[10,50]", "ablate.regimes=[10, 50] must be a subset of demos.regimes"),
    ("peer.device=gpu", "peer.device='gpu' must be cpu, cuda, cuda:N or mps"),
    ("ablate.methods=[baseline,fcoa_imp]", "has unknown ['fcoa_imp'] (did you mean foca_imp?)"),
    ("annotate.prompt_variations=[{source: nope, instruction: x}]", "('nope' is not one"),
    ("worldmodel.track_guidance=0", "worldmodel.track_guidance=0 must be positive, or null"),
    ("worldmodel.precision=fp16", "worldmodel.precision='fp16' must be one of ['bf16'], or null for float32"),
    ("worldmodel.track_guidance=2", "worldmodel.track=None must be true when worldmodel.track_guidance is set"),
    ("worldmodel.track_hand=true", "worldmodel.track=None must be true when worldmodel.track_hand is"),
    ("worldmodel.track_motion=true", "worldmodel.track=None must be true when worldmodel.track_motion is"),
    ("worldmodel.track_hand_delta=true", "worldmodel.track_hand=None must be true when worldmodel.track_hand_delta is"),
    ("worldmodel.track_motion_dropout=0.3",
     "worldmodel.track_motion=None must be true when worldmodel.track_motion_dropout"),
    ("worldmodel.track_motion_dropout=1", "worldmodel.track_motion_dropout=1 must be in (0, 1), or null for none"),
    ("igm.labels=plan", "igm.labels='plan' must be chunk, state or grasp unless worldmodel.track_hand=true or "
                        "synthesize.source=oracle"),
    ("igm.labels=poses", "igm.labels='poses' must be one of ['chunk', 'state', 'grasp', 'plan']"),
    ("ablate.methods=[igm_oracle,igm_plan]", "ablate.methods has igm_plan, whose cells would run with "
                                             "igm.labels='plan' must be chunk, state or grasp unless"),
])
def test_bad_values_fail_at_load_before_anything_is_written(tmp_path, capsys, arg, message):
    """Each bad value is a one-line error (exit 2) from the config alone: not even the dry run's plan runs."""
    assert main(["stage=demos", "profile=smoke", arg, f"outputs={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []


def test_every_numeric_key_has_a_value_check():
    from dreamfoca.pipeline.checks import VALUE_CHECKS
    from dreamfoca.pipeline.config import CONFIG_DIR, flatten

    flat = flatten(OmegaConf.load(CONFIG_DIR / "default.yaml"))
    unchecked = [k for k, v in flat.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
                 and k not in VALUE_CHECKS]
    assert unchecked == []
    assert set(VALUE_CHECKS) <= set(flat)  # no check for a key that does not exist


def test_duplicate_key_help_and_print_config(tmp_path, capsys):
    assert main(["stage=demos", "demos.tasks=all", "demos.tasks=object"]) == 2
    assert "'demos.tasks' is given twice" in capsys.readouterr().err
    for flag in ("--help", "-h"):
        assert main([flag]) == 0
        out = capsys.readouterr().out
        assert out.startswith("usage: python runner.py stage=NAME") and "print_config=true" in out
        assert "\n  finetune_video " in out and "profiles: paper, quick, smoke" in out and "recipes: hand_delta" in out
    assert main(["stage=demos", "profile=smoke", "demos.episodes_per_task=4", "print_config=true",
                 f"outputs={tmp_path}"]) == 0
    out = capsys.readouterr().out
    printed = OmegaConf.create(out.split("\n", 1)[1])
    assert printed.demos.episodes_per_task == 4 and printed.eval.n_seeds == 5 and "policy" not in printed
    assert out.startswith(f"# stage demos: {tmp_path}/demos/") and not (tmp_path / "demos").exists()


def test_wrong_type_names_expected_type(capsys):
    assert main(["stage=demos", "demos.episodes_per_task=many"]) == 2
    assert "expects int" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="expects bool"):
        load_config(parse_cli(["force=maybe"]))
    with pytest.raises(ConfigError, match="must be one of"):
        load_config(parse_cli(["regime=30"]))


def test_bench_scripts_read_overrides_as_the_runner_does():
    """bench/_bench.bench_config: the parser's options first, then key=value overrides typed by the config; each
    mistake a one-line `error:` exit that names the fix."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import _bench

    cfg, pairs = _bench.bench_config(["worldmodel.finetune_steps=3000"], profile="quick", regime=10, seeds=None)
    assert pairs == {"profile": "quick", "regime": "10", "worldmodel.finetune_steps": "3000"}
    assert cfg.worldmodel.finetune_steps == 3000 and cfg.regime == 10 and cfg.demos.episodes_per_task == 50
    for argv, message in [(["worldmodel.finetune_stepz=3"], "unknown config key 'worldmodel.finetune_stepz'"),
                          (["worldmodel.finetune_steps"], "is not key=value"),
                          (["worldmodel.finetune_steps=3", "worldmodel.finetune_steps=4"], "is given twice"),
                          (["worldmodel.finetune_steps=abc"], "expects int"),
                          (["regime=5"], "regime is this script's --regime option; drop regime=5")]:
        with pytest.raises(SystemExit) as stop:
            _bench.bench_config(argv, profile="quick", regime=10)
        assert str(stop.value).startswith("error: ") and message in str(stop.value) and "\n" not in str(stop.value)


def test_unknown_stage_and_profile(capsys):
    assert main(["stage=dmeos"]) == 2
    err = capsys.readouterr().err
    assert "unknown stage 'dmeos'" in err and "valid stages:" in err and "demos" in err and "play" in err
    assert main(["stage=demos", "profile=huge"]) == 2
    assert "valid profiles: paper, quick, smoke" in capsys.readouterr().err
    assert main(["stage=demos", "recipe=hand_dleta"]) == 2
    err = capsys.readouterr().err
    assert "unknown recipe 'hand_dleta'" in err and "did you mean hand_delta" in err and "valid recipes:" in err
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


def test_a_recipe_sets_its_keys_between_the_profile_and_the_command_line():
    """recipe=hand_delta is its keys written out: the same config, so the same stage hashes as the results built
    with the keys; the command line still overrides a recipe key; a recipe with an unknown key names its file."""
    keys = {"worldmodel.base_motion_weight": "3", "worldmodel.finetune_steps": "4500", "worldmodel.track": "true",
            "worldmodel.track_play": "true", "worldmodel.track_hand": "true", "worldmodel.track_hand_delta": "true",
            "worldmodel.track_motion": "true", "worldmodel.guidance": "2", "worldmodel.track_guidance": "1.25",
            "worldmodel.sample_noise": "1", "synth.max_keyframes": "56"}
    written, _ = load_config({"profile": "quick", **keys})
    named, control = load_config({"profile": "quick", "recipe": "hand_delta"})
    assert control["recipe"] == "hand_delta"
    typed = [{k: (v, type(v)) for k, v in flatten(c).items()} for c in (named, written)]
    assert typed[0] == typed[1]  # types too: an int and a float of one value hash apart
    assert named.play.episodes_per_task == 20 and named.worldmodel.precision is None  # the profile's; left alone
    over, _ = load_config({"profile": "quick", "recipe": "hand_delta", "worldmodel.guidance": "3"})
    assert over.worldmodel.guidance == 3.0 and over.worldmodel.track
    plain, _ = load_config({"profile": "quick"})
    assert plain.worldmodel.guidance != named.worldmodel.guidance  # a recipe applies only when named


def test_a_recipe_with_an_unknown_key_names_its_file(tmp_path):
    shutil.copytree(CONFIG_DIR, tmp_path / "configs")
    (tmp_path / "configs" / "recipes" / "typo.yaml").write_text("worldmodel:\n  gudiance: 2\n")
    with pytest.raises(ConfigError, match=r"unknown config key 'worldmodel.gudiance' \(from recipe typo.yaml\)"):
        load_config({"recipe": "typo"}, config_dir=tmp_path / "configs")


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
    assert "ablate.methods=['nope'] has unknown ['nope']" in capsys.readouterr().err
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


def test_the_simulators_videos_are_keyed_without_the_video_models_sampling():
    """synthesize.source=oracle reads no sampling key: a guidance change re-keys the world model's videos alone."""
    oracle = {"synthesize.source": "oracle"}
    for args, moves in ((oracle, False), ({}, True)):
        before = _hashes(args, "synthesize")["synthesize"]
        for key, value in (("worldmodel.guidance", "3"), ("worldmodel.sample_steps", "4"),
                           ("worldmodel.composite", "0.4")):
            assert (_hashes({**args, key: value}, "synthesize")["synthesize"] != before) is moves, key
    assert _hashes({**oracle, "synth.max_keyframes": "9"}, "synthesize")["synthesize"] != \
        _hashes(oracle, "synthesize")["synthesize"]


def test_a_video_model_change_leaves_v_and_every_policy_of_it_where_they_are():
    """V and the base video model are separate stages: a base video model variant re-keys the video chain (and
    what reads its videos) but not V, the base VLA or a policy trained on real demos only."""
    for target in ("evaluate", "synthesize"):
        before, after = _hashes({}, target), _hashes({"worldmodel.pretrain_steps": "7"}, target)
        moved = {n for n in before if before[n] != after[n]}
        assert moved == (set() if target == "evaluate" else {"pretrain_video", "finetune_video", "synthesize"})
    dg, dg7 = _hashes({"evaluate.policy": "phase2"}, "evaluate"), \
        _hashes({"evaluate.policy": "phase2", "worldmodel.pretrain_steps": "7"}, "evaluate")
    assert {n for n in dg if dg[n] != dg7[n]} == {"pretrain_video", "finetune_video", "synthesize", "phase1",
                                                  "phase2", "evaluate"}
    assert "pretrain_video" not in _hashes({"evaluate.policy": "baseline"}, "evaluate")


def test_novel_tasks_re_key_the_novel_suite_evaluation_and_the_video_chain_only():
    """A target-task evaluation ignores `synth.novel_tasks` (a key only the novel suite reads): the baseline keeps
    its evaluation when novel tasks are added, a policy on the videos moves with them, and a novel-suite
    evaluation follows the list."""
    novel = {"synth.novel_tasks": "all"}
    assert _hashes({}, "evaluate") == _hashes(novel, "evaluate")
    dg, dg_novel = _hashes({"evaluate.policy": "phase2"}, "evaluate"), \
        _hashes({"evaluate.policy": "phase2", **novel}, "evaluate")
    assert {n for n in dg if dg[n] != dg_novel[n]} == {"synthesize", "phase1", "phase2", "evaluate"}
    suite = {"evaluate.suite": "novel"}
    one = _hashes({**suite, "synth.novel_tasks": "[novel_goal_blue_basket]"}, "evaluate")
    assert one["evaluate"] != _hashes({**suite, **novel}, "evaluate")["evaluate"]
    assert one["baseline"] == _hashes({}, "evaluate")["baseline"]


def test_a_null_key_hashes_like_an_absent_one():
    rule = dag.Rule("r", lambda ctx: None, keys=("seed", "train_seed"))
    without = dag.Rule("r", lambda ctx: None, keys=("seed",))
    cfg, _ = load_config({})
    assert cfg.train_seed is None
    assert dag.stage_hash(rule, cfg, {}) == dag.stage_hash(without, cfg, {})
    cfg1, _ = load_config({"train_seed": "3"})
    assert dag.stage_hash(rule, cfg1, {}) != dag.stage_hash(without, cfg1, {})


def test_sampling_keys_alone_leave_finetune_videos_training_hash():
    """finetune_video's measure keys re-key its dir but not what it trains; a training key re-keys both."""
    rule = dag.get_rule("finetune_video")
    cfg, _ = load_config({})
    up = {"pretrain": "a", "pretrain_video": "b", "demos": "c", "annotate": "d"}
    sampled, _ = load_config({"worldmodel.guidance": "3", "worldmodel.eval_keyframes": "4"})
    longer, _ = load_config({"worldmodel.finetune_steps": "7"})
    assert dag.stage_hash(rule, sampled, up) != dag.stage_hash(rule, cfg, up)
    assert dag.training_hash(rule, sampled, up) == dag.training_hash(rule, cfg, up)
    assert dag.training_hash(rule, longer, up) != dag.training_hash(rule, cfg, up)
    assert dag.training_hash(rule, cfg, {**up, "demos": "e"}) != dag.training_hash(rule, cfg, up)
    assert dag.training_hash(dag.get_rule("pretrain"), cfg, {}) is None  # a rule without measure keys
    with pytest.raises(ValueError, match=r"measure_keys \['guidance'\] are not among its keys"):
        dag.register(dag.Rule("r", lambda ctx: None, keys=("seed",), measure_keys=("guidance",)))


def test_train_seed_must_be_an_integer(capsys):
    assert main(["stage=baseline", "train_seed=abc", "dry_run=true"]) == 2
    assert "train_seed='abc' must be a non-negative integer, or null" in capsys.readouterr().err
