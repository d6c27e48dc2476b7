"""The layers: stages are glue that never import each other, the library never imports stages (or the runner's
pipeline package, below it), and every configurable default is written once, in configs/default.yaml."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest
import yaml

from dreamfoca.configuration import FromConfig, registered
from dreamfoca.pipeline.config import ConfigError, flatten, load_config, parse_cli

REPO = Path(__file__).resolve().parents[1]


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in a file, relative imports resolved against its package."""
    package = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            out += [(node.lineno, base)] + [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return out


def violations(root: str, forbidden, allowed=lambda path, name: False) -> list[str]:
    bad = []
    for path in sorted((REPO / root).rglob("*.py")):
        for line, name in imports(path):
            if forbidden(path, name) and not allowed(path, name):
                bad.append(f"{path.relative_to(REPO)}:{line} imports {name}")
    return bad


def _is_stage_module(path: Path, name: str) -> bool:
    own = f"stages.{path.stem}"
    return name.startswith("stages.") and not name.startswith(own) and path.name != "__init__.py"


def test_no_stage_imports_another_stage():
    assert violations("stages", _is_stage_module) == []


def test_the_library_never_imports_stages_and_only_the_pipeline_imports_itself():
    assert violations("dreamfoca", lambda p, n: n == "stages" or n.startswith("stages.")) == []
    below = violations("dreamfoca", lambda p, n: n.startswith("dreamfoca.pipeline"),
                       allowed=lambda p, n: "pipeline" in p.relative_to(REPO).parts)
    assert below == []


def test_the_checks_catch_what_they_are_for(tmp_path):
    """The walk sees plain, from- and relative imports, so the tests above can fail."""
    (tmp_path / "stages").mkdir()
    fake = tmp_path / "stages" / "a.py"
    fake.write_text("import stages.b\nfrom stages import c\nfrom .d import run\nfrom dreamfoca import x\n")
    global REPO
    saved, REPO = REPO, tmp_path
    try:
        assert violations("stages", _is_stage_module) == [
            "stages/a.py:1 imports stages.b", "stages/a.py:2 imports stages.c", "stages/a.py:3 imports stages.d",
            "stages/a.py:3 imports stages.d.run"]
    finally:
        REPO = saved


def _default_literal(cls: type) -> dict[str, object]:
    """Field name -> its literal default in the class body (what a second copy of a YAML default would be)."""
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def test_no_configurable_default_is_written_twice():
    """Every field a config reads from the YAML has no default of its own, and every key it names exists."""
    defaults = flatten(yaml.safe_load((REPO / "configs" / "default.yaml").read_text()))
    configs = registered()
    assert {c.__name__ for c in configs} >= {"PolicyConfig", "FocaConfig", "IDMConfig", "VisionConfig",
                                             "VideoModelConfig", "PeerSpec", "OpenAIConfig"}
    for cls in configs:
        mapping = cls.mapping()
        assert mapping, f"{cls.__name__} reads nothing from the config"
        unknown = [k for k in mapping.values() if k not in defaults]
        assert unknown == [], f"{cls.__name__} reads keys default.yaml lacks: {unknown}"
        twice = {f: v for f, v in _default_literal(cls).items() if f in mapping}
        assert twice == {}, f"{cls.__name__} repeats YAML defaults: {twice}"
        given = [f for f in cls.GIVEN if f in mapping]
        assert given == [], f"{cls.__name__}: {given} are both read and given"


def test_no_dataclass_in_the_library_repeats_a_yaml_default_under_its_key_name():
    """Outside the typed configs: no dataclass field named like a YAML leaf of its component carries a default
    equal to that leaf's value (a copy that would drift)."""
    defaults = flatten(yaml.safe_load((REPO / "configs" / "default.yaml").read_text()))
    by_leaf: dict[str, set] = {}
    for key, value in defaults.items():
        by_leaf.setdefault(key.rsplit(".", 1)[-1], set()).add(repr(value))
    typed = {c.__name__ for c in registered()}
    results = {"Trial.steps"}  # a trial's outcome (steps it took), not a setting
    found = []
    for path in sorted((REPO / "dreamfoca").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            decorators = [ast.unparse(d) for d in getattr(node, "decorator_list", [])]
            dataclass = any("dataclass" in d for d in decorators)
            if not (isinstance(node, ast.ClassDef) and node.name not in typed and dataclass):
                continue
            for item in node.body:
                if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name) and item.value is not None:
                    name = item.target.id
                    if isinstance(item.value, ast.Constant) and repr(item.value.value) in by_leaf.get(name, ()) \
                            and f"{node.name}.{name}" not in results:
                        found.append(f"{path.relative_to(REPO)}:{item.lineno} {node.name}.{name} = "
                                     f"{item.value.value!r}")
    assert found == []


def test_typed_configs_build_from_the_yaml_and_check_their_fields_at_load():
    from dreamfoca.policy.configuration import FocaConfig, PolicyConfig, Terms

    cfg, _ = load_config({})
    foca = FocaConfig.from_cfg(cfg)
    assert (foca.n_exp, foca.gamma, foca.k_max) == (cfg.foca.n_exp, cfg.foca.gamma, cfg.foca.k_max)
    model = PolicyConfig.for_terms(cfg, Terms.parse("fm+exp+imp"))
    assert (model.hidden, model.layers, model.channels, model.n_exp) == (
        cfg.policy.hidden, cfg.policy.layers, cfg.vision.channels, cfg.foca.n_exp)
    assert set(PolicyConfig.keys()) == {"vision.channels", "policy.chunk", "policy.hidden", "policy.heads",
                                        "policy.layers", "policy.expert_layers"}
    with pytest.raises(ConfigError, match=r"policy.hidden=130 must be divisible by policy.heads=4"):
        load_config(parse_cli(["policy.hidden=130"]))
    with pytest.raises(ConfigError, match=r"foca.exp_width=30 must be divisible by policy.heads=4"):
        load_config(parse_cli(["foca.exp_width=30"]))
    with pytest.raises(ConfigError, match=r"peer.dim_model=510 must be divisible by peer.n_heads=8"):
        load_config(parse_cli(["peer.dim_model=510"]))


def test_a_regime_missing_from_the_demo_regimes_fails_when_the_config_loads():
    with pytest.raises(ConfigError) as err:
        load_config(parse_cli(["demos.regimes=[10,40]", "regime=100"]))
    assert str(err.value) == "regime=100 must be one of demos.regimes [10, 40]"


def test_a_subset_without_a_configs_keys_is_refused_by_name():
    from dreamfoca.pipeline.config import select
    from dreamfoca.policy.configuration import FocaConfig

    cfg, _ = load_config({})
    with pytest.raises(Exception, match="foca"):
        FocaConfig.from_cfg(select(cfg, ["policy.hidden"]))
    assert issubclass(FocaConfig, FromConfig)


def test_one_training_loop_takes_every_gradient_step():
    """Only `dreamfoca/training.py` builds an optimiser or steps one: every trainer goes through `fit`."""
    steps = []
    for root in ("dreamfoca", "stages"):
        for path in sorted((REPO / root).rglob("*.py")):
            if path.name == "training.py" and path.parent.name == "dreamfoca":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                call = isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                if call and (node.func.attr in ("backward", "zero_grad")
                             or ast.unparse(node.func).startswith("torch.optim")):
                    steps.append(f"{path.relative_to(REPO)}:{node.lineno} {ast.unparse(node.func)}")
    assert steps == []
