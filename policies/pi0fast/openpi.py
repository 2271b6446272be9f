"""openpi (JAX) π0-FAST checkpoints: reading the orbax ``params/`` tree and mapping it onto transformers' PaliGemma.

An openpi checkpoint folder holds step folders ``<step>/{params/, assets/<asset id>/norm_stats.json, train_state/}``
(openpi ``training/checkpoints.py``); ``params/`` is an orbax PyTree in an OCDBT key-value store of zarr arrays.
``tensorstore`` alone reads it (the optional extra ``.[openpi]``: 56 MB, against ~470 MB for orbax + JAX, and
faster to import); nothing here needs JAX. The architecture comes from the leaf shapes (any Gemma / SigLIP size).

Leaf names are the tree keys joined by ``/``, without the top ``params`` and without a trailing ``value`` when every
leaf has one (openpi's ``restore_params`` rule: SigLIP has a real ``value`` sub-module, so only the last key goes).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from policies.checkpoints import CheckpointError, CheckpointFileError, read_json_object
from policies.pi0fast.configuration import Pi0FastConfig, TextArchitecture, VisionArchitecture, paligemma_config
from policies.pi0fast.presets import OPENPI_BEHAVIOUR, OpenpiPreset

CONVERSION_FILE = "openpi_conversion.json"
"""What ``simpler_scale.convert openpi`` adds to a LeRobot folder: the architecture and the openpi policy I/O, which
LeRobot's config.json cannot hold (LeRobot ignores the file)."""
PARAMS = "params"
TREE_METADATA = "_METADATA"
ASSETS = "assets"
NORM_STATS = "norm_stats.json"
OPENPI_EPS = 1e-6  # transforms.py:141-145, :175-181: added to every quantile span and std
INSTALL_HINT = "pip install -e '.[openpi]'"
LLM, IMG = "PaliGemma/llm/", "PaliGemma/img/"
BLOCK = IMG + "Transformer/encoderblock/"
ATTENTION = BLOCK + "MultiHeadDotProductAttention_0/"
TEXT = "model.language_model."
VISION = "model.vision_tower.vision_model."


class OpenpiCheckpointError(CheckpointError):
    """An openpi checkpoint whose tree, arrays or statistics cannot be used."""


class OpenpiExtraMissing(CheckpointError):
    """An openpi checkpoint without the optional reader installed."""


def step_folder(folder: Path) -> Path | None:
    """The step folder of an openpi checkpoint (``folder`` itself or its highest numbered step), or None when
    ``folder`` is not one. A folder counts when it has ``params/`` or ``assets/*/norm_stats.json`` (a Hub snapshot
    before the weights pass has only the latter) and no ``config.json``."""
    folder = Path(folder)
    if (folder / "config.json").is_file():
        return None
    if _is_step(folder):
        return folder
    steps = sorted((int(p.name), p) for p in folder.iterdir() if p.is_dir() and p.name.isdigit() and _is_step(p)) \
        if folder.is_dir() else []
    return steps[-1][1] if steps else None


def _is_step(folder: Path) -> bool:
    return (folder / PARAMS).is_dir() or any((folder / ASSETS).glob(f"*/{NORM_STATS}"))


def read_params(step: Path) -> dict[str, torch.Tensor]:
    """Every leaf of ``<step>/params`` as a tensor (bfloat16 leaves stay bfloat16); one error names a missing tree,
    an unreadable or truncated array."""
    try:
        import tensorstore  # deferred: the optional extra, only for openpi checkpoints
    except ImportError:
        raise OpenpiExtraMissing(f"{step} is an openpi (orbax) checkpoint; reading it needs the optional dependency "
                                 f"tensorstore: {INSTALL_HINT} (or convert it once elsewhere with python -m "
                                 f"simpler_scale.convert openpi)") from None
    root = (step / PARAMS).resolve()
    metadata = read_json_object(root / TREE_METADATA, "the orbax tree metadata of an openpi params/ folder")
    driver = "zarr3" if metadata.get("use_zarr3") else "zarr"
    try:
        paths = [tuple(str(k["key"]) for k in entry["key_metadata"]) for entry in metadata["tree_metadata"].values()]
    except (KeyError, TypeError, AttributeError):
        raise CheckpointFileError(f"{root / TREE_METADATA} has no orbax 'tree_metadata' with 'key_metadata'") from None
    strip_value = bool(paths) and all(path[-1] == "value" for path in paths)
    leaves = {}
    for path in paths:
        name = "/".join(path[1 if path[0] == PARAMS else 0: -1 if strip_value else None])
        spec = {"driver": driver, "kvstore": {"driver": "ocdbt", "base": f"file://{root}/", "path": ".".join(path)}}
        try:
            array = tensorstore.open(spec, open=True, read=True).result().read().result()
        except Exception as error:  # tensorstore raises ValueError/RuntimeError variants for corrupt stores
            raise OpenpiCheckpointError(f"{root}: array {name} cannot be read ({str(error).splitlines()[0]}); "
                                        f"the checkpoint is incomplete or corrupt (fetch it again)") from None
        leaves[name] = _tensor(array)
    return leaves


WRITE_CHUNK_BYTES = 64 * 2**20


def write_params(step: Path, leaves: dict[str, np.ndarray]) -> None:
    """``<step>/params`` holding ``leaves`` (names as ``read_params`` returns them, ``PaliGemma/llm/...``): the layout
    ``read_params`` reads (OCDBT + zarr, every leaf name ending in ``value``), without the bookkeeping files orbax
    adds and the reader ignores. For trees no checkpoint has: a test's wrong shape, ``scripts/lerobot_check.py``'s
    full-size random tree."""
    import tensorstore  # deferred, as in read_params: the optional extra

    root = (Path(step) / PARAMS).resolve()
    root.mkdir(parents=True)
    context = tensorstore.Context()
    tree = {}
    for name, array in leaves.items():
        keys = [PARAMS, *name.split("/"), "value"]
        tree[str(tuple(keys))] = {"key_metadata": [{"key": key, "key_type": 2} for key in keys],
                                  "value_metadata": {"value_type": "np.ndarray", "skip_deserialize": False}}
        rows = max(1, WRITE_CHUNK_BYTES // max(1, array[:1].nbytes)) if array.ndim else 1
        chunks = [min(rows, array.shape[0]), *array.shape[1:]] if array.ndim else []
        dtype = "bfloat16" if array.dtype.name == "bfloat16" else array.dtype.str
        spec = {"driver": "zarr", "kvstore": {"driver": "ocdbt", "base": f"file://{root}/", "path": ".".join(keys)},
                "metadata": {"shape": list(array.shape), "chunks": chunks, "dtype": dtype}}
        tensorstore.open(spec, create=True, context=context).result().write(array).result()
    (root / TREE_METADATA).write_text(json.dumps({"tree_metadata": tree, "use_zarr3": False}))


def _tensor(array: np.ndarray) -> torch.Tensor:
    if array.dtype.name == "bfloat16":  # ml_dtypes' bfloat16, which torch.from_numpy does not know
        return torch.from_numpy(np.ascontiguousarray(array).view(np.uint16)).view(torch.bfloat16)
    return torch.from_numpy(np.ascontiguousarray(array))


def architecture(shapes: dict[str, tuple[int, ...]]) -> tuple[TextArchitecture, VisionArchitecture, int]:
    """Gemma and SigLIP sizes and the vocabulary, from the leaf shapes (head counts are einsum axes here)."""
    vocab, width = _leaf(shapes, LLM + "embedder/input_embedding", 2)
    if LLM + "layers/attn/q_einsum/w" in shapes:
        depth, heads, _, head_dim = _leaf(shapes, LLM + "layers/attn/q_einsum/w", 4)
        kv_heads = _leaf(shapes, LLM + "layers/attn/kv_einsum/w", 5)[2]
    else:
        depth, _, heads, _, head_dim = _leaf(shapes, LLM + "layers/attn/qkv_einsum/w", 5)
        kv_heads = heads
    text = TextArchitecture(width=width, depth=depth, mlp_dim=_leaf(shapes, LLM + "layers/mlp/linear", 3)[1],
                            num_heads=heads, num_kv_heads=kv_heads, head_dim=head_dim)
    patch, _, _, hidden = _leaf(shapes, IMG + "embedding/kernel", 4)
    layers, _, vision_heads, _ = _leaf(shapes, ATTENTION + "query/kernel", 4)
    tokens = _leaf(shapes, IMG + "pos_embedding", 3)[1]
    side = math.isqrt(tokens)
    if side * side != tokens:
        raise OpenpiCheckpointError(f"{IMG}pos_embedding has {tokens} positions, not a square patch grid")
    vision = VisionArchitecture(hidden_size=hidden, num_layers=layers,
                                intermediate_size=_leaf(shapes, BLOCK + "MlpBlock_0/Dense_0/kernel", 3)[2],
                                num_heads=vision_heads, patch_size=patch, image_size=side * patch)
    return text, vision, vocab


def _leaf(shapes: dict[str, tuple[int, ...]], name: str, ndim: int) -> tuple[int, ...]:
    if name not in shapes:
        raise OpenpiCheckpointError(f"the params tree has no array {name} (an openpi π0-FAST PaliGemma needs it)")
    if len(shapes[name]) != ndim:
        raise OpenpiCheckpointError(f"array {name} has shape {shapes[name]}, expected {ndim} axes")
    return shapes[name]


def expected_shapes(text: TextArchitecture, vision: VisionArchitecture, vocab: int, fused_qkv: bool = False
                    ) -> dict[str, tuple[int, ...]]:
    """Every leaf openpi's π0-FAST has at these sizes (``fused_qkv``: ``qkv_einsum``, when kv heads == heads)."""
    L, D, H, K, h, F = text.depth, text.width, text.num_heads, text.num_kv_heads, text.head_dim, text.mlp_dim
    Ls, Ds, Hs, Fs, p = vision.num_layers, vision.hidden_size, vision.num_heads, vision.intermediate_size, \
        vision.patch_size
    hs = Ds // Hs
    attention = {"attn/qkv_einsum/w": (L, 3, H, D, h)} if fused_qkv else {
        "attn/q_einsum/w": (L, H, D, h), "attn/kv_einsum/w": (L, 2, K, D, h)}
    shapes = {LLM + "embedder/input_embedding": (vocab, D), LLM + "final_norm/scale": (D,)}
    shapes |= {LLM + "layers/" + k: v for k, v in {
        **attention, "attn/attn_vec_einsum/w": (L, H, h, D), "mlp/gating_einsum": (L, 2, D, F),
        "mlp/linear": (L, F, D), "pre_attention_norm/scale": (L, D), "pre_ffw_norm/scale": (L, D)}.items()}
    shapes |= {IMG + "embedding/kernel": (p, p, 3, Ds), IMG + "embedding/bias": (Ds,),
               IMG + "pos_embedding": (1, (vision.image_size // p) ** 2, Ds), IMG + "head/kernel": (Ds, D),
               IMG + "head/bias": (D,), IMG + "Transformer/encoder_norm/scale": (Ds,),
               IMG + "Transformer/encoder_norm/bias": (Ds,)}
    for norm in ("LayerNorm_0", "LayerNorm_1"):
        shapes |= {f"{BLOCK}{norm}/scale": (Ls, Ds), f"{BLOCK}{norm}/bias": (Ls, Ds)}
    for projection in ("query", "key", "value"):
        shapes |= {f"{ATTENTION}{projection}/kernel": (Ls, Ds, Hs, hs), f"{ATTENTION}{projection}/bias": (Ls, Hs, hs)}
    shapes |= {ATTENTION + "out/kernel": (Ls, Hs, hs, Ds), ATTENTION + "out/bias": (Ls, Ds),
               BLOCK + "MlpBlock_0/Dense_0/kernel": (Ls, Ds, Fs), BLOCK + "MlpBlock_0/Dense_0/bias": (Ls, Fs),
               BLOCK + "MlpBlock_0/Dense_1/kernel": (Ls, Fs, Ds), BLOCK + "MlpBlock_0/Dense_1/bias": (Ls, Ds)}
    return shapes


def check_tree(shapes: dict[str, tuple[int, ...]]) -> tuple[TextArchitecture, VisionArchitecture, int]:
    """The architecture, after checking that the tree has exactly the leaves and shapes it implies."""
    text, vision, vocab = architecture(shapes)
    wanted = expected_shapes(text, vision, vocab, fused_qkv=LLM + "layers/attn/qkv_einsum/w" in shapes)
    missing = sorted(set(wanted) - set(shapes))
    unexpected = sorted(set(shapes) - set(wanted))
    wrong = sorted(f"{k} {shapes[k]} (expected {wanted[k]})" for k in set(wanted) & set(shapes)
                   if tuple(shapes[k]) != wanted[k])
    problems = [f"{what}: {', '.join(items[:10])}" for what, items in
                (("missing arrays", missing), ("unexpected arrays (LoRA adapters are not merged)", unexpected),
                 ("wrong shapes", wrong)) if items]
    if problems:
        raise OpenpiCheckpointError("the params tree does not fit an openpi π0-FAST PaliGemma: " + "; ".join(problems))
    return text, vision, vocab


def paligemma_state(leaves: dict[str, torch.Tensor], text: TextArchitecture) -> dict[str, torch.Tensor]:
    """transformers PaliGemma module key → tensor (the tied LM head is ``embed_tokens``); works on meta tensors."""
    H, h, D = text.num_heads, text.head_dim, text.width

    def heads_to_rows(w: torch.Tensor) -> torch.Tensor:  # (N, D, h) einsum kernel → (N*h, D) Linear weight
        return w.permute(0, 2, 1).reshape(-1, D)

    layers = LLM + "layers/"
    if layers + "attn/qkv_einsum/w" in leaves:
        qkv = leaves[layers + "attn/qkv_einsum/w"]
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
    else:
        kv = leaves[layers + "attn/kv_einsum/w"]
        q, k, v = leaves[layers + "attn/q_einsum/w"], kv[:, 0], kv[:, 1]
    gating, linear = leaves[layers + "mlp/gating_einsum"], leaves[layers + "mlp/linear"]
    output = leaves[layers + "attn/attn_vec_einsum/w"]
    state = {TEXT + "embed_tokens.weight": leaves[LLM + "embedder/input_embedding"],
             TEXT + "norm.weight": leaves[LLM + "final_norm/scale"]}
    for i in range(text.depth):
        prefix = f"{TEXT}layers.{i}."
        state |= {prefix + "self_attn.q_proj.weight": heads_to_rows(q[i]),
                  prefix + "self_attn.k_proj.weight": heads_to_rows(k[i]),
                  prefix + "self_attn.v_proj.weight": heads_to_rows(v[i]),
                  prefix + "self_attn.o_proj.weight": output[i].reshape(H * h, D).T,
                  prefix + "mlp.gate_proj.weight": gating[i, 0].T, prefix + "mlp.up_proj.weight": gating[i, 1].T,
                  prefix + "mlp.down_proj.weight": linear[i].T,
                  prefix + "input_layernorm.weight": leaves[layers + "pre_attention_norm/scale"][i],
                  prefix + "post_attention_layernorm.weight": leaves[layers + "pre_ffw_norm/scale"][i]}
    state |= {VISION + "embeddings.patch_embedding.weight": leaves[IMG + "embedding/kernel"].permute(3, 2, 0, 1),
              VISION + "embeddings.patch_embedding.bias": leaves[IMG + "embedding/bias"],
              VISION + "embeddings.position_embedding.weight": leaves[IMG + "pos_embedding"][0],
              VISION + "post_layernorm.weight": leaves[IMG + "Transformer/encoder_norm/scale"],
              VISION + "post_layernorm.bias": leaves[IMG + "Transformer/encoder_norm/bias"],
              "model.multi_modal_projector.linear.weight": leaves[IMG + "head/kernel"].T,
              "model.multi_modal_projector.linear.bias": leaves[IMG + "head/bias"]}
    layer_count = leaves[ATTENTION + "query/kernel"].shape[0]
    hidden = leaves[IMG + "embedding/bias"].shape[0]
    for i in range(layer_count):
        prefix = f"{VISION}encoder.layers.{i}."
        for norm, ours in (("LayerNorm_0", "layer_norm1"), ("LayerNorm_1", "layer_norm2")):
            state |= {f"{prefix}{ours}.weight": leaves[f"{BLOCK}{norm}/scale"][i],
                      f"{prefix}{ours}.bias": leaves[f"{BLOCK}{norm}/bias"][i]}
        for projection, ours in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj")):
            state |= {f"{prefix}self_attn.{ours}.weight": leaves[f"{ATTENTION}{projection}/kernel"][i]
                      .reshape(hidden, -1).T,
                      f"{prefix}self_attn.{ours}.bias": leaves[f"{ATTENTION}{projection}/bias"][i].reshape(-1)}
        state |= {prefix + "self_attn.out_proj.weight": leaves[ATTENTION + "out/kernel"][i].reshape(-1, hidden).T,
                  prefix + "self_attn.out_proj.bias": leaves[ATTENTION + "out/bias"][i]}
        for dense, ours in (("Dense_0", "fc1"), ("Dense_1", "fc2")):
            state |= {f"{prefix}mlp.{ours}.weight": leaves[f"{BLOCK}MlpBlock_0/{dense}/kernel"][i].T,
                      f"{prefix}mlp.{ours}.bias": leaves[f"{BLOCK}MlpBlock_0/{dense}/bias"][i]}
    return {key: value.contiguous() for key, value in state.items()}


def norm_stats_file(step: Path, asset_id: str | None) -> Path:
    """``<step>/assets/<asset id>/norm_stats.json``: the named id, else the checkpoint's only asset folder."""
    if asset_id is not None:
        path = step / ASSETS / asset_id / NORM_STATS
        if not path.is_file():
            raise OpenpiCheckpointError(f"{path} is missing; the openpi preset reads the normalisation statistics of "
                                        f"asset {asset_id!r} from it")
        return path
    found = sorted((step / ASSETS).glob(f"*/{NORM_STATS}"))
    if len(found) != 1:
        what = "none" if not found else ", ".join(p.parent.name for p in found)
        raise OpenpiCheckpointError(f"{step / ASSETS} must hold exactly one <asset id>/{NORM_STATS} (found {what}); "
                                    f"the policy's normalisation statistics cannot be determined")
    return found[0]


def read_norm_stats(path: Path, dims: dict[str, int]) -> dict[str, dict[str, torch.Tensor]]:
    """openpi's ``{"norm_stats": {key: {mean, std, q01, q99}}}`` as float64 tensors, for the keys of ``dims``
    (openpi key → the number of dims the policy uses, which the statistics must cover)."""
    raw = read_json_object(path, "openpi normalisation statistics")
    stats = raw.get("norm_stats")
    result = {}
    for key, dim in dims.items():
        entry = stats.get(key) if isinstance(stats, dict) else None
        if not isinstance(entry, dict):
            raise OpenpiCheckpointError(f"{path} has no norm_stats.{key} (openpi's π0-FAST normalises it)")
        try:
            values = {name: torch.tensor(np.asarray(entry[name], dtype=np.float64))
                      for name in ("mean", "std", "q01", "q99") if name in entry}
        except (TypeError, ValueError):
            raise OpenpiCheckpointError(f"{path}: norm_stats.{key} holds non-numeric statistics") from None
        absent = [name for name in ("q01", "q99") if name not in values]
        short = [f"{name} has {len(v)}" for name, v in values.items() if v.ndim != 1 or len(v) < dim]
        if absent or short:
            raise OpenpiCheckpointError(f"{path}: norm_stats.{key} needs q01 and q99 of {dim} dims"
                                        f" ({'; '.join([*(f'no {a}' for a in absent), *short])})")
        result[key] = values
    return result



def openpi_config(text: TextArchitecture, vision: VisionArchitecture, vocab: int, preset: OpenpiPreset,
                  dtype: str) -> Pi0FastConfig:
    """The policy of an openpi checkpoint: its architecture, openpi's behaviour and the preset's I/O."""
    return Pi0FastConfig(paligemma=paligemma_config(text, vision, vocab), image_size=vision.image_size, dtype=dtype,
                         **preset.config_fields())


def conversion_record(config: Pi0FastConfig, text: TextArchitecture, vision: VisionArchitecture, preset_name: str,
                      source: str) -> dict:
    """The ``openpi_conversion.json`` of a converted folder (tokenizers as the folder's own copies)."""
    fields = {name: getattr(config, name) for name in (*OpenpiPreset.__dataclass_fields__, *OPENPI_BEHAVIOUR)
              if name != "asset_id"}
    fields |= {"layout": "lerobot", "text_tokenizer": "text_tokenizer", "action_tokenizer": "fast_tokenizer",
               "dtype": config.dtype}
    return {"source": source, "openpi_preset": preset_name, "text": asdict(text), "vision": asdict(vision),
            "vocab_size": config.vocab_size, "config": fields}


def converted_config(folder: Path) -> Pi0FastConfig | None:
    """The config of a converted folder from its ``openpi_conversion.json``; None for any other folder."""
    path = folder / CONVERSION_FILE
    if not path.is_file():
        return None
    record = read_json_object(path, "the record of an openpi conversion")
    try:
        text, vision = TextArchitecture(**record["text"]), VisionArchitecture(**record["vision"])
        return Pi0FastConfig(paligemma=paligemma_config(text, vision, int(record["vocab_size"])),
                             image_size=vision.image_size, **record["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise OpenpiCheckpointError(f"{path} is not a usable conversion record ({type(error).__name__}: {error})"
                                    ) from None
