"""Reading a Rerun recording back with Rerun's own reader (``rerun.chunk.RrdReader``), for the tests of what a run
records; a user reads one with the viewer or the same reader."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

from rerun.chunk import RrdReader


def read_entities(path: Path | str) -> dict[str, list[dict[str, Any]]]:
    """Entity path (no leading /) → its rows as {column: value}, sorted by ``step`` (static rows, whose step is None,
    first)."""
    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for chunk in RrdReader(Path(path)).stream():
        batch = chunk.to_record_batch().to_pydict()
        for index in range(chunk.num_rows):
            rows[chunk.entity_path.lstrip("/")].append({name: values[index] for name, values in batch.items()})
    return {entity: sorted(values, key=lambda row: (row.get("step") is not None, row.get("step") or 0))
            for entity, values in rows.items()}
