"""The demonstration dataset on disk: Parquet shards of frames, plus the statistics computed from them.

    DIR/meta.json             what made it: command settings, image size, tasks, episodes per task, seed, noise
    DIR/shards/<task>-<NNNN>.parquet   one shard per (task, block of demonstrations), written atomically
    DIR/statistics.json       q01 / q99 / mask of the 7-D actions over every frame (written when all shards exist)

A shard row is one control step: ``task`` (short name), ``demo`` (its index within the task), ``frame`` (step
index), ``instruction``, ``image`` (PNG bytes of the S×S RGB image exactly as the policy sees it: the 480×640 camera
frame resized with area interpolation), ``action`` (7 float32: the expert's corrective label in the model's action
space — base-frame Δxyz in metres, roll/pitch/yaw Δ (static xyz), gripper openness 1 open / 0 closed) and
``executed`` (7 float32: the env action actually applied, label plus injected noise, in the env's convention) and
``layout`` (14 float64: the demo's start placement, ``envs.layouts.Layout`` xyz (2, 3) then quat (2, 4), flattened)
and ``scene`` (9 float32: the end effector's, the source's and the target's positions in the robot base frame at
this step: privileged state that training may use as an auxiliary target, never as an input).
Only successful demonstrations are kept; a shard whose demos all failed has no rows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from simpler_scale.core.errors import UserError
from simpler_scale.results.folder import write_atomically

FORMAT = "simpler_scale demonstrations v2 (see simpler_scale/imitation/dataset.py)"
"""meta.json's ``format``: v2 added the ``scene`` column; a v1 folder is refused with a hint to remake it."""
META_FILE = "meta.json"
STATISTICS_FILE = "statistics.json"
SHARDS = "shards"
SCHEMA = pa.schema([("task", pa.string()), ("demo", pa.int32()), ("frame", pa.int32()),
                    ("instruction", pa.string()), ("image", pa.binary()),
                    ("action", pa.list_(pa.float32(), 7)), ("executed", pa.list_(pa.float32(), 7)),
                    ("layout", pa.list_(pa.float64(), 14)), ("scene", pa.list_(pa.float32(), 9))])
GRIPPER_MASK = [True] * 6 + [False]
"""The gripper openness is already in [0, 1] and is not normalised (as in the Bridge statistics)."""


class DatasetError(UserError, ValueError):
    """A demonstration folder that cannot be read or extended (exit code 2)."""


@dataclass(frozen=True)
class Frames:
    """Decoded frames in memory, in (task, demo, frame) order."""

    tasks: np.ndarray  # (N,) str
    demos: np.ndarray  # (N,) int
    frames: np.ndarray  # (N,) int
    instructions: np.ndarray  # (N,) str
    images: np.ndarray  # (N, S, S, 3) uint8
    actions: np.ndarray  # (N, 7) float32
    scene: np.ndarray  # (N, 3, 3) float32: end effector, source, target xyz in the base frame

    def __len__(self) -> int:
        return len(self.frames)

    def select(self, keep: np.ndarray) -> Frames:
        return Frames(self.tasks[keep], self.demos[keep], self.frames[keep], self.instructions[keep],
                      self.images[keep], self.actions[keep], self.scene[keep])

    def demo_starts(self) -> np.ndarray:
        """(N,) bool: the first frame of each demonstration."""
        return np.concatenate([[True], (self.tasks[1:] != self.tasks[:-1]) | (self.demos[1:] != self.demos[:-1])])

    def no_ops(self) -> np.ndarray:
        """(N,) bool: frames whose label commands nothing new (under 1 mm and 1 mrad of motion, the gripper as the
        frame before asked): the expert's waits for the arm to settle or the gripper to close, and its holds."""
        previous_gripper = np.where(self.demo_starts(), np.nan, np.roll(self.actions[:, 6], 1))
        still = np.abs(self.actions[:, :6]).max(axis=1) < 1e-3
        return still & (self.actions[:, 6] == previous_gripper)

    def chunk_labels(self, horizon: int) -> np.ndarray:
        """(N, horizon, 7): each frame's action and the next ``horizon`` − 1 of its demo, the last one repeated."""
        starts = np.flatnonzero(self.demo_starts())[1:]
        ends = np.append(starts, len(self)) - 1  # each demo's last row
        last = np.repeat(ends, np.diff(np.concatenate([[0], ends + 1])))
        index = np.minimum(np.arange(len(self))[:, None] + np.arange(horizon)[None], last[:, None])
        return self.actions[index]


def shard_path(folder: Path, task: str, shard: int) -> Path:
    return Path(folder) / SHARDS / f"{task}-{shard:04d}.parquet"


def write_shard(path: Path, rows: list[dict]) -> None:
    """One shard, whole or not at all (a crash leaves no partial shard, so a resume redoes it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = {name: [row[name] for row in rows] for name in SCHEMA.names}
    table = pa.Table.from_pydict(columns, schema=SCHEMA)
    write_atomically(path, lambda temp: pq.write_table(table, temp))


def encode_image(image: np.ndarray) -> bytes:
    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


def decode_image(png: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def read_meta(folder: Path) -> dict:
    """meta.json of a folder in this format (reading and resuming both go through here)."""
    path = Path(folder) / META_FILE
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{folder} is not a demonstration folder (no {META_FILE}); make one with "
                           f"python -m simpler_scale.demos --out {folder}") from None
    except (OSError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path} is unreadable ({error})") from None
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{folder} was made by an older simpler_scale ({meta.get('format')!r}); remake it with "
                           f"python -m simpler_scale.demos into another --out")
    return meta


def write_json(path: Path, value: dict) -> None:
    write_atomically(Path(path), lambda temp: temp.write_text(json.dumps(value, indent=2) + "\n"))


def read_frames(folder: Path, tasks: list[str] | None = None) -> Frames:
    """Every frame of the finished dataset in ``folder`` (of ``tasks`` only, if given)."""
    return read_folders([folder], tasks)


def read_folders(folders: list[Path], tasks: list[str] | None = None) -> Frames:
    """Several folders' frames as one set, each folder's demonstrations numbered after the previous folder's (two
    folders' demo 0 never run together into one demonstration). The images (gigabytes) are decoded folder by folder
    straight into one array: never held twice, and only one folder's PNGs read at a time."""
    folders = [Path(folder) for folder in folders]
    tables = [_sorted_frames(folder, tasks, [name for name in SCHEMA.names if name != "image"]) for folder in folders]
    offsets = np.cumsum([0] + [pc.max(table["demo"]).as_py() + 1 for table in tables[:-1]])
    images = None
    row = 0
    for folder in folders:
        for png in _sorted_frames(folder, tasks, ["task", "demo", "frame", "image"])["image"].to_pylist():
            image = decode_image(png)
            if images is None:
                images = np.empty((sum(table.num_rows for table in tables), *image.shape), np.uint8)
            elif image.shape != images.shape[1:]:
                raise DatasetError(f"the folders store images of different sizes ({images.shape[1]} px, "
                                   f"{image.shape[0]} px in {folder})")
            images[row] = image
            row += 1

    def column(name: str, **kwargs) -> np.ndarray:
        return np.concatenate([np.asarray(table[name].to_pylist(), **kwargs) for table in tables])

    demos = np.concatenate([table["demo"].to_numpy() + offset for table, offset in zip(tables, offsets, strict=True)])
    return Frames(column("task"), demos, np.concatenate([table["frame"].to_numpy() for table in tables]),
                  column("instruction"), images, column("action", dtype=np.float32),
                  column("scene", dtype=np.float32).reshape(-1, 3, 3))


def _sorted_frames(folder: Path, tasks: list[str] | None, columns: list[str]) -> pa.Table:
    """``columns`` of the finished dataset in ``folder`` (of ``tasks`` only, if given), in (task, demo, frame)
    order."""
    meta = read_meta(folder)
    if not (folder / STATISTICS_FILE).exists():
        raise DatasetError(f"{folder} is unfinished (no {STATISTICS_FILE}); rerun the same "
                           f"python -m simpler_scale.demos command to complete it")
    unknown = sorted(set(tasks or ()) - set(meta["tasks"]))
    if unknown:
        raise DatasetError(f"{folder} has no demonstrations of {', '.join(unknown)} (it has {', '.join(meta['tasks'])})")
    table = _read_shards(folder, columns)
    if tasks is not None:
        table = table.filter(pc.is_in(table["task"], pa.array(tasks)))
    table = table.sort_by([("task", "ascending"), ("demo", "ascending"), ("frame", "ascending")])
    if table.num_rows == 0:
        raise DatasetError(f"{folder} holds no frames" + (f" of {', '.join(tasks)}" if tasks else ""))
    return table


def _read_shards(folder: Path, columns: list[str] | None = None) -> pa.Table:
    paths = sorted((Path(folder) / SHARDS).glob("*.parquet"))
    schema = SCHEMA if columns is None else pa.schema([SCHEMA.field(name) for name in columns])
    if not paths:
        return schema.empty_table()
    return pa.concat_tables([pq.read_table(path, columns=columns, schema=schema) for path in paths])


def read_actions(folder: Path) -> np.ndarray:
    """(N, 7) labels of every shard written so far (no images decoded)."""
    table = _read_shards(folder, ["action"])
    return np.asarray(table["action"].to_pylist(), dtype=np.float32).reshape(-1, 7)


def action_statistics(actions: np.ndarray) -> dict:
    """The Bridge-style q01/q99 statistics of (N, 7) actions (the gripper unnormalised)."""
    return {"q01": np.quantile(actions, 0.01, axis=0).tolist(), "q99": np.quantile(actions, 0.99, axis=0).tolist(),
            "mask": GRIPPER_MASK, "num_frames": len(actions)}

