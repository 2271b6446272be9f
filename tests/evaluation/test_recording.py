"""Rerun recordings, read back with Rerun's own reader (``rerun.chunk.RrdReader``): entities, steps, values, files."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from simpler_scale.core.methods import build_method
from simpler_scale.core.types import ACTION_COMPONENTS
from simpler_scale.core.vocab import VocabSlice
from simpler_scale.evaluation import recording
from simpler_scale.evaluation.recording import (
    ATTENTION_COLORMAP,
    ATTENTION_OPACITY,
    DEFAULT_VIEWER_URL,
    EpisodeRecorder,
    attention_heatmap,
    viewer_url,
)
from tests.evaluation.commands import wait_for
from tests.evaluation.rerun_files import read_entities

STEPS = 9
MODEL_EVERY = 3  # steps 0, 3, 6 call the model; the others are served from a queue (trace None)
POSITIONS = 6
SLICES = [VocabSlice(f, 10 * i, 10 * i + 10) for i, f in enumerate(("translation", "rotation", "gripper"))]
META = {"policy": "spatialvla", "checkpoint": "tiny", "method": "scale", "task": "carrot", "episode_id": 7, "seed": 1,
        "instruction": "put carrot on plate", "asset_source": "offline"}
HOT_PATCH = (3, 12)  # (row, column) on the 16×16 grid


def real_traces(count: int):
    """StepTraces from the core's SCALE method over a seeded toy token loop: τ on the first 3 positions only."""
    method = build_method("scale", sampled_positions=3)
    method.reset(seed=0)
    generator = torch.Generator().manual_seed(0)

    def generate(choose):
        return [choose(k, torch.randn(40, generator=generator) * 3, SLICES[k % 3]) for k in range(POSITIONS)]

    return [method.decode(generate)[1] for _ in range(count)]


def frames(count: int) -> list[np.ndarray]:
    rows, cols = np.mgrid[0:480, 0:640]
    return [np.stack([(rows + 10 * i) % 256, cols * 255 // 640, np.full_like(rows, 40 * i)], -1).astype(np.uint8)
            for i in range(count)]


def hot_attention() -> np.ndarray:
    attention = np.full((16, 16), 1e-3, dtype=np.float32)
    attention[HOT_PATCH] = 0.5
    return attention.reshape(-1)


def scalar_series(rows: list[dict]) -> dict[int, float]:
    return {row["step"]: row["Scalars:scalars"][0] for row in rows}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One episode recorded to a file, with its inputs."""
    path = tmp_path_factory.mktemp("recording") / "carrot_ep7_seed1.rrd"
    traces, images = real_traces(STEPS // MODEL_EVERY), frames(STEPS)
    actions = [np.linspace(-1, 1, 7) * (step + 1) for step in range(STEPS)]
    recorder = EpisodeRecorder(path, meta=META)
    partial_while_open = path.with_name(path.name + ".partial").exists() and not path.exists()
    for step in range(STEPS):
        model_call = step % MODEL_EVERY == 0
        recorder.log_step(step, images[step], actions[step], traces[step // MODEL_EVERY] if model_call else None,
                          hot_attention() if model_call else None, {"success": step >= 7, "elapsed_steps": step})
    final = recorder.finish({"success": True, "steps": STEPS})
    return {"path": path, "final": final, "partial_while_open": partial_while_open, "traces": traces,
            "images": images, "actions": actions, "entities": read_entities(path), "recorder": recorder}


def test_file_is_written_as_partial_then_renamed(recorded):
    assert recorded["partial_while_open"]
    assert recorded["final"] == recorded["path"] and recorded["path"].exists()
    assert not recorded["path"].with_name(recorded["path"].name + ".partial").exists()
    assert recorded["recorder"].seconds > 0 and recorded["recorder"].worker_cpu_seconds > 0


def test_entity_paths_are_exactly_the_documented_ones(recorded):
    tokens = recorded["traces"][0].tokens
    expected = {"camera/image", "camera/attention", "uncertainty/step", "uncertainty/ema", "uncertainty/delta",
                "gamma", "success", "instruction", "episode/setup", "episode/outcome",
                *(f"action/{c}" for c in ACTION_COMPONENTS),
                *(f"uncertainty/token/{t.factor}_{t.position}" for t in tokens),
                *(f"tau/{t.position}" for t in tokens if t.tau is not None)}
    assert {t.position for t in tokens if t.tau is not None} == {0, 1, 2}
    assert "uncertainty/token/translation_0" in expected and "uncertainty/token/gripper_5" in expected
    logged = {entity for entity in recorded["entities"] if not entity.startswith("__")}
    assert logged == expected


def test_every_step_has_image_action_success_and_model_steps_have_the_trace(recorded):
    entities, model_steps = recorded["entities"], list(range(0, STEPS, MODEL_EVERY))
    assert [row["step"] for row in entities["camera/image"]] == list(range(STEPS))
    assert scalar_series(entities["success"]) == {s: float(s >= 7) for s in range(STEPS)}
    for index, component in enumerate(ACTION_COMPONENTS):
        series = scalar_series(entities[f"action/{component}"])
        assert series == pytest.approx({s: recorded["actions"][s][index] for s in range(STEPS)})
    assert [row["step"] for row in entities["camera/attention"]] == model_steps
    for call, step in enumerate(model_steps):
        trace = recorded["traces"][call]
        assert scalar_series(entities["gamma"])[step] == pytest.approx(trace.gamma)
        for entity, value in (("uncertainty/step", trace.u), ("uncertainty/ema", trace.ema),
                              ("uncertainty/delta", trace.delta)):  # Δu is None on the first call (no history)
            assert scalar_series(entities[entity]).get(step) == (None if value is None else pytest.approx(value))
        for token in trace.tokens:
            assert scalar_series(entities[f"uncertainty/token/{token.factor}_{token.position}"])[step] == \
                pytest.approx(token.u)
            if token.tau is not None:
                assert scalar_series(entities[f"tau/{token.position}"])[step] == pytest.approx(token.tau)
    assert sorted(scalar_series(entities["gamma"])) == model_steps
    assert sorted(scalar_series(entities["uncertainty/delta"])) == model_steps[1:]


def test_camera_image_is_a_jpeg_of_the_frame(recorded):
    row = recorded["entities"]["camera/image"][4]
    assert row["EncodedImage:media_type"] == ["image/jpeg"]
    decoded = cv2.imdecode(np.asarray(row["EncodedImage:blob"][0], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert decoded.shape == (480, 640, 3)
    assert np.abs(decoded.astype(int) - recorded["images"][4]).mean() < 3


def test_attention_is_a_translucent_image_sized_heatmap_peaking_at_the_hot_patch(recorded):
    row = recorded["entities"]["camera/attention"][0]
    assert row["EncodedImage:opacity"] == [pytest.approx(ATTENTION_OPACITY)]
    assert row["EncodedImage:draw_order"][0] > 0
    heatmap = cv2.imdecode(np.asarray(row["EncodedImage:blob"][0], np.uint8), cv2.IMREAD_COLOR)
    assert heatmap.shape == (480, 640, 3)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], ATTENTION_COLORMAP)[0].astype(int)

    def level(y: float, x: float) -> int:  # the colormap level nearest to a decoded pixel
        return int(np.abs(lut - heatmap[int(y), int(x)].astype(int)).sum(axis=1).argmin())

    patch_h, patch_w = 480 / 16, 640 / 16
    assert level((HOT_PATCH[0] + 0.5) * patch_h, (HOT_PATCH[1] + 0.5) * patch_w) > 200
    assert level(12.5 * patch_h, 2.5 * patch_w) < 20


def test_text_entities_hold_the_instruction_setup_and_outcome(recorded):
    entities = recorded["entities"]
    assert entities["instruction"][0]["TextDocument:text"] == [META["instruction"]]
    setup = entities["episode/setup"][0]["TextDocument:text"][0]
    assert all(f"| {key} | {value} |" in setup for key, value in META.items())
    outcome = entities["episode/outcome"][0]["TextDocument:text"][0]
    assert "| success | True |" in outcome and f"| steps | {STEPS} |" in outcome


def test_file_embeds_the_default_blueprint(recorded):
    reader = RrdReader(recorded["path"])
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    blueprint = {chunk.entity_path for chunk in reader.stream(store=reader.blueprints()[0])}
    assert "/viewport" in blueprint and any(path.startswith("/view/") for path in blueprint)


def test_heatmap_maps_min_to_max_over_the_grid():
    heatmap = attention_heatmap(np.arange(256, dtype=np.float32), 32, 32)  # 2×2 pixels per patch
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], ATTENTION_COLORMAP)[0].astype(int)
    assert heatmap.shape == (32, 32, 3)
    assert np.abs(heatmap[0, 0].astype(int) - lut[0]).max() <= 3
    assert np.abs(heatmap[-1, -1].astype(int) - lut[255]).max() <= 3
    assert np.array_equal(attention_heatmap(np.ones(256), 8, 8), np.broadcast_to(lut[0], (8, 8, 3)))


@pytest.mark.parametrize("bad", [np.zeros(255), np.zeros((16, 16)), np.zeros(0)])
def test_attention_that_is_not_a_square_patch_vector_is_rejected(tmp_path, bad):
    with EpisodeRecorder(tmp_path / "e.rrd", meta=META) as recorder, pytest.raises(ValueError, match="square"):
        recorder.log_step(0, frames(1)[0], np.zeros(7), None, bad, {"success": False})


def test_bad_inputs_name_what_is_wrong(tmp_path):
    with pytest.raises(ValueError, match="instruction"):
        EpisodeRecorder(tmp_path / "e.rrd", meta={"task": "carrot", "episode_id": 0, "seed": 0})
    with pytest.raises(ValueError, match=r"\.rrd"):
        EpisodeRecorder(tmp_path / "e.txt", meta=META)
    with pytest.raises(ValueError, match="a path, a viewer"):
        EpisodeRecorder(None, meta=META)
    with EpisodeRecorder(tmp_path / "e.rrd", meta=META) as recorder:
        with pytest.raises(ValueError, match="uint8"):
            recorder.log_step(0, np.zeros((480, 640, 3), np.float32), np.zeros(7), None, None, {"success": False})
        with pytest.raises(ValueError, match="7 components"):
            recorder.log_step(0, frames(1)[0], np.zeros(6), None, None, {"success": False})
        with pytest.raises(ValueError, match="success"):
            recorder.log_step(0, frames(1)[0], np.zeros(7), None, None, {})
    with pytest.raises(RuntimeError, match="after finish"):
        recorder.log_step(1, frames(1)[0], np.zeros(7), None, None, {"success": False})


def test_a_failing_step_is_raised_and_the_file_stays_partial(tmp_path, monkeypatch):
    def broken(image, quality):
        raise OSError("disk full")

    monkeypatch.setattr(recording, "jpeg", broken)
    path = tmp_path / "e.rrd"
    recorder = EpisodeRecorder(path, meta=META)
    recorder.log_step(0, frames(1)[0], np.zeros(7), None, None, {"success": False})
    with pytest.raises(RuntimeError, match="disk full"):
        recorder.finish({"success": False})
    assert not path.exists() and path.with_name("e.rrd.partial").exists()


@pytest.mark.parametrize("interruption", [KeyboardInterrupt, RuntimeError])
def test_an_episode_left_by_an_exception_keeps_only_a_partial_file(tmp_path, interruption):
    """Ctrl-C or a failure mid-episode: the stream is closed, but nothing gets the final name a finished episode has."""
    path = tmp_path / "episode001_seed0.rrd"
    with pytest.raises(interruption), EpisodeRecorder(path, meta=META) as recorder:
        for step, frame in enumerate(frames(3)):
            recorder.log_step(step, frame, np.zeros(7), None, None, {"success": False})
        raise interruption()
    partial = path.with_name(path.name + ".partial")
    assert not path.exists() and partial.exists()
    assert recorder.finished  # closed: a second close is a no-op and the worker thread has ended
    steps = {row["step"] for row in read_entities(partial)["action/x"]}
    assert steps == {0, 1, 2}


KILLED_AFTER_FINISH = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    from simpler_scale.evaluation.recording import EpisodeRecorder
    meta = dict(task="spoon", episode_id=0, seed=0, instruction="put the spoon on the towel")
    frame = np.zeros((480, 640, 3), np.uint8)
    done = EpisodeRecorder(sys.argv[1], meta=meta)
    for step in range(5):
        done.log_step(step, frame, np.zeros(7), None, None, {"success": False})
    done.finish({"success": False})
    open_one = EpisodeRecorder(sys.argv[2], meta=meta)
    for step in range(3):
        open_one.log_step(step, frame, np.zeros(7), None, None, {"success": False})
    os.kill(os.getpid(), signal.SIGKILL)
""")


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the killed recording's prefix has none
def test_a_finished_recording_survives_a_kill_and_an_open_one_stays_partial(tmp_path):
    finished, interrupted = tmp_path / "finished.rrd", tmp_path / "interrupted.rrd"
    result = subprocess.run([sys.executable, "-c", KILLED_AFTER_FINISH, str(finished), str(interrupted)],
                            capture_output=True, timeout=120)
    assert result.returncode == -signal.SIGKILL, result.stderr.decode()
    store = RrdReader(finished).store()  # store() needs the footer: the file was closed properly
    assert "/camera/image" in store.summary()
    assert [row["step"] for row in read_entities(finished)["camera/image"]] == list(range(5))
    partial = interrupted.with_name("interrupted.rrd.partial")
    assert not interrupted.exists() and partial.exists()
    assert set(read_entities(partial)) <= set(read_entities(finished))  # a readable prefix of what was logged


@pytest.mark.parametrize(("address", "url"), [
    ("9877", "rerun+http://127.0.0.1:9877/proxy"),
    ("gpu-box:9876", "rerun+http://gpu-box:9876/proxy"),
    (DEFAULT_VIEWER_URL, DEFAULT_VIEWER_URL),
    ("rerun+https://viewer.example:443/proxy", "rerun+https://viewer.example:443/proxy"),
])
def test_viewer_addresses(address, url):
    assert viewer_url(address) == url


@pytest.mark.parametrize("address", ["http://127.0.0.1:9876/proxy", "rerun+http://127.0.0.1:9876/", "viewer"])
def test_bad_viewer_addresses_are_rejected(address):
    with pytest.raises(ValueError, match=r"proxy|HOST:PORT"):
        viewer_url(address)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def saved_steps(path: Path) -> list[int]:
    """The camera steps a Rerun server has saved to ``path`` so far (none while the file is absent or ends mid-way:
    Rerun's reader then raises a RuntimeError)."""
    try:
        return [row["step"] for row in read_entities(path).get("camera/image", [])] if path.exists() else []
    except RuntimeError:
        return []


def test_an_unreachable_viewer_falls_back_to_the_file(tmp_path, caplog):
    port = free_port()
    with pytest.raises(ConnectionError, match=str(port)):
        EpisodeRecorder(None, connect=str(port), meta=META)
    recorder = EpisodeRecorder(tmp_path / "e.rrd", connect=str(port), meta=META)
    recorder.log_step(0, frames(1)[0], np.zeros(7), None, None, {"success": True})
    assert recorder.finish({"success": True}).exists()
    assert "no Rerun viewer listens" in caplog.text


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server is stopped, not closed: no footer
def test_live_stream_reaches_a_running_rerun_viewer_server(tmp_path):
    """The Rerun CLI hosts the viewer's gRPC proxy and saves what it receives: the live stream carries the steps."""
    rerun_cli = Path(sys.executable).with_name("rerun")
    if not rerun_cli.exists():
        pytest.skip(f"the Rerun CLI is not installed beside {sys.executable}")
    port, received = free_port(), tmp_path / "received.rrd"
    server = subprocess.Popen([str(rerun_cli), "--port", str(port), "--save", str(received)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for(f"the Rerun server listening on port {port}",
                 lambda: recording.viewer_reachable(viewer_url(str(port)), timeout=0.2), server)
        recorder = EpisodeRecorder(tmp_path / "file.rrd", connect=str(port), meta=META)
        for step in range(4):
            recorder.log_step(step, frames(1)[0], np.zeros(7), None, None, {"success": step == 3})
        recorder.finish({"success": True})
        wait_for(f"the four steps in {received}", lambda: saved_steps(received) == [0, 1, 2, 3], server)
    finally:
        with contextlib.suppress(ProcessLookupError):  # a failed wait_for has killed it already
            os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)
    live = read_entities(received)
    assert [row["step"] for row in live["camera/image"]] == [0, 1, 2, 3]
    assert scalar_series(live["success"]) == {0: 0.0, 1: 0.0, 2: 0.0, 3: 1.0}
    assert live["instruction"][0]["TextDocument:text"] == [META["instruction"]]
