"""The config hash: one declaration (``DECISIVE_KEYS``) says which settings decide an episode's outcome."""

from __future__ import annotations

import copy

from simpler_scale.evaluation.config import DECISIVE_KEYS, METHOD_SECTIONS, RunConfig, build_config, config_hash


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
