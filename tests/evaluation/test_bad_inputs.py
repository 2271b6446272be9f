"""Every user mistake ends in exit code 2 and ONE line naming the culprit, before any env or model is built, and
leaves nothing behind that blocks the corrected command (no claimed ``config.yaml``, no file outside the folder)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from simpler_scale.run import main
from tests.conftest import shared_path


def _loader_errors_are_checkpoint_errors() -> bool:
    """Branch ``results`` makes the loaders' errors ``CheckpointError``s; until then these cases cannot pass."""
    from policies.checkpoints import CheckpointError
    from policies.pi0fast.modeling import WeightLoadError
    from policies.spatialvla.configuration import SpatialVLAConfigError

    return issubclass(WeightLoadError, CheckpointError) and issubclass(SpatialVLAConfigError, CheckpointError)


needs_checkpoint_errors = pytest.mark.skipif(not _loader_errors_are_checkpoint_errors(),
                                             reason="the loaders' errors are not CheckpointError yet (branch results)")

SCRIPTED = ["--policy", "scripted", "--tasks", "carrot", "--episodes", "0"]
SPATIALVLA = ["--policy", "spatialvla", "--tasks", "carrot", "--episodes", "0"]

# (id, command line ({tmp} is the test's folder), a YAML file's content written to {tmp}/bad.yaml, expected text)
CASES = [
    ("T0-text", [*SPATIALVLA, "--method", "scale", "--set", "scale.T0=abc"], None,
     "scale.T0 = 'abc': must be a number > 0"),
    ("T0-text-unused-by-greedy", [*SPATIALVLA, "--set", "scale.T0=abc"], None, "scale.T0 = 'abc': must be a number"),
    ("kappa-negative", [*SPATIALVLA, "--set", "scale.kappa=-2"], None, "scale.kappa = -2: must be a number >= 1"),
    ("alpha-above-1", [*SPATIALVLA, "--set", "scale.alpha=1.5"], None, "scale.alpha = 1.5: must be a number in [0, 1]"),
    ("sensitivity-negative", [*SPATIALVLA, "--set", "scale.sensitivity=-0.1"], None, "scale.sensitivity = -0.1"),
    ("topk-k-0", [*SPATIALVLA, "--set", "methods.topk.k=0"], None, "methods.topk.k = 0: must be an integer >= 1"),
    ("topp-p-0", [*SPATIALVLA, "--set", "methods.topp.p=0"], None, "methods.topp.p = 0: must be a number in (0, 1]"),
    ("temperature-0", [*SPATIALVLA, "--set", "methods.sampling.temperature=0"], None,
     "methods.sampling.temperature = 0: must be a number > 0"),
    ("eps-too-large", [*SPATIALVLA, "--set", "decoding.eps=0.01"], None, "decoding.eps = 0.01: must be < 1 / (|V| - 1)"),
    ("eps-pi0fast", ["--policy", "pi0fast", "--checkpoint", "tiny", "--set", "decoding.eps=0.001"], None,
     "(|V| = 2048)"),
    ("sampled-positions-0", [*SPATIALVLA, "--set", "decoding.sampled_positions=0"], None,
     "decoding.sampled_positions = 0: must be an integer >= 1 or null"),
    ("kappa-boolean", [*SPATIALVLA, "--set", "scale.kappa=true"], None, "scale.kappa = 'true': must be a number >= 1"),
    ("seed-negative", [*SCRIPTED, "--seeds", "-1"], None, "seeds = "),
    ("seeds-twice", [*SCRIPTED, "--seeds", "0,0"], None, "seeds = '0,0': repeats a seed"),
    ("seeds-text", [*SCRIPTED, "--seeds", "a,b"], None, "seeds = 'a,b': must be comma-separated integers"),
    ("set-seeds-text", [*SCRIPTED, "--set", "seeds=x"], None, "seeds = 'x'"),
    ("task-twice", [*SCRIPTED[:2], "--tasks", "carrot,PutCarrotOnPlateInScene-v1"], None, "names task carrot twice"),
    ("task-unknown", [*SCRIPTED[:2], "--tasks", "sponge"], None, "valid tasks: spoon (PutSpoonOnTableClothInScene-v1)"),
    ("tasks-empty", [*SCRIPTED[:2], "--tasks", ","], None, "tasks = ',': names no task"),
    ("episode-twice", [*SCRIPTED[:4], "--episodes", "1,1"], None, "episodes = '1,1': episode list '1,1' repeats an id"),
    ("episode-range-empty", [*SCRIPTED[:4], "--episodes", "3:1"], None, "episode list '3:1' selects no episodes"),
    ("episode-out-of-range", [*SCRIPTED[:4], "--episodes", "30"], None, "are outside 0..23 for task 'carrot'"),
    ("device", [*SCRIPTED, "--device", "tpu"], None, "device = 'tpu': must be cpu, cuda or cuda:N"),
    ("device-suffix", [*SCRIPTED, "--device", "cuda:1x"], None, "device = 'cuda:1x': must be cpu, cuda or cuda:N"),
    ("dtype", [*SCRIPTED, "--dtype", "fp8"], None, "dtype = 'fp8': must be float32, bfloat16, float16 or null"),
    ("batch-size-0", [*SCRIPTED, "--batch-size", "0"], None, "batch_size = '0': must be an integer >= 1"),
    ("workers-text", [*SCRIPTED, "--workers", "many"], None, "workers = 'many': must be an integer >= 1"),
    ("executor", [*SCRIPTED, "--executor", "spark"], None, "executor = 'spark': must be local or ray"),
    ("sim-backend", [*SCRIPTED, "--set", "env.sim_backend=tpu"], None, "env.sim_backend = 'tpu': must be one of cpu"),
    ("max-steps-0", [*SCRIPTED, "--set", "env.max_steps=0"], None,
     "env.max_steps = 0: must be an integer >= 1 or null"),
    ("method-unknown", [*SPATIALVLA, "--method", "beam"], None, "method = 'beam': unknown method 'beam'; choose from"),
    ("scripted-samples", [*SCRIPTED, "--method", "scale"], None, "use --method greedy"),
    ("key-unknown", [*SCRIPTED, "--set", "scale.T00=1"], None, "valid keys under scale: T0, alpha, kappa, sensitivity"),
    ("set-without-value", [*SCRIPTED, "--set", "scale"], None, "--set takes key=value"),
    ("no-policy", ["--tasks", "carrot"], None, "no policy: pass --policy"),
    ("viewer-absent", [*SCRIPTED, "--rerun-connect", "127.0.0.1:1"], None, "no Rerun viewer listens at"),
    ("viewer-address", [*SCRIPTED, "--rerun-connect", "nowhere"], None, "--rerun-connect: viewer address 'nowhere'"),
    ("checkpoint-missing", [*SPATIALVLA, "--checkpoint", "{tmp}/nonexistent"], None, "does not exist"),
    ("config-missing", [*SCRIPTED, "--config", "{tmp}/nope.yaml"], None, "nope.yaml' does not exist"),
    ("from-not-a-run", [*SCRIPTED, "--from", "{tmp}"], None, "config.yaml' does not exist"),
    ("config-T0-text", [*SPATIALVLA, "--config", "{tmp}/bad.yaml"], "scale: {T0: abc}\n", "scale.T0 = 'abc'"),
    ("config-k-fraction", [*SPATIALVLA, "--config", "{tmp}/bad.yaml"], "methods: {topk: {k: 1.5}}\n",
     "methods.topk.k = 1.5: must be an integer >= 1"),
    ("config-bad-yaml", [*SCRIPTED, "--config", "{tmp}/bad.yaml"], "scale: {T0: [\n", "is not valid YAML"),
    ("config-not-mapping", [*SCRIPTED, "--config", "{tmp}/bad.yaml"], "- 1\n- 2\n", "must hold a mapping"),
    ("config-unknown-key", [*SCRIPTED, "--config", "{tmp}/bad.yaml"], "decoding: {temperature: 1}\n",
     "unknown config key 'decoding.temperature'; valid keys under decoding: eps, sampled_positions"),
    ("config-other-policy", [*SCRIPTED, "--config", "{tmp}/bad.yaml"], "policy: spatialvla\n",
     "is for policy 'spatialvla', not 'scripted'"),
    ("config-seeds-twice", [*SCRIPTED, "--config", "{tmp}/bad.yaml"], "seeds: [1, 1]\n", "repeats a seed"),
    ("config-section-scalar", [*SCRIPTED, "--config", "{tmp}/bad.yaml"], "env: cpu\n", "'env' takes a mapping"),
    pytest.param("cuda-sim-backend", [*SCRIPTED, "--set", "env.sim_backend=gpu"], None,
                 "env.sim_backend = 'gpu': CUDA is not available", id="cuda-sim-backend",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")),
    pytest.param("cuda-device", [*SCRIPTED, "--device", "cuda"], None, "device = 'cuda': CUDA is not available",
                 id="cuda-device", marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")),
    pytest.param("checkpoint-empty-folder", [*SPATIALVLA, "--checkpoint", "{tmp}/empty"], None, "is empty",
                 id="checkpoint-empty-folder", marks=needs_checkpoint_errors),
    pytest.param("pi0fast-given-spatialvla", ["--policy", "pi0fast", "--tasks", "carrot", "--checkpoint",
                                              "{spatialvla}"], None, "use --policy spatialvla",
                 id="pi0fast-given-spatialvla", marks=needs_checkpoint_errors),
]


def _ids(case) -> str:
    return case.id if hasattr(case, "id") else case[0]


def _substitute(args: list[str], tmp: Path) -> list[str]:
    spatialvla = str(shared_path("fixtures", "spatialvla-tiny-a")) if any("{spatialvla}" in a for a in args) else ""
    return [a.replace("{tmp}", str(tmp)).replace("{spatialvla}", spatialvla) for a in args]


def assert_one_line_error(code: int, stderr: str, expected: str) -> None:
    assert code == 2, stderr
    assert "Traceback" not in stderr
    errors = [line for line in stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, stderr
    assert expected in errors[0], stderr


@pytest.mark.parametrize(("name", "args", "config_text", "expected"), CASES, ids=[_ids(c) for c in CASES])
def test_bad_input_exits_2_with_one_line_and_leaves_the_folder_usable(name, args, config_text, expected, tmp_path,
                                                                      capsys):
    (tmp_path / "empty").mkdir()
    if config_text is not None:
        (tmp_path / "bad.yaml").write_text(config_text)
    before = set(tmp_path.iterdir())
    out = tmp_path / "run"
    code = main([*_substitute(args, tmp_path), "--out", str(out), "--no-progress"])
    assert_one_line_error(code, capsys.readouterr().err, expected)
    assert set(tmp_path.iterdir()) - before <= {out}  # nothing written outside the run folder
    if out.exists():  # at most the lock and the log: the folder is not claimed, a corrected command may use it
        assert {p.name for p in out.iterdir()} <= {".lock", "run.log"}


@pytest.mark.parametrize(("out", "expected"), [
    ("{tmp}/file", "is a file, not a folder"),
    ("{tmp}/file/run", "cannot be created (Not a directory)"),
    ("/proc/simpler_scale_run/run", "cannot be created"),  # a parent no one may create folders in, root included
], ids=["existing-file", "under-a-file", "unwritable-parent"])
def test_unusable_out_exits_2(out, expected, tmp_path, capsys):
    (tmp_path / "file").write_text("not a folder")
    code = main([*SCRIPTED, "--out", out.replace("{tmp}", str(tmp_path)), "--no-progress"])
    assert_one_line_error(code, capsys.readouterr().err, expected)


def test_read_only_parent_exits_2(tmp_path, capsys):
    parent = tmp_path / "read-only"
    parent.mkdir()
    parent.chmod(0o500)
    try:
        (parent / "probe").touch()
    except PermissionError:
        code = main([*SCRIPTED, "--out", str(parent / "run"), "--no-progress"])
        assert_one_line_error(code, capsys.readouterr().err, "cannot be created (Permission denied)")
    else:
        pytest.skip("running as root: a read-only folder is still writable (see the unwritable-parent case)")
    finally:
        parent.chmod(0o700)


def test_a_run_folders_own_config_passes_validation(tmp_path):
    """The keys a run adds to config.yaml (method, checkpoint, config_hash, the plan) are accepted by --config."""
    from simpler_scale.evaluation.config import config_hash, resolve

    config = resolve("spatialvla", overrides=["scale.T0=0.5", "seeds=0,1"], settings={"method": "scale"})
    saved = tmp_path / "config.yaml"
    saved.write_text(yaml.safe_dump({**config, "config_hash": config_hash(config, "scale", config["checkpoint"])}))
    assert resolve(None, saved) == config
