"""Generate tests/fixtures/openpi-tiny, the π0-FAST parity fixture, by running openpi's own code (JAX, CPU).

Runs only in a scratch environment, never in CI (it needs JAX, flax, orbax and openpi's source; see the fixture's
README for the pinned versions). With W a scratch folder holding ``openpi-src/`` (Physical-Intelligence/openpi @
15a9616a00943ada6c20a0f158e3adb39df2ccac, exported), ``venv/`` and ``fast_tokenizer_src/processing_action_tokenizer.py``
(the FAST processor's hub code, which openpi loads with trust_remote_code):

    OPENPI_WORK=$W PYTHONPATH=$W/openpi-src/src:$W/openpi-src/packages/openpi-client/src \
        $W/venv/bin/python scripts/make_openpi_fixture.py tests/fixtures/openpi-tiny

Nothing in openpi's model math is patched. Two *configuration* hooks are used because openpi has no tiny pi0-FAST:
  * openpi.models.gemma_fast.get_config gets one extra variant name ("tiny_fixture"); real variants unchanged.
  * openpi.models.siglip.Module (the factory Pi0FAST calls with variant="So400m/14") is wrapped so that the
    width/depth/mlp_dim/num_heads keyword overrides (which siglip.Module already supports) shrink the ViT.
plus one import stub: openpi.training.data_loader (imports lerobot/torch datasets) is replaced by an empty module
before importing openpi.training.checkpoints; save_state only calls `data_loader.data_config()` on the object we pass.
"""

import io
import json
import os
import pathlib
import shutil
import sys
import sysconfig
import types

W = pathlib.Path(os.environ.get("OPENPI_WORK", pathlib.Path(__file__).resolve().parent))
OUT = pathlib.Path(sys.argv[1]).resolve() if len(sys.argv) > 1 else W / "fixture"
RUNTIME = W / "runtime"  # non-fixture working files (openpi data cache, FAST processor code)
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ["OPENPI_DATA_HOME"] = str(RUNTIME / "openpi_data")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import sentencepiece as spm  # noqa: E402
from sentencepiece import sentencepiece_model_pb2 as sp_pb2  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

SEED = 0
STEP = 1000
ASSET_ID = "bridge_orig"  # stand-in asset id (the real config's asset id is not public)
ACTION_DIM, ACTION_HORIZON, MAX_TOKEN_LEN = 7, 5, 180
N_REGULAR = 1024  # regular SentencePiece pieces (incl. 4 specials and 256 byte pieces)
N_LOC, N_SEG = 1024, 128  # PaliGemma-style trailing special pieces
VOCAB = N_REGULAR + N_LOC + N_SEG  # 2176
TINY_GEMMA = dict(variant="tiny_fixture", width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16,
                  norm_eps=1e-6, vocab_size=VOCAB, scan=True, remat_policy="nothing_saveable")
TINY_VIT = dict(width=32, depth=2, mlp_dim=64, num_heads=2)  # patch 14 kept from So400m/14 -> 16x16=256 tokens
FAST_SRC = pathlib.Path("/work/shared/fixtures/pi0fast-tiny-a/fast_tokenizer")
N_LOGIT_STEPS = 16


# ----------------------------------------------------------------------------------------------------------------
# 1. Stand-in tokenizers
# ----------------------------------------------------------------------------------------------------------------
BRIDGE_TASKS = ["put the spoon on the towel", "put carrot on plate", "stack the green block on the yellow block",
                "put eggplant into yellow basket", "open the drawer", "pick up the red cube"]


def _corpus():
    lines = []
    stdlib = pathlib.Path(sysconfig.get_paths()["stdlib"])
    for name in sorted(p.name for p in stdlib.glob("*.py"))[:120]:
        for ln in (stdlib / name).read_text(encoding="utf-8", errors="ignore").splitlines():
            ln = ln.strip()
            if ln and ln.isascii():
                lines.append(ln)
    rng = np.random.default_rng(123)
    for _ in range(3000):
        t = BRIDGE_TASKS[rng.integers(len(BRIDGE_TASKS))]
        st = " ".join(map(str, rng.integers(0, 256, size=8)))
        lines.append(f"Task: {t}, State: {st};")
        lines.append("Action: |")
    return lines


def build_text_tokenizer(path: pathlib.Path) -> spm.SentencePieceProcessor:
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(_corpus()), model_writer=buf, model_type="unigram", vocab_size=N_REGULAR,
        pad_id=0, eos_id=1, bos_id=2, unk_id=3, pad_piece="<pad>", eos_piece="<eos>", bos_piece="<bos>",
        unk_piece="<unk>", byte_fallback=True, split_digits=True, add_dummy_prefix=False,
        remove_extra_whitespaces=False, normalization_rule_name="identity", character_coverage=1.0,
        num_threads=1, shuffle_input_sentence=False, input_sentence_size=0, max_sentence_length=4192,
        minloglevel=2)
    proto = sp_pb2.ModelProto()
    proto.ParseFromString(buf.getvalue())
    assert len(proto.pieces) == N_REGULAR, len(proto.pieces)
    for i in range(N_LOC):
        p = proto.pieces.add(); p.piece = f"<loc{i:04d}>"; p.score = 0.0; p.type = sp_pb2.ModelProto.SentencePiece.USER_DEFINED  # noqa: E702
    for i in range(N_SEG):
        p = proto.pieces.add(); p.piece = f"<seg{i:03d}>"; p.score = 0.0; p.type = sp_pb2.ModelProto.SentencePiece.USER_DEFINED  # noqa: E702
    data = proto.SerializeToString()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    sp = spm.SentencePieceProcessor(model_proto=data)
    assert sp.vocab_size() == VOCAB and sp.eos_id() == 1 and sp.bos_id() == 2 and sp.pad_id() == 0
    return sp


def build_fast_tokenizer_dirs(fixture_dir: pathlib.Path, runtime_dir: pathlib.Path) -> None:
    """FAST BPE from fixture A, laid out as the transformers-4.x hub repo physical-intelligence/fast."""
    proc_cfg = json.loads((FAST_SRC / "processor_config.json").read_text())
    proc_cfg["auto_map"] = {"AutoProcessor": "processing_action_tokenizer.UniversalActionProcessor"}
    tok_cfg = {"clean_up_tokenization_spaces": False, "model_max_length": 1000000000000000019884624838656,
               "processor_class": "UniversalActionProcessor", "tokenizer_class": "PreTrainedTokenizerFast"}
    for d in (fixture_dir, runtime_dir):
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(FAST_SRC / "bpe_tokenizer" / "tokenizer.json", d / "tokenizer.json")
        (d / "tokenizer_config.json").write_text(json.dumps(tok_cfg, indent=2))
        (d / "processor_config.json").write_text(json.dumps(proc_cfg, indent=2))
    # processor code (hub file, reconstructed) only in the runtime dir, not in the fixture
    shutil.copy(W / "fast_tokenizer_src" / "processing_action_tokenizer.py", runtime_dir / "processing_action_tokenizer.py")


# ----------------------------------------------------------------------------------------------------------------
# 2. openpi imports + configuration hooks
# ----------------------------------------------------------------------------------------------------------------
sys.modules["openpi.training.data_loader"] = types.ModuleType("openpi.training.data_loader")  # import-only stub

import flax.nnx as nnx  # noqa: E402
import flax.traverse_util as traverse_util  # noqa: E402
import ml_collections  # noqa: E402
import openpi.models.gemma_fast as gemma_fast  # noqa: E402
import openpi.models.model as _model  # noqa: E402
import openpi.models.pi0_fast as pi0_fast  # noqa: E402
import openpi.models.siglip as siglip  # noqa: E402
import openpi.policies.libero_policy as libero_policy  # noqa: E402
import openpi.policies.policy as _policy  # noqa: E402
import openpi.policies.policy_config as policy_config  # noqa: E402
import openpi.shared.normalize as normalize  # noqa: E402
import openpi.training.checkpoints as checkpoints  # noqa: E402
import openpi.training.config as _config  # noqa: E402
import openpi.training.utils as training_utils  # noqa: E402
import openpi.transforms as transforms  # noqa: E402
import optax  # noqa: E402

_orig_get_config = gemma_fast.get_config


def _get_config(variant):
    if variant == "tiny_fixture":
        return ml_collections.ConfigDict(dict(TINY_GEMMA))
    return _orig_get_config(variant)


gemma_fast.get_config = _get_config
_orig_siglip_module = siglip.Module


def _tiny_siglip(num_classes=None, *, variant=None, **kw):
    return _orig_siglip_module(num_classes, variant=variant, **{**kw, **TINY_VIT})


siglip.Module = _tiny_siglip


# Bridge data transforms (ours: upstream openpi has no Bridge config; the fork configs are not public)
import dataclasses  # noqa: E402

import einops  # noqa: E402
from typing_extensions import override  # noqa: E402


def _parse_image(image) -> np.ndarray:
    image = np.asarray(image)
    if np.issubdtype(image.dtype, np.floating):
        image = (255 * image).astype(np.uint8)
    if image.shape[0] == 3:
        image = einops.rearrange(image, "c h w -> h w c")
    return image


@dataclasses.dataclass(frozen=True)
class BridgeInputs(transforms.DataTransformFn):
    """One real camera (SimplerEnv sends only observation/primary_image), placed like LiberoInputs does for FAST."""
    model_type: _model.ModelType = _model.ModelType.PI0_FAST

    def __call__(self, data: dict) -> dict:
        base = _parse_image(data["observation/primary_image"])
        fast = self.model_type == _model.ModelType.PI0_FAST
        inputs = {
            "state": np.asarray(data["observation/state"], dtype=np.float32),
            "image": {"base_0_rgb": base, "left_wrist_0_rgb": np.zeros_like(base), "right_wrist_0_rgb": np.zeros_like(base)},
            "image_mask": {"base_0_rgb": np.True_, "left_wrist_0_rgb": np.bool_(fast), "right_wrist_0_rgb": np.bool_(fast)},
        }
        if "actions" in data:
            inputs["actions"] = data["actions"]
        if "prompt" in data:
            inputs["prompt"] = data["prompt"]
        return inputs


@dataclasses.dataclass(frozen=True)
class BridgeDataConfig(_config.DataConfigFactory):
    @override
    def create(self, assets_dirs, model_config):
        return dataclasses.replace(
            self.create_base_config(assets_dirs, model_config),
            data_transforms=transforms.Group(inputs=[BridgeInputs(model_config.model_type)],
                                             outputs=[libero_policy.LiberoOutputs()]),
            model_transforms=_config.ModelTransformFactory()(model_config),
        )


def model_config(dtype: str) -> pi0_fast.Pi0FASTConfig:
    return pi0_fast.Pi0FASTConfig(
        dtype=dtype, paligemma_variant="tiny_fixture", action_dim=ACTION_DIM, action_horizon=ACTION_HORIZON,
        max_token_len=MAX_TOKEN_LEN, fast_model_tokenizer_kwargs={"fast_tokenizer_path": str(RUNTIME / "fast_tokenizer")})


def train_config(dtype: str) -> _config.TrainConfig:
    return _config.TrainConfig(
        name="pi0_fast_bridge_tiny_fixture", exp_name="fixture", model=model_config(dtype),
        data=BridgeDataConfig(repo_id=ASSET_ID, assets=_config.AssetsConfig(asset_id=ASSET_ID)),
        assets_base_dir=str(RUNTIME / "assets"), ema_decay=None)


# ----------------------------------------------------------------------------------------------------------------
# 3. Params: init with openpi, perturb constant leaves, save with openpi's checkpoint writer
# ----------------------------------------------------------------------------------------------------------------
def perturb(params: dict, rng: np.random.Generator) -> tuple[dict, list]:
    flat = traverse_util.flatten_dict(params, sep="/")
    log = []
    for k in sorted(flat):
        v = np.asarray(flat[k])
        if v.size and np.all(v == v.flat[0]):
            c = float(v.flat[0])
            if k.endswith("input_embedding"):
                new = rng.normal(0, 0.5, v.shape)
            elif k.endswith("/scale"):  # RMSNorm (1+scale, init 0) or LayerNorm scale (init 1)
                new = c + rng.normal(0, 0.2, v.shape)
            elif k.endswith("/bias"):
                new = rng.normal(0, 0.05, v.shape)
            else:  # zero-init kernels (SigLIP head)
                new = rng.normal(0, 1 / np.sqrt(v.shape[0]), v.shape)
            flat[k] = new.astype(v.dtype)
            log.append({"leaf": k, "was_constant": c, "shape": list(v.shape)})
    return traverse_util.unflatten_dict(flat, sep="/"), log


def bridge_norm_stats() -> dict:
    NS = normalize.NormStats
    s_mean = np.array([0.31, 0.03, 0.06, -0.01, -0.05, 0.12, 0.0, 0.6], np.float32)
    s_std = np.array([0.06, 0.09, 0.05, 0.13, 0.09, 0.57, 0.0, 0.48], np.float32)
    s_q01 = np.array([0.17, -0.17, -0.05, -0.38, -0.28, -1.32, 0.0, 0.0], np.float32)
    s_q99 = np.array([0.45, 0.23, 0.18, 0.36, 0.16, 1.43, 0.0, 1.0], np.float32)
    a_mean = np.array([0.0002, 0.0001, -0.0001, 0.0, -0.0002, 0.0003, 0.58], np.float32)
    a_std = np.array([0.0097, 0.0136, 0.0127, 0.0286, 0.0307, 0.0767, 0.49], np.float32)
    a_q01 = np.array([-0.029, -0.042, -0.026, -0.081, -0.092, -0.203, 0.0], np.float32)
    a_q99 = np.array([0.029, 0.041, 0.040, 0.082, 0.078, 0.204, 1.0], np.float32)
    return {"state": NS(mean=s_mean, std=s_std, q01=s_q01, q99=s_q99),
            "actions": NS(mean=a_mean, std=a_std, q01=a_q01, q99=a_q99)}


class _FakeLoader:  # save_state only calls .data_config()
    def __init__(self, dc):
        self._dc = dc

    def data_config(self):
        return self._dc


def save_checkpoint(root: pathlib.Path, model, norm_stats) -> None:
    state = training_utils.TrainState(
        step=STEP, params=nnx.state(model), model_def=nnx.graphdef(model),
        opt_state=optax.adamw(1e-4).init(nnx.state(model).to_pure_dict()), tx=optax.adamw(1e-4), ema_decay=None,
        ema_params=None)
    mngr, _ = checkpoints.initialize_checkpoint_dir(root, keep_period=None, overwrite=True, resume=False)
    dc = _config.DataConfig(repo_id=ASSET_ID, asset_id=ASSET_ID, norm_stats=norm_stats, use_quantile_norm=True)
    checkpoints.save_state(mngr, state, _FakeLoader(dc), STEP)
    mngr.wait_until_finished()


# ----------------------------------------------------------------------------------------------------------------
# 4. Inference records
# ----------------------------------------------------------------------------------------------------------------
def make_observations(rng: np.random.Generator) -> list[dict]:
    def scene(h, w, hue):
        yy, xx = np.mgrid[0:h, 0:w]
        img = np.stack([(xx * 255 // w + hue) % 256, (yy * 255 // h) % 256, ((xx + yy) * 127 // (h + w) + 2 * hue) % 256], -1)
        img = img.astype(np.int64)
        img[h // 3: h // 2, w // 3: w // 2] = [200, 30, 30]
        return np.clip(img + rng.integers(-20, 21, img.shape), 0, 255).astype(np.uint8)

    def state():
        s = np.array([0.30, 0.02, 0.07, 0.05, -0.10, 0.40, 0.0, 1.0]) + rng.normal(0, 0.03, 8) * np.array([1, 1, 1, 2, 2, 4, 0, 0])
        return s.astype(np.float32)

    obs = [
        {"observation/primary_image": scene(224, 224, 10), "observation/state": state(), "prompt": "put the spoon on the towel"},
        {"observation/primary_image": scene(480, 640, 90), "observation/state": state(), "prompt": "Put Carrot on Plate"},
        {"observation/primary_image": scene(224, 224, 170), "observation/state": state(),
         "prompt": "stack_the green block on the yellow block\n"},
    ]
    obs[2]["observation/state"][7] = 0.0  # gripper closed
    return obs


class Recorder(transforms.DataTransformFn):
    def __init__(self, sink: dict, key: str):
        self.sink, self.key = sink, key

    def __call__(self, data):
        self.sink[self.key] = jax.tree.map(lambda x: np.array(x), data)
        return data


def build_policy(model, data_config, norm_stats, sink) -> _policy.Policy:
    """Same transform order as openpi.policies.policy_config.create_trained_policy, plus passive recorders."""
    return _policy.Policy(
        model,
        transforms=[
            transforms.InjectDefaultPrompt(None),
            *data_config.data_transforms.inputs,
            Recorder(sink, "after_data_transforms"),
            transforms.Normalize(norm_stats, use_quantiles=data_config.use_quantile_norm),
            Recorder(sink, "after_normalize"),
            *data_config.model_transforms.inputs,
            Recorder(sink, "model_inputs"),
        ],
        output_transforms=[
            Recorder(sink, "raw_output"),
            *data_config.model_transforms.outputs,
            Recorder(sink, "after_extract_fast_actions"),
            transforms.Unnormalize(norm_stats, use_quantiles=data_config.use_quantile_norm),
            Recorder(sink, "after_unnormalize"),
            *data_config.data_transforms.outputs,
        ],
    )


def decode_with_logits(model, observation, max_steps, forced=None):
    """Mirror of Pi0FAST.sample_actions (same openpi modules, masks and positions) that also returns the logits.

    forced: optional int array [max_steps] to teacher-force instead of argmax."""
    obs = _model.preprocess_observation(None, observation, train=False, image_keys=list(observation.images.keys()))
    emb, pmask, par = model.embed_inputs(obs)
    pattn = pi0_fast.make_attn_mask(pmask, par)
    emb, pmask, pattn = pi0_fast.left_to_right_align(emb, pmask, pattn)
    prefill_size = emb.shape[1]
    prefill_len = jnp.sum(pmask, axis=-1)
    prefix_start = prefill_size - prefill_len
    pattn = jnp.pad(pattn, ((0, 0), (0, 0), (0, max_steps)))
    ppos = jnp.cumsum(pmask, axis=-1) - 1
    logits, cache, _ = model.PaliGemma.llm(embedded_prefix=emb, mask=pattn, positions=ppos, decode=True)
    last = logits[:, -1:]

    @jax.jit
    def one_step(token, cache, step):
        te = model.PaliGemma.llm(token, embed_only=True)
        positions = prefill_len[:, None] + step + 1
        ar = jnp.arange(prefill_size + max_steps)[None, None, :]
        mask = jnp.logical_and(ar >= prefix_start[:, None, None], ar < prefill_size + step + 1)
        lg, cache, _ = model.PaliGemma.llm(embedded_prefix=te, mask=mask, positions=positions, decode=True, kv_cache=cache)
        return lg, cache

    all_logits, tokens = [], []
    for step in range(max_steps):
        all_logits.append(np.asarray(last[0, 0], np.float32))
        tok = int(forced[step]) if forced is not None else int(jnp.argmax(last, axis=-1)[0, 0])
        tokens.append(tok)
        if forced is None and tok == pi0_fast.PALIGEMMA_EOS_TOKEN:
            break
        if step == max_steps - 1:
            break
        last, cache = one_step(jnp.array([[tok]], jnp.int32), cache, step)
    return np.stack(all_logits), np.array(tokens, np.int32), int(prefill_len[0])


def logit_summary(lg: np.ndarray) -> dict:
    lse = np.log(np.sum(np.exp(lg - lg.max(-1, keepdims=True)), -1)) + lg.max(-1)
    top = np.argsort(-lg, axis=-1, kind="stable")[:, :5]
    return {"logsumexp": lse.astype(np.float32), "top5_ids": top.astype(np.int32),
            "top5_logits": np.take_along_axis(lg, top, -1).astype(np.float32)}


def main():
    from safetensors.numpy import save_file

    readme = (OUT / "README.md").read_text() if (OUT / "README.md").exists() else None
    if OUT.exists():
        shutil.rmtree(OUT)
    OUT.mkdir(parents=True)
    if readme is not None:
        (OUT / "README.md").write_text(readme)
    rng = np.random.default_rng(SEED)

    sp = build_text_tokenizer(RUNTIME / "openpi_data" / "big_vision" / "paligemma_tokenizer.model")
    (OUT / "text_tokenizer").mkdir()
    shutil.copy(RUNTIME / "openpi_data" / "big_vision" / "paligemma_tokenizer.model",
                OUT / "text_tokenizer" / "paligemma_tokenizer_standin.model")
    build_fast_tokenizer_dirs(OUT / "fast_tokenizer", RUNTIME / "fast_tokenizer")

    # --- model (float32) ---
    cfg32 = model_config("float32")
    model = cfg32.create(jax.random.key(SEED))
    graphdef, state = nnx.split(model)
    params, perturb_log = perturb(state.to_pure_dict(), rng)
    state.replace_by_pure_dict(params)
    model = nnx.merge(graphdef, state)

    norm_stats = bridge_norm_stats()
    ckpt_root = OUT / "checkpoint"
    save_checkpoint(ckpt_root, model, norm_stats)

    # --- reload exactly like openpi does ---
    step_dir = ckpt_root / str(STEP)
    restored = _model.restore_params(step_dir / "params", restore_type=np.ndarray)
    flat_r = traverse_util.flatten_dict(restored, sep="/")
    flat_p = traverse_util.flatten_dict(params, sep="/")
    assert set(flat_r) == set(flat_p)
    assert all(np.array_equal(np.asarray(flat_r[k]), np.asarray(flat_p[k])) for k in flat_p)
    model = cfg32.load(_model.restore_params(step_dir / "params"))  # jax.Array, as openpi
    loaded_stats = checkpoints.load_norm_stats(step_dir / "assets", ASSET_ID)

    tc32 = train_config("float32")
    data_config = tc32.data.create(tc32.assets_dirs, tc32.model)
    fast_tok = data_config.model_transforms.inputs[-1].tokenizer  # openpi FASTTokenizer (stand-in assets)

    observations = make_observations(rng)
    tensors, records = {}, []
    # teacher-forcing sequences (PaliGemma ids)
    unit_chunk = np.clip(np.stack([np.linspace(-0.6, 0.6, ACTION_HORIZON) * s for s in
                                   (1.0, -0.5, 0.3, 0.8, -0.2, 0.1, 0.0)], -1), -1, 1)
    unit_chunk[:, 6] = 1.0
    fast_ids = fast_tok._fast_tokenizer(unit_chunk[None])[0]
    action_seq = (sp.encode("Action: ") + fast_tok._act_tokens_to_paligemma_tokens(fast_ids).tolist()
                  + sp.encode("|", add_eos=True))
    forced_seqs = {
        "action_fast_chunk": np.array(action_seq, np.int32),
        "random_ids": rng.integers(0, VOCAB, size=12).astype(np.int32),
        "text_then_loc": np.array(sp.encode("Action: pick") + [VOCAB - 1 - 128 - t for t in (0, 5, 17, 300)], np.int32),
    }
    forced_meta = {k: {"ids": v.tolist(), "pieces": [sp.id_to_piece(int(i)) for i in v]} for k, v in forced_seqs.items()}
    forced_meta["action_fast_chunk"].update(
        unit_chunk=unit_chunk.tolist(), fast_ids=list(map(int, fast_ids)),
        extract_actions=fast_tok.extract_actions(np.array(action_seq), ACTION_HORIZON, ACTION_DIM).tolist())
    unnorm = transforms.Unnormalize(loaded_stats, use_quantiles=True)
    forced_meta["action_fast_chunk"]["extract_actions_unnormalized"] = unnorm(
        {"actions": np.asarray(forced_meta["action_fast_chunk"]["extract_actions"]), "state": np.zeros(8, np.float32)})["actions"].tolist()

    for i, ob in enumerate(observations):
        sink = {}
        pol = build_policy(model, data_config, loaded_stats, sink)
        out = pol.infer(dict(ob))
        mi = sink["model_inputs"]
        tokens_out = sink["raw_output"]["actions"].astype(np.int32)
        inputs_b = jax.tree.map(lambda x: jnp.asarray(x)[None], mi)
        observation = _model.Observation.from_dict(inputs_b)
        lg, greedy, prefill_len = decode_with_logits(model, observation, 256)
        n_gen = len(greedy)
        assert np.array_equal(greedy, tokens_out[:n_gen]), "replica decode != Policy.infer tokens"
        # full prefix masks as embed_inputs builds them
        pre = _model.preprocess_observation(None, observation, train=False, image_keys=list(observation.images.keys()))
        _, pmask, par = model.embed_inputs(pre)
        rec = {
            "index": i, "prompt_raw": ob["prompt"], "state_raw": ob["observation/state"].tolist(),
            "image_shape_raw": list(ob["observation/primary_image"].shape),
            "state_normalized": sink["after_normalize"]["state"].tolist(),
            "state_discretized": (np.digitize(sink["after_normalize"]["state"], np.linspace(-1, 1, 257)[:-1]) - 1).tolist(),
            "prompt_tokens": [int(t) for t, m in zip(mi["tokenized_prompt"], mi["tokenized_prompt_mask"], strict=False) if m],
            "prompt_decoded": sp.decode([int(t) for t, m in zip(mi["tokenized_prompt"], mi["tokenized_prompt_mask"], strict=False) if m]),
            "prompt_pieces": [sp.id_to_piece(int(t)) for t, m in zip(mi["tokenized_prompt"], mi["tokenized_prompt_mask"], strict=False) if m],
            "image_masks": {k: bool(v) for k, v in mi["image_mask"].items()},
            "prefill_len": prefill_len, "prefill_size": int(pmask.shape[1]),
            "generated_pg_ids": tokens_out.tolist(), "n_decoding_steps_run": n_gen,
            "generated_decoded_text": sp.decode(tokens_out.tolist()),
            "actions_normalized": sink["after_extract_fast_actions"]["actions"].tolist(),
            "actions_unnormalized": sink["after_unnormalize"]["actions"].tolist(),
            "actions_final": np.asarray(out["actions"]).tolist(),
            "margin_top1_top2_min": float(np.min(np.sort(lg, -1)[:, -1] - np.sort(lg, -1)[:, -2])),
        }
        p = f"obs{i}_"
        tensors[p + "image_raw"] = ob["observation/primary_image"]
        tensors[p + "image_224_uint8"] = sink["model_inputs"]["image"]["base_0_rgb"]
        tensors[p + "tokenized_prompt"] = mi["tokenized_prompt"].astype(np.int32)
        tensors[p + "tokenized_prompt_mask"] = mi["tokenized_prompt_mask"].astype(np.int8)
        tensors[p + "token_ar_mask"] = mi["token_ar_mask"].astype(np.int32)
        tensors[p + "token_loss_mask"] = mi["token_loss_mask"].astype(np.int8)
        tensors[p + "prefix_input_mask"] = np.asarray(pmask[0]).astype(np.int8)
        tensors[p + "prefix_ar_mask"] = np.asarray(par[0]).astype(np.int32)
        tensors[p + "greedy_logits_first16"] = lg[:N_LOGIT_STEPS]
        for k, v in logit_summary(lg).items():
            tensors[p + "greedy_" + k] = v
        tensors[p + "generated_pg_ids"] = tokens_out
        rec["forced"] = {}
        for name, seq in forced_seqs.items():
            flg, _ftok, _ = decode_with_logits(model, observation, len(seq), forced=seq)
            tensors[p + f"forced_{name}_logits"] = flg
            rec["forced"][name] = {"argmax_per_step": flg.argmax(-1).tolist(), "logsumexp": logit_summary(flg)["logsumexp"].tolist()}
        # training-path loss with a target action chunk (openpi compute_loss)
        norm_chunk = unit_chunk.astype(np.float32)
        tk, tm, ta, tl = fast_tok.tokenize(ob["prompt"], sink["after_normalize"]["state"], norm_chunk)
        train_obs = _model.Observation.from_dict(jax.tree.map(lambda x: jnp.asarray(x)[None], {
            **{k: v for k, v in mi.items() if k in ("image", "image_mask", "state")},
            "tokenized_prompt": tk, "tokenized_prompt_mask": tm, "token_ar_mask": ta, "token_loss_mask": tl}))
        rec["compute_loss_action_chunk"] = float(model.compute_loss(jax.random.key(0), train_obs, jnp.zeros((1, ACTION_HORIZON, ACTION_DIM)), train=False)[0])
        tensors[p + "train_tokens"] = tk.astype(np.int32)
        tensors[p + "train_ar_mask"] = ta.astype(np.int32)
        tensors[p + "train_loss_mask"] = tl.astype(np.int8)
        records.append(rec)

    # --- openpi's create_trained_policy, unmodified (bf16 params + bf16 model) ---
    tc16 = train_config("bfloat16")
    pol16 = policy_config.create_trained_policy(tc16, step_dir)
    bf16 = []
    for i, ob in enumerate(observations):
        sink = {}
        pol16._output_transform = transforms.compose([Recorder(sink, "raw"), *pol16._output_transform.transforms]) \
            if hasattr(pol16._output_transform, "transforms") else pol16._output_transform
        out = pol16.infer(dict(ob))
        bf16.append({"index": i, "generated_pg_ids": sink.get("raw", {}).get("actions", np.zeros(0)).astype(int).tolist(),
                     "actions_final": np.asarray(out["actions"]).tolist()})

    meta = {
        "openpi_commit": "15a9616a00943ada6c20a0f158e3adb39df2ccac", "seed": SEED, "step": STEP, "asset_id": ASSET_ID,
        "model": {"gemma": TINY_GEMMA, "siglip": {**TINY_VIT, "patch_size": 14, "posemb": "learn", "pool_type": "none",
                                                 "num_classes(head out)": TINY_GEMMA["width"]},
                  "action_dim": ACTION_DIM, "action_horizon": ACTION_HORIZON, "max_token_len": MAX_TOKEN_LEN,
                  "dtype": "float32", "max_decoding_steps": 256, "temperature": 0.0},
        "text_tokenizer": {"file": "text_tokenizer/paligemma_tokenizer_standin.model", "vocab_size": VOCAB,
                           "n_regular": N_REGULAR, "loc_ids": [N_REGULAR, N_REGULAR + N_LOC - 1],
                           "seg_ids": [N_REGULAR + N_LOC, VOCAB - 1], "pad": 0, "eos": 1, "bos": 2, "unk": 3,
                           "encode_Action: ": sp.encode("Action: "), "encode_|_eos": sp.encode("|", add_eos=True)},
        "fast_tokenizer": {"dir": "fast_tokenizer", "source": "fixture pi0fast-tiny-a fast_tokenizer (same tokenizer.json)",
                           "fast_skip_tokens": 128, "map": "pg_id = vocab_size - 1 - 128 - fast_id"},
        "perturbed_leaves": perturb_log,
        "forced_sequences": forced_meta,
        "inputs": records,
        "bf16_create_trained_policy": bf16,
    }
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(OUT / "reference.safetensors"))
    (OUT / "reference.json").write_text(json.dumps(meta, indent=1))
    repository_layout(OUT)
    print("wrote", OUT)


def repository_layout(out: pathlib.Path) -> None:
    """The layout the tests read: the tokenizers beside the step folder (where the loader looks for bundled ones),
    the stand-in text tokenizer also as a ``tokenizers`` tokenizer.json (GemmaTokenizerFast's conversion, which
    encodes every fixture prompt as the SentencePiece model does), and no train_state/ (no test reads it)."""
    from transformers import GemmaTokenizerFast

    checkpoint = out / "checkpoint"
    shutil.rmtree(checkpoint / str(STEP) / "train_state")
    shutil.move(out / "fast_tokenizer", checkpoint / "fast_tokenizer")
    shutil.move(out / "text_tokenizer", checkpoint / "text_tokenizer")
    model = checkpoint / "text_tokenizer" / "paligemma_tokenizer_standin.model"
    fast = GemmaTokenizerFast(vocab_file=str(model), from_slow=True)
    fast._tokenizer.save(str(checkpoint / "text_tokenizer" / "tokenizer.json"))
    sp = spm.SentencePieceProcessor(model_file=str(model))
    prompts = [r["prompt_decoded"] for r in json.loads((out / "reference.json").read_text())["inputs"]]
    assert all(fast._tokenizer.encode(p, add_special_tokens=False).ids == sp.encode(p) for p in prompts)


if __name__ == "__main__":
    main()
