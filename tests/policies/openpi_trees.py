"""Writing openpi-style orbax params trees (OCDBT + zarr, leaf names ending in ``.value``) with tensorstore, for
tests that need a tree the fixture does not have (a wrong shape) and for the full-size load benchmark. The layout is
what ``policies.pi0fast.openpi.read_params`` reads; orbax writes more bookkeeping files that the reader ignores."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import tensorstore

CHUNK_BYTES = 64 * 2**20


def write_params(step: Path, leaves: dict[str, np.ndarray]) -> None:
    """``<step>/params`` holding ``leaves`` (names as the reader returns them, ``PaliGemma/llm/...``)."""
    root = (Path(step) / "params").resolve()
    root.mkdir(parents=True)
    context = tensorstore.Context()
    tree = {}
    for name, array in leaves.items():
        keys = ["params", *name.split("/"), "value"]
        tree[str(tuple(keys))] = {"key_metadata": [{"key": k, "key_type": 2} for k in keys],
                                  "value_metadata": {"value_type": "np.ndarray", "skip_deserialize": False}}
        rows = max(1, CHUNK_BYTES // max(1, array[:1].nbytes)) if array.ndim else 1
        spec = {"driver": "zarr", "kvstore": {"driver": "ocdbt", "base": f"file://{root}/", "path": ".".join(keys)},
                "metadata": {"shape": list(array.shape), "chunks": [min(rows, array.shape[0]), *array.shape[1:]]
                             if array.ndim else [], "dtype": "bfloat16" if array.dtype.name == "bfloat16"
                             else array.dtype.str}}
        store = tensorstore.open(spec, create=True, context=context).result()
        store.write(array).result()
    (root / "_METADATA").write_text(json.dumps({"tree_metadata": tree, "use_zarr3": False}))
