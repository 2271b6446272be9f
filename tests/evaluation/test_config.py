"""The config hash: one declaration (``DECISIVE_KEYS``) says which settings decide an episode's outcome."""

from __future__ import annotations

import copy

import pytest
import yaml

from simpler_scale.evaluation.config import (
    DECISIVE_KEYS,
    METHOD_SECTIONS,
    ConfigError,
    RunConfig,
    _config_file,
    build_config,
    config_hash,
    core_defaults,
)


def _hash(config: dict) -> str:
    return config_hash(config, config["method"], config["checkpoint"])


def test_every_field_is_decisive_or_execution_and_the_hash_covers_exactly_the_decisive_ones():
    base = build_config("spatialvla", settings={"checkpoint": "tiny", "method": "scale"})
    assert len(set(DECISIVE_KEYS)) == len(DECISIVE_KEYS) and set(DECISIVE_KEYS) <= set(RunConfig.model_fields)
    replaced = {"method": "greedy", "env": {**base["env"], "sim_backend": "gpu"}}
    for key in RunConfig.model_fields:
        if key in METHOD_SECTIONS:
            continue
        changed = {**base, key: replaced.get(key, f"another {key}")}
        assert (_hash(changed) != _hash(base)) == (key in DECISIVE_KEYS), key
    for section, method, path in [("decoding", "scale", ("eps",)), ("scale", "scale", ("T0",)),
                                  ("methods", "topk", ("topk", "k"))]:
        config = {**base, "method": method}
        changed = copy.deepcopy(config)
        parent = changed[section]
        for part in path[:-1]:
            parent = parent[part]
        parent[path[-1]] = 0.125
        assert _hash(changed) != _hash(config), (section, path)


def test_shorter_episodes_are_another_run_and_full_ones_hash_as_before_the_setting_existed():
    """``env.max_steps`` decides the outcome; at null (SIMPLER's limits) it is left out of the hash, so a folder made
    before the setting existed still resumes."""
    base = build_config("spatialvla", settings={"checkpoint": "tiny"})
    assert base["env"]["max_steps"] is None
    older = {**base, "env": {k: v for k, v in base["env"].items() if k != "max_steps"}}
    assert _hash(older) == _hash(base)
    assert _hash(build_config("spatialvla", overrides=["env.max_steps=20"], settings={"checkpoint": "tiny"})) != _hash(base)


@pytest.mark.parametrize(("policy", "method", "expected"), [
    ("spatialvla", "scale", "a3b23b957a43"), ("spatialvla", "topk", "1454a5a566c1"),
    ("pi0fast", "scale", "25660f78b149"), ("scripted", "greedy", "ef02009b465d")])
def test_the_hash_of_a_shipped_configuration_stays_what_it_was(policy, method, expected):
    """Pinned from before the method defaults moved from the YAMLs into the core: the folders of older runs resume."""
    checkpoint = {"checkpoint": "tiny"} if policy == "pi0fast" else {}  # pi0fast has no default to hash
    config = build_config(policy, settings={"method": method, **checkpoint})
    assert config_hash(config, method, config["checkpoint"]) == expected


def test_each_method_default_is_written_once_and_a_backbone_yaml_repeats_only_what_differs():
    core = core_defaults()
    assert core["scale"] == {"T0": 0.3, "alpha": 0.8, "kappa": 2.0, "sensitivity": 0.3}
    assert core["decoding"] == {"sampled_positions": None, "eps": 1e-12}
    assert core["methods"] == {"sampling": {"temperature": 1.0}, "topk": {"k": 40, "temperature": 0.7},
                               "topp": {"p": 0.9, "temperature": 1.0}}
    assert not set(METHOD_SECTIONS) & set(yaml.safe_load(_config_file("defaults.yaml").read_text()))
    for policy in ("spatialvla", "pi0fast", "openvla"):
        shipped = yaml.safe_load(_config_file(f"{policy}.yaml").read_text())
        for section in set(METHOD_SECTIONS) & set(shipped):
            for key, value in shipped[section].items():
                assert value != core[section][key], f"{policy}.yaml repeats the core's {section}.{key}"
    resolved = build_config("pi0fast", settings={"checkpoint": "tiny"})
    assert resolved["scale"] == {**core["scale"], "alpha": 0.66} and resolved["methods"] == core["methods"]
    assert resolved["decoding"] == {"sampled_positions": 5, "eps": 1e-12}


def test_the_scripted_yaml_holds_only_what_the_expert_reads_and_it_runs_greedy_only():
    shipped = yaml.safe_load(_config_file("scripted.yaml").read_text())
    assert shipped == {"policy": "scripted", "checkpoint": "privileged"}
    config = build_config("scripted")
    assert config["largest_vocab_slice"] is None and config["method"] == "greedy"
    assert {section: config[section] for section in METHOD_SECTIONS} == core_defaults()
    with pytest.raises(ConfigError, match=r"'scripted' emits no tokens .* use --method greedy"):
        build_config("scripted", settings={"method": "scale"})
