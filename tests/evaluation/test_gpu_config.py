"""GPU settings checked where they run (issue 18): the GPU sim needs the GPU renderer, and a Ray run's CUDA is the
cluster's, not the driver's (the cluster is checked once Ray is up: ``tests/evaluation/test_ray_gpus.py``)."""

from __future__ import annotations

import pytest
import torch

from envs.bridge import make_env
from simpler_scale.evaluation.config import ConfigError, build_config, gpu_needs
from simpler_scale.run import main

SCRIPTED = ["--policy", "scripted", "--tasks", "carrot", "--episodes", "0"]


@pytest.mark.parametrize("sim", ["gpu", "cuda"])
def test_the_gpu_sim_with_the_cpu_renderer_is_refused_naming_both_keys(sim):
    with pytest.raises(ConfigError, match=rf"env.sim_backend = '{sim}' .*env.render_backend = 'cpu'"):
        build_config("scripted", overrides=[f"env.sim_backend={sim}", "executor=ray"])


def test_the_refusal_is_exit_2_on_one_line_and_claims_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    code = main([*SCRIPTED, "--executor", "ray", "--set", "env.sim_backend=gpu", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and "env.sim_backend" in err and "env.render_backend" in err, err
    assert not (out / "config.yaml").exists()


def test_make_env_refuses_the_pair_before_importing_maniskill():
    with pytest.raises(ValueError, match=r"env\.render_backend = 'cpu'"):
        make_env("carrot", sim_backend="gpu", render_backend="cpu")


def test_a_ray_run_is_not_refused_for_the_drivers_lack_of_cuda():
    config = build_config("scripted", overrides=["executor=ray", "device=cuda:1", "env.sim_backend=gpu",
                                                 "env.render_backend=gpu"])
    assert config["device"] == "cuda:1"
    assert build_config("scripted", overrides=["executor=ray", "env.render_backend=gpu"])["env"]["sim_backend"] == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_a_local_run_still_needs_cuda_here():
    with pytest.raises(ConfigError, match="device = 'cuda': CUDA is not available"):
        build_config("scripted", overrides=["device=cuda"])


@pytest.mark.parametrize(("device", "env", "needs"), [
    ("cpu", {"sim_backend": "cpu", "render_backend": "cpu"}, []),
    ("cuda:1", {"sim_backend": "cpu", "render_backend": "cpu"}, ["device = 'cuda:1'"]),
    ("cpu", {"sim_backend": "gpu", "render_backend": "gpu"}, ["env.sim_backend = 'gpu'", "env.render_backend = 'gpu'"]),
    ("cpu", {"sim_backend": "cpu", "render_backend": "cuda"}, ["env.render_backend = 'cuda'"]),
])
def test_gpu_needs_counts_the_env_backends(device, env, needs):
    assert gpu_needs({"device": device, "env": env}) == needs
