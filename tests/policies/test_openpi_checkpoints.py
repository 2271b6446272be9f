"""openpi checkpoints as a user meets them: broken trees and missing pieces end in one line naming them (exit 2 in
the CLI), the optional reader is asked for by its install command, a Hub id fetches params/ and assets/ only, and the
mapping at the real size gives PaliGemma-3B's parameter count."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import torch

from policies.checkpoints import METADATA_FILES, OPENPI_FILES, CheckpointError
from policies.pi0fast import load
from policies.pi0fast.configuration import PALIGEMMA_VOCAB, TEXT_VARIANTS, VISION_VARIANTS
from policies.pi0fast.full import build_full_model, full_config
from policies.pi0fast.modeling import check_fit
from policies.pi0fast.openpi import (
    OpenpiExtraMissing,
    architecture,
    expected_shapes,
    paligemma_state,
    read_params,
    write_params,
)
from simpler_scale import convert
from tests.policies.sizes import parameter_count
from tests.policies.test_bad_checkpoints import FakeHub

FIXTURE = Path(__file__).parents[1] / "fixtures" / "openpi-tiny" / "checkpoint"
STEP = "1000"


@pytest.fixture
def checkpoint(tmp_path) -> Path:
    return Path(shutil.copytree(FIXTURE, tmp_path / "checkpoint"))


def one_line_error(capsys, argv: list[str]) -> str:
    assert convert.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_a_missing_array_is_named_through_the_cli(checkpoint, tmp_path, capsys):
    pytest.importorskip("tensorstore")
    metadata = checkpoint / STEP / "params" / "_METADATA"
    tree = json.loads(metadata.read_text())
    tree["tree_metadata"] = {k: v for k, v in tree["tree_metadata"].items() if "final_norm" not in k}
    metadata.write_text(json.dumps(tree))
    err = one_line_error(capsys, ["openpi", str(checkpoint), str(tmp_path / "out")])
    assert "missing arrays: PaliGemma/llm/final_norm/scale" in err
    assert not (tmp_path / "out").exists()


def test_a_wrong_shape_is_named(checkpoint):
    pytest.importorskip("tensorstore")
    leaves = {name: tensor.numpy() for name, tensor in read_params(checkpoint / STEP).items()}
    leaves["PaliGemma/img/head/bias"] = leaves["PaliGemma/img/head/bias"][:-1]
    shutil.rmtree(checkpoint / STEP / "params")
    write_params(checkpoint / STEP, leaves)
    with pytest.raises(CheckpointError, match=r"wrong shapes: PaliGemma/img/head/bias \(31,\) \(expected \(32,\)\)"):
        load(str(checkpoint))


def test_a_truncated_chunk_is_named(checkpoint):
    pytest.importorskip("tensorstore")
    data = checkpoint / STEP / "params" / "ocdbt.process_0" / "d"
    largest = max(data.iterdir(), key=lambda p: p.stat().st_size)
    largest.write_bytes(largest.read_bytes()[: largest.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=r"array PaliGemma/.* cannot be read .*incomplete or corrupt"):
        load(str(checkpoint))


def test_missing_norm_stats_are_named(checkpoint):
    shutil.rmtree(checkpoint / STEP / "assets")
    shutil.copytree(FIXTURE / STEP / "assets", checkpoint / STEP / "assets_moved")
    with pytest.raises(CheckpointError, match=r"assets must hold exactly one <asset id>/norm_stats.json \(found none\)"):
        load(str(checkpoint))


def test_statistics_that_do_not_fit_the_preset_are_named(checkpoint):
    path = checkpoint / STEP / "assets" / "bridge_orig" / "norm_stats.json"
    stats = json.loads(path.read_text())
    stats["norm_stats"]["state"]["q01"] = stats["norm_stats"]["state"]["q01"][:7]
    path.write_text(json.dumps(stats))
    pytest.importorskip("tensorstore")
    with pytest.raises(CheckpointError, match=r"norm_stats.state needs q01 and q99 of 8 dims \(q01 has 7\)"):
        load(str(checkpoint))


def test_an_unknown_preset_is_named(capsys, tmp_path):
    with pytest.raises(CheckpointError, match="unknown openpi preset 'droid'; known: bridge"):
        load(str(FIXTURE), openpi_preset="droid")


def test_without_the_extra_the_install_command_is_given(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "tensorstore", None)  # import tensorstore now raises ImportError
    with pytest.raises(OpenpiExtraMissing, match=r"pip install -e '\.\[openpi\]'"):
        load(str(FIXTURE))
    err = one_line_error(capsys, ["openpi", str(FIXTURE), str(tmp_path / "out")])
    assert "needs the optional dependency tensorstore: pip install -e '.[openpi]'" in err


def test_a_hub_checkpoint_fetches_params_and_assets_only_after_its_metadata(tmp_path, monkeypatch):
    pytest.importorskip("tensorstore")
    repo = Path(shutil.copytree(FIXTURE, tmp_path / "repo"))
    (repo / STEP / "train_state" / "d").mkdir(parents=True)
    (repo / STEP / "train_state" / "d" / "optimizer").write_bytes(b"\0" * 1024)  # must never be fetched
    (repo / STEP / "train_state" / "_METADATA").write_text("{}")
    fake = FakeHub(tmp_path / "hub", {"org/openpi0-fast-tiny": repo})
    monkeypatch.setattr("huggingface_hub.snapshot_download", fake)
    policy = load("org/openpi0-fast-tiny")
    assert fake.calls == [("org/openpi0-fast-tiny", METADATA_FILES), ("org/openpi0-fast-tiny", OPENPI_FILES)]
    snapshot = tmp_path / "hub" / "org--openpi0-fast-tiny"
    assert not (snapshot / STEP / "train_state").exists()
    assert (snapshot / STEP / "params" / "_METADATA").is_file() and policy.config.layout == "openpi"


def test_a_hub_checkpoint_without_statistics_fails_before_the_params_are_fetched(tmp_path, monkeypatch):
    repo = Path(shutil.copytree(FIXTURE, tmp_path / "repo"))
    (repo / STEP / "assets" / "bridge_orig" / "norm_stats.json").rename(repo / STEP / "assets" / "stats.txt")
    fake = FakeHub(tmp_path / "hub", {"org/openpi0-fast-tiny": repo})
    monkeypatch.setattr("huggingface_hub.snapshot_download", fake)
    with pytest.raises(CheckpointError):
        load("org/openpi0-fast-tiny")
    assert fake.calls == [("org/openpi0-fast-tiny", METADATA_FILES)]


def test_the_mapping_at_full_size_on_meta_has_paligemma_3b_parameters():
    text, vision = TEXT_VARIANTS["gemma_2b"], VISION_VARIANTS["siglip_so400m"]
    shapes = expected_shapes(text, vision, PALIGEMMA_VOCAB)
    assert architecture(shapes) == (text, vision, PALIGEMMA_VOCAB)
    leaves = {name: torch.empty(shape, device="meta", dtype=torch.bfloat16) for name, shape in shapes.items()}
    state = paligemma_state(leaves, text)
    assert sum(t.numel() for t in state.values()) == 2_923_335_408
    model = build_full_model(full_config(), "meta", torch.bfloat16)
    check_fit(model, {k: tuple(v.shape) for k, v in state.items()}, "the full-size tree")
    assert parameter_count(model) == 2_923_335_408


def test_lerobot_names_a_hub_tokenizer_by_its_id_and_a_bundled_one_by_its_copy(tmp_path, monkeypatch):
    """LeRobot loads the tokenizers named in config.json and the pipelines (the FAST one only as Hub remote code),
    so a tokenizer fetched from the Hub keeps its id; a bundled one is named by the folder's copy."""
    pytest.importorskip("tensorstore")
    monkeypatch.setattr("huggingface_hub.snapshot_download",
                        FakeHub(tmp_path / "hub", {"org/paligemma-tokenizer": FIXTURE / "text_tokenizer"}))
    out = tmp_path / "converted"
    assert convert.main(["openpi", str(FIXTURE), str(out), "--tokenizer", "org/paligemma-tokenizer"]) == 0
    config = json.loads((out / "config.json").read_text())
    steps = {step["registry_name"]: step["config"]
             for step in json.loads((out / "policy_preprocessor.json").read_text())["steps"]}
    assert (config["text_tokenizer_name"], config["action_tokenizer_name"]) == ("org/paligemma-tokenizer",
                                                                                "fast_tokenizer")
    assert steps["tokenizer_processor"]["tokenizer_name"] == "org/paligemma-tokenizer"
    assert steps["action_tokenizer_processor"] == {
        "trust_remote_code": True, "max_action_tokens": 256, "action_tokenizer_name": "fast_tokenizer",
        "fast_skip_tokens": 128, "paligemma_tokenizer_name": "org/paligemma-tokenizer"}
    assert load(str(out)).text.encode("put the spoon") == load(str(FIXTURE)).text.encode("put the spoon")
