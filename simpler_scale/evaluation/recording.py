"""One Rerun recording per episode: the camera with the vision-attention heatmap over it, the method's trace as time
series on a ``step`` timeline, and the episode's setup and outcome as text.

The recorder knows plain arrays, dicts and the core's ``StepTrace``/``TokenTrace`` only. Entity paths are part of the
interface (outside checks read them): ``camera/image``, ``camera/attention``, ``uncertainty/token/<factor>_<k>``,
``uncertainty/step``, ``uncertainty/ema``, ``uncertainty/delta``, ``gamma``, ``tau/<k>``, ``action/<component>``,
``success``, ``instruction``; plus ``episode/setup`` and ``episode/outcome`` (Markdown text).

The file is written as ``<name>.rrd.partial`` and renamed to ``<name>.rrd`` only by :meth:`EpisodeRecorder.finish`,
after Rerun has flushed and closed it with its footer: an ``.rrd`` in the run folder is always a complete episode. An
episode that fails or is interrupted (an exception inside the ``with`` block) leaves a readable ``.partial`` file,
which a resumed run overwrites when it plays the episode again.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import socket
import threading
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from simpler_scale.core.types import ACTION_COMPONENTS

if TYPE_CHECKING:
    from simpler_scale.core.traces import StepTrace

log = logging.getLogger(__name__)

APPLICATION_ID = "simpler_scale"
TIMELINE = "step"
DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"
VIEWER_SCHEMES = ("rerun", "rerun+http", "rerun+https")
REQUIRED_META = ("task", "episode_id", "seed", "instruction")
PARTIAL_SUFFIX = ".partial"

IMAGE_JPEG_QUALITY = 85
HEATMAP_JPEG_QUALITY = 75  # the heatmap is smooth: a low quality loses nothing visible and encodes faster
ATTENTION_OPACITY = 0.45
ATTENTION_DRAW_ORDER = 10.0  # above the camera image (whose default draw order is lower)
ATTENTION_COLORMAP = cv2.COLORMAP_TURBO  # OpenCV's built-in 256-entry LUT; yields BGR, which is what imencode takes
CONNECT_PROBE_SECONDS = 1.0
FLUSH_TIMEOUT_SECONDS = 10.0
STEP_QUEUE = 4  # steps the worker may lag behind before log_step waits (bounds the memory held to a few frames)


def viewer_url(address: str) -> str:
    """The gRPC URL of a viewer given as a URL, ``host:port`` or a port number (like ``rerun --connect``)."""
    address = address.strip()
    if address.isdigit():
        return f"rerun+http://127.0.0.1:{address}/proxy"
    if "://" not in address:
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"viewer address {address!r} is not a URL, HOST:PORT or PORT (e.g. {DEFAULT_VIEWER_URL})")
        return f"rerun+http://{host}:{port}/proxy"
    parts = urlsplit(address)
    if parts.scheme not in VIEWER_SCHEMES or parts.path != "/proxy":
        raise ValueError(f"viewer URL {address!r} must use one of the schemes {', '.join(VIEWER_SCHEMES)} and the "
                         f"path /proxy, e.g. {DEFAULT_VIEWER_URL}")
    return address


def viewer_reachable(url: str, timeout: float = CONNECT_PROBE_SECONDS) -> bool:
    """Whether something accepts TCP connections at the viewer URL (Rerun itself waits seconds before giving up)."""
    parts = urlsplit(url)
    port = parts.port or (443 if parts.scheme == "rerun+https" else 9876)
    try:
        with socket.create_connection((parts.hostname or "127.0.0.1", port), timeout=timeout):
            return True
    except OSError:
        return False


def episode_blueprint() -> rrb.Blueprint:
    """The default layout: camera + attention and the text on the left, the time series stacked on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="camera", name="camera + attention"),
                rrb.TextDocumentView(origin="instruction", name="instruction"),
                rrb.Tabs(
                    rrb.TextDocumentView(origin="episode/setup", name="setup"),
                    rrb.TextDocumentView(origin="episode/outcome", name="outcome"),
                ),
                row_shares=[6, 1, 3],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="uncertainty/token", name="token uncertainty u^k"),
                rrb.TimeSeriesView(origin="/", contents=["/uncertainty/step", "/uncertainty/ema", "/uncertainty/delta"],
                                   name="step uncertainty u_t, ū_t, Δu_t"),
                rrb.TimeSeriesView(origin="/", contents=["/gamma"], name="vision temperature γ_t"),
                rrb.TimeSeriesView(origin="tau", name="sampling temperature τ^k"),
                rrb.TimeSeriesView(origin="action", name="action"),
                rrb.TimeSeriesView(origin="/", contents=["/success"], name="success"),
            ),
            column_shares=[3, 2],
        ),
    )


def jpeg(image_bgr: np.ndarray, quality: int) -> np.ndarray:
    """The JPEG file as a flat uint8 array: Rerun ingests an array ~10× faster than the same ``bytes``."""
    ok, buffer = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError(f"OpenCV could not JPEG-encode an image of shape {image_bgr.shape}")
    return buffer.reshape(-1)


def attention_grid(attention: np.ndarray) -> np.ndarray:
    """The (num_patches,) attention vector as its square (side, side) float32 patch grid, row-major."""
    attention = np.asarray(attention, dtype=np.float32)
    side = math.isqrt(attention.size)
    if attention.ndim != 1 or side * side != attention.size or side == 0:
        raise ValueError(f"attention must be a (num_patches,) vector with a square number of patches (e.g. 256), "
                         f"got shape {attention.shape}")
    return attention.reshape(side, side)


def attention_heatmap(attention: np.ndarray, height: int, width: int) -> np.ndarray:
    """A (num_patches,) attention vector as a colour-mapped (height, width, 3) BGR image.

    The patches form a square grid in row-major order (16×16 for SigLIP at 224 px); the colour scale is the frame's
    own min..max, so the map shows where attention concentrates in this step, not its absolute level.
    """
    grid = np.nan_to_num(attention_grid(attention))
    low, span = float(grid.min()), float(np.ptp(grid))
    scaled = ((grid - low) * (255.0 / span)).clip(0, 255) if span > 0 else np.zeros_like(grid)
    levels = cv2.resize(scaled.astype(np.uint8), (width, height), interpolation=cv2.INTER_LINEAR)
    return cv2.applyColorMap(levels, ATTENTION_COLORMAP)


def trace_scalars(trace: StepTrace) -> list[tuple[str, float]]:
    """The (entity, value) time series of one model call: γ, u_t, ū_t, Δu_t, and u^k / τ^k per generated token."""
    scalars = [("gamma", float(trace.gamma))]
    scalars += [(entity, float(value)) for entity, value in (("uncertainty/step", trace.u),
                ("uncertainty/ema", trace.ema), ("uncertainty/delta", trace.delta)) if value is not None]
    for token in trace.tokens:
        scalars.append((f"uncertainty/token/{token.factor}_{token.position}", float(token.u)))
        if token.tau is not None:
            scalars.append((f"tau/{token.position}", float(token.tau)))
    return scalars


@dataclass(frozen=True)
class _Step:
    """A snapshot of one control step, owned by the worker."""

    step: int
    image_bgr: np.ndarray
    attention: np.ndarray | None
    scalars: list[tuple[str, float]]


def markdown_table(title: str, values: Mapping[str, Any]) -> str:
    lines = [f"## {title}", "", "| | |", "|---|---|"]
    lines += [f"| {key} | {value} |" for key, value in values.items()]
    return "\n".join(lines)


class EpisodeRecorder:
    """Streams one episode to an ``.rrd`` file (``path``) and/or live to a viewer (``connect``: URL, HOST:PORT or PORT).

    ``meta`` is the episode's setup (policy, checkpoint, method, task, episode_id, seed, instruction, asset_source, …);
    it must hold at least ``task``, ``episode_id``, ``seed`` and ``instruction``.

    JPEG encoding and logging run on a worker thread, so the control loop only pays for a snapshot of the step (the
    BGR conversion of the frame, which is also its copy) while the worker encodes the previous one; at most
    ``STEP_QUEUE`` steps wait, then ``log_step`` blocks. ``seconds`` is the wall time the caller spent inside the
    recorder (what the run pays; for the results row's ``record_seconds``), ``worker_cpu_seconds`` the CPU time of the
    worker thread (what recording costs where no core is spare; Rerun's own writer threads are not included).
    """

    def __init__(self, path: Path | str | None, *, connect: str | None = None, meta: Mapping[str, Any]):
        missing = [key for key in REQUIRED_META if key not in meta]
        if missing:
            raise ValueError(f"recording meta lacks {', '.join(missing)}; it needs {', '.join(REQUIRED_META)}")
        started = time.perf_counter()
        self.path = Path(path) if path is not None else None
        self.meta = dict(meta)
        self.finished = False
        self.worker_cpu_seconds = 0.0
        self._partial: Path | None = None
        sinks: list[Any] = []
        if self.path is not None:
            if self.path.suffix != ".rrd":
                raise ValueError(f"recording path must end in .rrd, got {self.path}")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._partial = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
            sinks.append(rr.FileSink(self._partial))
        if connect is not None:
            url = viewer_url(connect)
            if viewer_reachable(url):
                sinks.append(rr.GrpcSink(url))
            elif self.path is None:
                raise ConnectionError(f"no Rerun viewer listens at {url}; start one with `rerun` or pass a path")
            else:
                log.warning("no Rerun viewer listens at %s; recording %s to the file only", url, self.path.name)
        if not sinks:
            raise ValueError("EpisodeRecorder needs a path, a viewer to connect to, or both")

        self._stream = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        self._stream.set_sinks(*sinks, default_blueprint=episode_blueprint())
        name = " ".join(str(meta[key]) for key in ("policy", "method") if key in meta)
        self._stream.send_recording_name(f"{name} {meta['task']} ep{meta['episode_id']} seed{meta['seed']}".strip())
        self._stream.log("instruction", rr.TextDocument(str(meta["instruction"])), static=True)
        self._stream.log("episode/setup", rr.TextDocument(markdown_table("Setup", self.meta),
                                                          media_type=rr.MediaType.MARKDOWN), static=True)
        self._pending: queue.Queue[_Step | None] = queue.Queue(maxsize=STEP_QUEUE)
        self._error: BaseException | None = None
        self._worker = threading.Thread(target=self._drain, name=f"rerun-{self.path or connect}", daemon=True)
        self._worker.start()
        self.seconds = time.perf_counter() - started

    def log_step(self, step: int, image: np.ndarray, action: np.ndarray, trace: StepTrace | None,
                 attention: np.ndarray | None, info: Mapping[str, Any]) -> None:
        """Queues one control step. ``trace`` / ``attention`` are None on steps served without a model call.

        Everything is copied here: the caller may reuse or mutate its arrays and trace afterwards."""
        if self.finished:
            raise RuntimeError("log_step() after finish(): the recording is closed")
        self._raise_worker_error()
        started = time.perf_counter()
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8 RGB, got shape {image.shape} dtype {image.dtype}")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.size != len(ACTION_COMPONENTS):
            raise ValueError(f"action must have {len(ACTION_COMPONENTS)} components {ACTION_COMPONENTS}, "
                             f"got {action.size}")
        if "success" not in info:
            raise ValueError(f"info must hold 'success'; it has {', '.join(info) or 'nothing'}")
        scalars = [(f"action/{name}", float(value)) for name, value in zip(ACTION_COMPONENTS, action, strict=True)]
        if trace is not None:
            scalars += trace_scalars(trace)
        scalars.append(("success", float(bool(np.asarray(info["success"])))))
        patches = None if attention is None else attention_grid(attention).reshape(-1).copy()  # validated copy
        self._pending.put(_Step(int(step), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), patches, scalars))
        self.seconds += time.perf_counter() - started

    def _drain(self) -> None:
        while (step := self._pending.get()) is not None:
            if self._error is not None:
                continue  # keep emptying the queue so the caller never blocks on a dead worker
            started = time.thread_time()
            try:
                self._write(step)
            except BaseException as error:
                self._error = error
            self.worker_cpu_seconds += time.thread_time() - started

    def _write(self, step: _Step) -> None:
        stream = self._stream
        stream.set_time(TIMELINE, sequence=step.step)
        stream.log("camera/image", rr.EncodedImage(contents=jpeg(step.image_bgr, IMAGE_JPEG_QUALITY),
                                                   media_type="image/jpeg"))
        if step.attention is not None:
            heatmap = jpeg(attention_heatmap(step.attention, *step.image_bgr.shape[:2]), HEATMAP_JPEG_QUALITY)
            stream.log("camera/attention", rr.EncodedImage(contents=heatmap, media_type="image/jpeg",
                                                           opacity=ATTENTION_OPACITY, draw_order=ATTENTION_DRAW_ORDER))
        for entity, value in step.scalars:
            stream.log(entity, rr.Scalars(value))

    def _raise_worker_error(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"recording {self.path or self.meta} failed: {self._error!r}") from self._error

    def finish(self, outcome: Mapping[str, Any]) -> Path | None:
        """Waits for the queued steps, logs the outcome, flushes and closes the stream, and moves the file to its
        final name, which it returns. Raises if a step could not be recorded (the file then stays ``.partial``)."""
        if self.finished:
            return self.path
        self._close(outcome)
        self._raise_worker_error()
        if self._partial is not None and self.path is not None:
            os.replace(self._partial, self.path)
        return self.path

    def _close(self, outcome: Mapping[str, Any]) -> None:
        started = time.perf_counter()
        self.finished = True
        self._pending.put(None)
        self._worker.join()
        self._stream.log("episode/outcome", rr.TextDocument(markdown_table("Outcome", outcome),
                                                            media_type=rr.MediaType.MARKDOWN), static=True)
        try:
            self._stream.flush(timeout_sec=FLUSH_TIMEOUT_SECONDS)
        except Exception as error:  # a viewer that went away must not cost the file, which is written regardless
            log.warning("flushing the live stream failed (%s); the file is unaffected", error)
        self._stream.disconnect()
        self.seconds += time.perf_counter() - started

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        """Leaving without :meth:`finish` (an exception, Ctrl-C, SIGTERM) closes the stream but keeps the file's
        ``.partial`` name: only a finished episode's recording is an ``.rrd``; a resumed run records it again."""
        if not self.finished:
            self._close({"status": "interrupted", "error": repr(exc) if exc is not None else "not finished"})
