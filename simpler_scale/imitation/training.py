"""Behaviour cloning of the SpatialVLA architecture on the expert's demonstrations, on a CPU.

The model is the port itself (``policies.spatialvla``: SigLIP → projector → Gemma2, the factorised spatial action
vocabulary), at a size chosen for 2 cores (``ModelSize``). Its tokenisation is the real one: q01/q99 statistics of
the training frames normalise the actions, the translation is taken to spherical coordinates, and every axis gets
equal-probability bins of a Gaussian fitted to the normalised data (SpatialVLA's recipe), written into the
processor config. The loss is next-token cross-entropy on the 12 action tokens (a 4-step chunk of
[translation, rotation, gripper]) given the image and instruction, computed in one teacher-forced pass that equals
the policy's own prefill + decoding (tested). Fine-tuning (``--init``) keeps the initial checkpoint's tokenisation,
so its tokens keep their meaning. Two optional aids, off by default, speed up learning where the model reads the
scene: action tokens whose initial rows are smooth in action space (``smooth_action_rows``) and an auxiliary target
of the gripper's and objects' positions (``SceneTarget``, training only).

OUT holds the checkpoint in the official layout (readable by ``policies.spatialvla.load``), ``train_log.jsonl``
(one line per logged step) and ``train_state/`` (weights, AdamW moments and position, safetensors and JSON: no
pickle), from which an interrupted run resumes exactly: batches are a function of (seed, step) alone.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from policies.spatialvla.configuration import SpatialVLAConfig
from policies.spatialvla.loading import load
from policies.spatialvla.modeling import SpatialVLAModel, build_model
from policies.spatialvla.processing import (
    ACTION_TOKEN,
    IMAGE_TOKEN,
    ROTATION_AXES,
    TOKENS_PER_STEP,
    TRANSLATION_AXES,
    ActionStatistics,
    SpatialVLAProcessor,
    spherical,
)
from policies.spatialvla.saving import write_checkpoint
from policies.spatialvla.tiny import (
    draw_weights,
    gaussian_bin_policy,
    processor_configs,
    tiny_config_dict,
    tiny_tokenizer,
)
from simpler_scale.core.errors import UserError
from simpler_scale.imitation.dataset import DatasetError, Frames, action_statistics, read_folders
from simpler_scale.results.folder import write_atomically

STATE = "train_state"
LOG = "train_log.jsonl"
CHECKPOINT_FILES = ("config.json", "model.safetensors", "tokenizer.json", "processor_config.json",
                    "preprocessor_config.json")


@dataclass(frozen=True)
class ModelSize:
    """A model size for 2 cores; the default is the cheapest: 112 px / 14 → 64 image tokens, SigLIP 64 × 4,
    Gemma2 128 × 2 (13.5–25 ms per training sample on 2 cores, depending on the machine)."""

    image_size: int = 112
    patch_size: int = 14
    vision_width: int = 64
    vision_layers: int = 4
    text_width: int = 128
    text_layers: int = 2

    def vision(self) -> dict:
        return {"image_size": self.image_size, "patch_size": self.patch_size, "hidden_size": self.vision_width,
                "intermediate_size": 4 * self.vision_width, "num_hidden_layers": self.vision_layers,
                "num_attention_heads": max(1, self.vision_width // 16)}

    def text(self) -> dict:
        heads = max(1, self.text_width // 32)
        return {"hidden_size": self.text_width, "intermediate_size": 4 * self.text_width,
                "num_hidden_layers": self.text_layers, "num_attention_heads": heads,
                "num_key_value_heads": max(1, heads // 2), "head_dim": 32, "query_pre_attn_scalar": 32}


MODEL_SIZES = {
    "small": ModelSize(),
    "base": ModelSize(vision_width=128, vision_layers=6),  # a wider, deeper SigLIP: ~1.6× the cost of "small"
}
"""The sizes ``--size`` names."""


@dataclass(frozen=True)
class TrainSettings:
    """What decides the result (recorded in train_state/state.json; a resume must match)."""

    data: tuple[str, ...]  # demonstration folders, trained on as one set
    tasks: tuple[str, ...] | None  # None: every task of the dataset
    steps: int
    batch_size: int = 16
    learning_rate: float = 1e-3
    warmup: int = 100
    weight_decay: float = 0.01
    seed: int = 0
    init: str | None = None  # a checkpoint to fine-tune (keeps its tokenisation)
    no_op_weight: float = 1.0  # loss weight of the expert's no-op frames (Frames.no_ops); 1: plain cross-entropy
    size: ModelSize = field(default_factory=ModelSize)
    label_kernel: float = 0.0  # σ of the soft targets over nearby bins, in normalised action units; 0: one-hot
    shift: int = 0  # random image shift of up to this many pixels per sample (edge-padded crop); 0: none
    scene_weight: float = 0.0  # weight of the auxiliary scene target (SceneTarget); 0: none
    action_rows: float = 0.0  # length scale of the action tokens' smooth initial rows (smooth_action_rows); 0: random


class TrainingError(UserError, ValueError):
    """Settings or folders training cannot use (exit code 2)."""


@dataclass
class Model:
    """A trainable SpatialVLA and the files that describe it."""

    model: SpatialVLAModel
    processor: SpatialVLAProcessor
    config: dict
    processor_config: dict
    image_config: dict


def fit_gaussians(normalized: np.ndarray) -> dict[str, tuple[float, float]]:
    """Per bin axis, the (mu, sigma) of the normalised actions (translation in spherical coordinates)."""
    values = dict(zip(TRANSLATION_AXES, spherical(normalized[:, :3]), strict=True))
    values |= dict(zip(ROTATION_AXES, normalized[:, 3:6].T, strict=True))
    return {axis: (float(np.mean(v)), max(float(np.std(v)), 1e-3)) for axis, v in values.items()}


def new_model(frames: Frames, size: ModelSize, seed: int, action_rows: float = 0.0) -> Model:
    """A freshly initialised model whose tokenisation is fitted to ``frames`` (its action tokens' rows smooth in
    action space if ``action_rows`` > 0)."""
    statistics = action_statistics(frames.actions)
    normalized = ActionStatistics.from_dict(statistics).normalize(frames.actions.astype(np.float64))
    processor_config, image_config = processor_configs(gaussian_bin_policy(fit_gaussians(normalized)), statistics,
                                                       size.image_size, size.patch_size)
    tokenizer = tiny_tokenizer()
    config = tiny_config_dict(tokenizer.get_vocab_size(), tokenizer.token_to_id(IMAGE_TOKEN), size.vision(),
                              size.text())
    model = build_model(SpatialVLAConfig.from_dict(config), "cpu", torch.float32)
    draw_weights(model, seed)
    processor = SpatialVLAProcessor.from_parts(tokenizer, processor_config, image_config, bos_token_id=2)
    if action_rows:
        smooth_action_rows(model, processor, action_rows, seed)
    assert processor.tokenizer.token_to_id(ACTION_TOKEN.format(0)) == model.config.action_token_begin_idx
    return Model(model, processor, config, processor_config, image_config)


def decoded_values(processor: SpatialVLAProcessor) -> list[tuple[range, torch.Tensor]]:
    """Per factor with a grid (translation, rotation): its ids and each id's decoded normalised (xyz or rpy) value."""
    tokenizer = processor.action_tokenizer
    blocks = []
    for factor, columns in ((0, slice(0, 3)), (1, slice(3, 6))):
        block = tokenizer.slices[factor]
        ids = np.tile([tokenizer.slices[f].start for f in range(TOKENS_PER_STEP)], (block.stop - block.start, 1))
        ids[:, factor] = np.arange(block.start, block.stop)
        blocks.append((range(block.start, block.stop),
                       torch.from_numpy(tokenizer.decode(ids.reshape(-1))[:, columns]).float()))
    return blocks


def smooth_action_rows(model: SpatialVLAModel, processor: SpatialVLAProcessor, length: float, seed: int) -> None:
    """Sets the translation and rotation tokens' lm_head and embedding rows to random Fourier features of their
    decoded values (length scale ``length`` in normalised units; each row keeps its block's mean norm): the rows of
    nearby bins then start alike, so a gradient on one bin moves its neighbours' logits too, where randomly drawn
    rows make each of the 4096 bins learn alone from the few frames labelled with it."""
    generator = torch.Generator().manual_seed(seed + 1)
    width = model.config.text.hidden_size
    weights = (model.language_model.lm_head.weight, model.language_model.model.embed_tokens.weight)
    with torch.no_grad():
        for ids, values in decoded_values(processor):
            rows = slice(ids.start, ids.stop)
            for weight in weights:
                frequencies = torch.randn(values.shape[1], width, generator=generator) / length
                phases = 2 * math.pi * torch.rand(width, generator=generator)
                features = torch.cos(values @ frequencies + phases)
                norm = weight[rows].norm(dim=1).mean()
                weight[rows] = features / features.norm(dim=1, keepdim=True) * norm


class SceneTarget(nn.Module):
    """An auxiliary target from the demonstrations' privileged state (``Frames.scene``): from the hidden state that
    predicts the first action token, a linear head regresses the end effector's position and the source's and the
    target's offsets from it (base frame, standardised over the data). On the frames where the expert descends,
    waits or lifts, the action label says nothing about where the objects lie; this target does, on every frame, so
    the model learns to read the gripper–object geometry from the image sooner. Training only: not exported."""

    def __init__(self, scene: np.ndarray, width: int):
        super().__init__()
        values = scene_vectors(scene)
        self.targets = torch.from_numpy((values - values.mean(0)) / (values.std(0) + 1e-6))
        self.head = nn.Linear(width, values.shape[1])

    def loss(self, hidden: torch.Tensor, index: np.ndarray) -> torch.Tensor:
        return F.smooth_l1_loss(self.head(hidden), self.targets[torch.from_numpy(index)])


def scene_vectors(scene: np.ndarray) -> np.ndarray:
    """(N, 3, 3) [end effector, source, target] xyz → (N, 9) [end effector, source − it, target − it] float32."""
    effector = scene[:, 0]
    return np.concatenate([effector, scene[:, 1] - effector, scene[:, 2] - effector], 1).astype(np.float32)


@contextmanager
def final_hidden_states(model: SpatialVLAModel) -> Iterator[dict]:
    """Captures Gemma2's final-norm output (what the lm_head reads) of the forward passes inside the block."""
    captured: dict = {}
    handle = model.language_model.model.norm.register_forward_hook(
        lambda module, args, output: captured.update(hidden=output))
    try:
        yield captured
    finally:
        handle.remove()


def initial_model(folder: Path) -> Model:
    """A checkpoint folder's model and files, to train further."""
    policy = load(folder, dtype="float32")
    read = {name: json.loads((Path(folder) / name).read_text())
            for name in ("config.json", "processor_config.json", "preprocessor_config.json")}
    return Model(policy.model, policy.processor, read["config.json"], read["processor_config.json"],
                 read["preprocessor_config.json"])


def token_labels(frames: Frames, processor: SpatialVLAProcessor) -> torch.Tensor:
    """(N, 12) ids of each frame's 4-step chunk of labels."""
    chunks = frames.chunk_labels(processor.chunk_size).astype(np.float64)
    normalized = processor.statistics.normalize(chunks)
    tokenizer = processor.action_tokenizer
    return torch.from_numpy(np.stack([tokenizer.encode(chunk) for chunk in normalized]))


def batch_indices(count: int, batch_size: int, seed: int, step: int) -> np.ndarray:
    """The frames of training step ``step``: epochs of seeded permutations, so a resume draws the same batches."""
    per_epoch = count // batch_size
    epoch, offset = divmod(step, per_epoch)
    order = np.random.default_rng((seed, epoch)).permutation(count)
    return order[offset * batch_size:(offset + 1) * batch_size]


def learning_rate(settings: TrainSettings, step: int) -> float:
    """Linear warm-up, then a cosine decay to a tenth."""
    if step < settings.warmup:
        return settings.learning_rate * (step + 1) / settings.warmup
    progress = (step - settings.warmup) / max(1, settings.steps - settings.warmup)
    return settings.learning_rate * (0.1 + 0.45 * (1 + math.cos(math.pi * min(progress, 1.0))))


def shifted(images: np.ndarray, shift: int, rng: np.random.Generator) -> np.ndarray:
    """Each image moved by up to ``shift`` pixels each way (edge-padded, then cropped back): the camera's small
    offsets between samples, which keep the gripper–object geometry the action depends on (DrQ-style)."""
    if not shift:
        return images
    size = images.shape[1]
    padded = np.pad(images, ((0, 0), (shift, shift), (shift, shift), (0, 0)), mode="edge")
    offsets = rng.integers(0, 2 * shift + 1, (len(images), 2))
    return np.stack([padded[i, dy:dy + size, dx:dx + size] for i, (dy, dx) in enumerate(offsets)])


class SoftTargets:
    """Targets that spread each translation / rotation label over the bins whose decoded values lie near the label's
    (a Gaussian kernel of width σ in normalised action units): a one-hot target over a 4096-bin grid says nothing
    about which wrong bins are nearly right, so direction is learnt from very few frames per bin."""

    def __init__(self, processor: SpatialVLAProcessor, sigma: float, vocabulary: int):
        self.sigma, self.vocabulary = sigma, vocabulary
        self.blocks = decoded_values(processor)

    def __call__(self, labels: torch.Tensor) -> torch.Tensor:
        """(B, A) label ids → (B, A, V) target distributions (the gripper's stay one-hot)."""
        targets = F.one_hot(labels, self.vocabulary).float()
        for factor, (block, values) in enumerate(self.blocks):
            ids = labels[:, factor::TOKENS_PER_STEP]
            distance = torch.cdist(values[ids - block.start].flatten(0, 1), values).square()
            kernel = torch.softmax(-distance / (2 * self.sigma**2), dim=-1).view(*ids.shape, -1)
            targets[:, factor::TOKENS_PER_STEP] = 0.0
            targets[:, factor::TOKENS_PER_STEP, block.start:block.stop] = kernel
        return targets


def loss_and_accuracy(model: SpatialVLAModel, processor: SpatialVLAProcessor, images: np.ndarray,
                      prompts: list[torch.Tensor], labels: torch.Tensor,
                      weights: torch.Tensor | None = None,
                      soft_targets: SoftTargets | None = None) -> tuple[torch.Tensor, float]:
    """Cross-entropy over the action tokens (against ``soft_targets`` of the labels if given), each sample's mean
    weighted by ``weights`` (None: all equal)."""
    features = model.image_features(processor.pixels_of_resized(images), processor.intrinsic)
    logits = model.teacher_forced_logits(prompts, features, labels)
    targets = labels.flatten() if soft_targets is None else soft_targets(labels).flatten(0, 1)
    per_token = F.cross_entropy(logits.flatten(0, 1).float(), targets, reduction="none")
    per_sample = per_token.view(labels.shape).mean(dim=1)
    loss = per_sample.mean() if weights is None else (per_sample * weights).sum() / weights.sum()
    accuracy = float((logits.argmax(-1) == labels).float().mean())
    return loss, accuracy


def save_state(folder: Path, modules: nn.ModuleDict, optimizer: torch.optim.Optimizer, settings: TrainSettings,
               step: int) -> None:
    """Each module's weights (``<name>.safetensors``: the model's, the scene head's if any), AdamW moments and the
    step, each file atomically, state.json last (it names the step)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, module in modules.items():
        weights = {key: tensor.detach().contiguous() for key, tensor in module.state_dict().items()}
        write_atomically(folder / f"{name}.safetensors", lambda temp, weights=weights: save_file(weights, str(temp)))
    optimizer_state = optimizer.state_dict()
    moments = {f"{index}.{key}": value for index, state in optimizer_state["state"].items()
               for key, value in state.items()}
    write_atomically(folder / "optimizer.safetensors", lambda temp: save_file(moments, str(temp)))
    state = {"step": step, "settings": settings_record(settings), "param_groups": optimizer_state["param_groups"]}
    write_atomically(folder / "state.json", lambda temp: temp.write_text(json.dumps(state, indent=1) + "\n"))


def settings_record(settings: TrainSettings) -> dict:
    record = asdict(settings)
    record["tasks"] = None if settings.tasks is None else list(settings.tasks)
    record["data"] = list(settings.data)
    return record


def restore_state(folder: Path, modules: nn.ModuleDict, optimizer: torch.optim.Optimizer,
                  settings: TrainSettings) -> int:
    """The step to continue from (0 without a saved state); refuses a state made with other settings."""
    path = folder / "state.json"
    if not path.exists():
        return 0
    state = json.loads(path.read_text())
    recorded = asdict(TrainSettings(data=(), tasks=None, steps=1)) | state["settings"]  # a later setting: its default
    if isinstance(recorded["data"], str):  # a run started when training took one folder
        recorded["data"] = [recorded["data"]]
    if {k: v for k, v in recorded.items() if k != "steps"} != {k: v for k, v in settings_record(settings).items()
                                                              if k != "steps"}:
        changed = sorted(k for k, v in settings_record(settings).items() if recorded.get(k) != v and k != "steps")
        raise TrainingError(f"{folder.parent} holds a training run with other settings ({', '.join(changed)} "
                            f"differ); use another --out or the same settings")
    for name, module in modules.items():
        module.load_state_dict(load_file(str(folder / f"{name}.safetensors")))
    moments = load_file(str(folder / "optimizer.safetensors"))
    per_parameter: dict[int, dict] = {}
    for name, value in moments.items():
        index, key = name.split(".", 1)
        per_parameter.setdefault(int(index), {})[key] = value
    optimizer.load_state_dict({"state": per_parameter, "param_groups": state["param_groups"]})
    return int(state["step"])


def trim_log(path: Path, step: int) -> float:
    """Drops the log's records after ``step`` (work the resume redoes, so each step keeps one record) and returns the
    training seconds recorded until then, from which the resumed run's times go on."""
    if not path.exists():
        return 0.0
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a crash: past the saved step
            break
        if record["step"] > step:
            break
        kept.append(record)
    write_atomically(path, lambda temp: temp.write_text("".join(json.dumps(record) + "\n" for record in kept)))
    return kept[-1]["seconds"] if kept else 0.0


def export(out: Path, trained: Model) -> None:
    """The official checkpoint files in OUT, each replaced atomically (written to a scratch folder first)."""
    scratch = out / ".export"
    write_checkpoint(scratch, trained.model, trained.config, trained.processor_config, trained.image_config,
                     trained.processor.tokenizer)
    for name in CHECKPOINT_FILES:
        with open(scratch / name, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(scratch / name, out / name)
    scratch.rmdir()


def train(out: Path, settings: TrainSettings, on_step: Callable[[dict], None] = lambda record: None,
          log_every: int = 10, save_every: int = 200) -> Model:
    """Trains (or resumes) into ``out``; ``on_step`` gets each logged record (step, loss, accuracy, lr, seconds)."""
    torch.manual_seed(settings.seed)
    tasks = list(settings.tasks) if settings.tasks else None
    frames = read_folders([Path(folder) for folder in settings.data], tasks)
    data = " + ".join(settings.data)
    trained = (initial_model(Path(settings.init)) if settings.init
               else new_model(frames, settings.size, settings.seed, settings.action_rows))
    processor, model = trained.processor, trained.model
    if frames.images.shape[1] != processor.image_size:
        raise DatasetError(f"{data} stores {frames.images.shape[1]} px images, the model takes "
                           f"{processor.image_size} px; make the demonstrations with --image-size "
                           f"{processor.image_size}")
    if len(frames) < settings.batch_size:
        raise DatasetError(f"{data} has {len(frames)} frames, fewer than one batch of {settings.batch_size}")
    labels = token_labels(frames, processor)
    # a no-op label is one class, while moving spreads over many direction bins: at full weight "stay" becomes the
    # argmax wherever the direction is uncertain
    weights = torch.from_numpy(np.where(frames.no_ops(), settings.no_op_weight, 1.0).astype(np.float32))
    prompts = {text: processor.prompt_ids(text) for text in set(frames.instructions)}
    soft_targets = (SoftTargets(processor, settings.label_kernel, model.config.text.vocab_size)
                    if settings.label_kernel else None)
    # the scene head trains and resumes with the model (one state), but only the model is exported
    trainable = nn.ModuleDict({"model": model})
    if settings.scene_weight:
        trainable["scene"] = SceneTarget(frames.scene, model.config.text.hidden_size)
    trainable.train().requires_grad_(True)
    optimizer = torch.optim.AdamW(trainable.parameters(), lr=settings.learning_rate,
                                  weight_decay=settings.weight_decay)
    out.mkdir(parents=True, exist_ok=True)
    step = restore_state(out / STATE, trainable, optimizer, settings)
    started = time.perf_counter() - trim_log(out / LOG, step)
    with open(out / LOG, "a") as log:
        while step < settings.steps:
            index = batch_indices(len(frames), settings.batch_size, settings.seed, step)
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(settings, step)
            images = shifted(frames.images[index], settings.shift, np.random.default_rng((settings.seed, step, 1)))
            with final_hidden_states(model) as captured:
                loss, accuracy = loss_and_accuracy(model, processor, images,
                                                   [prompts[text] for text in frames.instructions[index]],
                                                   labels[index], weights[index], soft_targets)
            total = loss
            if settings.scene_weight:  # the position that predicts the first action token
                scene_loss = trainable["scene"].loss(captured["hidden"][:, -labels.shape[1]], index)
                total = loss + settings.scene_weight * scene_loss
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(trainable.parameters(), 1.0)
            optimizer.step()
            step += 1
            if step % log_every == 0 or step == settings.steps:
                record = {"step": step, "loss": round(loss.item(), 5), "token_accuracy": round(accuracy, 4),
                          "lr": optimizer.param_groups[0]["lr"], "seconds": round(time.perf_counter() - started, 1)}
                if settings.scene_weight:
                    record["scene_loss"] = round(scene_loss.item(), 5)
                log.write(json.dumps(record) + "\n")
                log.flush()
                on_step(record)
            if step % save_every == 0 or step == settings.steps:
                save_state(out / STATE, trainable, optimizer, settings, step)
    trainable.eval().requires_grad_(False)
    export(out, trained)
    return trained
