"""Per-model-call policy time of every decoding method, side by side, at the tiny or the full (random-weight) size.

    python -m simpler_scale.bench decoding --policy spatialvla|pi0fast|openvla --size tiny|full [--device cpu|cuda]
        [--dtype bfloat16|float32] [--steps N] [--warmup N] [--threads N] [--tokens N] [--save]

Variants, run on the same drifting synthetic observations in interleaved rounds (the order rotates every round, so
drift and neighbours' load hit all alike):

- ``plain``: the floor — the same model calls (image features, prefill, one decode step per token) in a minimal
  loop with the same argmax (``simpler_scale.core.decoding.greedy``) only, plus the same processing and action decoding; no method layer.
- ``greedy``, ``scale``, ``sampling``, ``topk``, ``topp``, ``two-step``: one model call through the core's method
  layer (one episode's ``act_batch`` for SpatialVLA, whose every control step is a call; ``predict_chunks`` of one
  observation for π0-FAST, whose call serves ``execute_steps`` control steps), with the configs' paper settings.
- ``best-of-N`` for N in ``--best-of`` (default 1, 2, 4, 8, 16): N sampled chunks of the same observation in one
  batched call (the ``sampling`` method, each sample with its own seed) — what verifier-based test-time scaling
  pays before its verifier.

Reported: median (p10, p90) seconds per call, ratios to greedy and greedy / plain, the method layer's ``choose``
cost per token (per batched position for best-of-N), tokens per call and peak memory; then ``choose`` alone on
random logits with the real slice layouts (greedy and SCALE, B = 1 and 8), which the model's noise does not blur (the process's peak RSS so
far on CPU; ``torch.cuda.max_memory_allocated`` per variant on CUDA).
``--size full`` builds the published architectures with random weights and stand-in tokenizers (see
``policies/*/full.py``): for timing only. ``--save`` writes the figures with the machine under ``benchmarks/``
(``--out`` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch

import policies
from policies.bridge_io import to_env_action
from policies.checkpoints import DTYPES
from simpler_scale.core.decoding import greedy
from simpler_scale.core.methods import DecodingMethod, MethodBatch, build_method
from simpler_scale.core.types import Observation
from simpler_scale.core.vocab import VocabSlice
from simpler_scale.evaluation.config import build_run_method, resolve
from simpler_scale.evaluation.exits import ArgumentParser, UsageError, run_command

METHODS = ("greedy", "scale", "sampling", "topk", "topp", "two-step")
SIZES = {"tiny": "tiny", "full": "random-full"}
GOALS = {"greedy/plain": 1.01, "scale/greedy": 1.02, "two-step/greedy": 2.0}
INSTRUCTION = {"spatialvla": "put carrot on plate", "pi0fast": "put the spoon on the towel",
               "openvla": "put the spoon on the towel"}
STATE = np.array([0.3, 0.01, 0.12, 0.0, 0.05, -0.1, 0.0, 1.0])
RESULTS_DIR = Path(__file__).resolve().parents[2] / "benchmarks"


class ChooseTimer:
    """Times every ``choose`` the method layer answers inside the policy's token loop (one pass, nothing re-run).

    The traces' u^k and p_max are evaluated once after the loop (``MethodBatch``), so they are in the call's time
    but not here; ``report_choose_costs`` times ``decode`` whole."""

    def __init__(self):
        self.seconds, self.tokens = 0.0, 0

    def wrap(self, generate: Callable) -> Callable:
        def timed_generate(choose):
            def timed(*args, **kwargs):
                start = time.perf_counter()
                tokens = choose(*args, **kwargs)
                self.seconds += time.perf_counter() - start
                self.tokens += 1  # one position of the batch
                return tokens

            return generate(timed)

        return timed_generate

    def take(self) -> tuple[float, int]:
        """(mean seconds per token, tokens) since the last call."""
        result = (self.seconds / max(self.tokens, 1), self.tokens)
        self.seconds, self.tokens = 0.0, 0
        return result


class PolicyBench:
    """The variants' calls on one policy (a ``ChunkBroker``), its predictor's token loop's ``choose`` timed by
    ``timer``."""

    def __init__(self, policy, timer: ChooseTimer):
        self.policy, self.predictor = policy, policy.predictor
        token_loop = self.predictor.token_loop
        self.predictor.token_loop = lambda observations: timer.wrap(token_loop(observations))
        self.generated = 0

    def sample_chunks(self, observation: Observation, methods: list[DecodingMethod]) -> None:
        self.predictor.predict_chunks([observation] * len(methods), methods)


class SpatialVLABench(PolicyBench):
    """One call = one control step: ``act_batch`` of one episode (processing, the call, action decoding, ensembling,
    env mapping)."""

    def __init__(self, policy, timer: ChooseTimer):
        super().__init__(policy, timer)
        self.ensembler = self.predictor.new_executor()  # the plain loop's own episode

    def call(self, observation: Observation, method: DecodingMethod) -> None:
        self.policy.act_batch([observation], [method])

    @torch.inference_mode()
    def plain(self, observation: Observation) -> None:
        policy, model, processor = self.predictor, self.predictor.model, self.predictor.processor
        pixels = processor.pixel_values(observation.image).to(policy.pixel_dtype)
        logits, state = model.prefill([processor.prompt_ids(observation.instruction)],
                                      model.image_features(pixels, processor.intrinsic))
        ids = [int(greedy(logits)[0])]
        while len(ids) < processor.num_action_tokens:
            ids.append(int(greedy(model.decode_step(ids[-1:], state))[0]))
        self.ensembler.add(processor.decode_actions(ids)[1])
        to_env_action(self.ensembler.next_action())
        self.generated = len(ids)


class Pi0FastBench(PolicyBench):
    """One call = ``predict_chunks`` of one observation (processing, the call, FAST decoding, un-normalisation)."""

    def call(self, observation: Observation, method: DecodingMethod) -> None:
        self.predictor.predict_chunks([observation], [method])

    @torch.no_grad()
    def plain(self, observation: Observation) -> None:
        policy, model = self.predictor, self.predictor.model
        inputs = policy.prepare(observation)
        prefix = [i for i, valid in zip(inputs.prompt_ids, inputs.prompt_mask, strict=True) if valid]
        if policy.config.prompt_format == "lerobot":
            prefix.append(policy.text.bos_id)
        image = model.embed_image(inputs.pixels)[0]
        text = model.embed_text(torch.tensor([prefix], device=policy.device))[0]
        logits, state = model.prefill([torch.cat([image, text.to(image.dtype)])])
        ids = [int(greedy(logits)[0])]
        while ids[-1] not in (policy.text.end_id, policy.text.eos_id) and len(ids) < policy.config.max_decoding_steps:
            ids.append(int(greedy(model.extend(ids[-1:], state))[0]))
        policy.unnormalize(policy.decode_actions(ids))
        self.generated = len(ids)


class OpenVLABench(PolicyBench):
    """One call = one control step: ``act_batch`` of one episode (processing, the call, action decoding, env
    mapping; OpenVLA executes each call's one action)."""

    def call(self, observation: Observation, method: DecodingMethod) -> None:
        self.policy.act_batch([observation], [method])

    @torch.inference_mode()
    def plain(self, observation: Observation) -> None:
        model, processor = self.predictor.model, self.predictor.processor
        logits, state = model.prefill([processor.prompt_ids(observation.instruction)],
                                      model.image_features(processor.pixel_values(observation.image)))
        ids = [int(greedy(logits)[0])]
        while len(ids) < processor.action_dim:
            ids.append(int(greedy(model.decode_step(ids[-1:], state))[0]))
        to_env_action(processor.decode_actions(ids)[1])
        self.generated = len(ids)


BENCHES = {"spatialvla": SpatialVLABench, "pi0fast": Pi0FastBench, "openvla": OpenVLABench}

CHOOSE_LAYOUTS = {
    # (vocabulary size, the slices of one call's positions): SpatialVLA's tiny vocabulary ending in its 4096 / 4096 /
    # 2-id factors (12 positions), PaliGemma's 257152 ids with 1024 or 2048 FAST ids before the 128 skipped ones.
    "spatialvla": (8243, [VocabSlice(f, 8243 - stop, 8243 - start) for f, stop, start in
                          (("translation", 8194, 4098), ("rotation", 4098, 2), ("gripper", 2, 0))] * 4),
    "pi0fast-1024": (257152, [VocabSlice("fast", 257024 - 1024, 257024)] * 12),
    "pi0fast-2048": (257152, [VocabSlice("fast", 257024 - 2048, 257024)] * 12),
}


def choose_cost(method: str, layout: str, batch: int, calls: int = 200) -> float:
    """Seconds per position of the method layer alone: ``MethodBatch.decode`` of a loop that only asks ``choose``
    (B rows of random logits per position), the traces' after-loop pass included."""
    vocabulary, slices = CHOOSE_LAYOUTS[layout]
    logits = 3 * torch.randn(batch, vocabulary, generator=torch.Generator().manual_seed(0))
    methods = [build_method(method, sampled_positions=3) for _ in range(batch)]
    for seed, m in enumerate(methods):
        m.reset(seed)

    def generate(choose) -> None:
        for position, vocab in enumerate(slices):
            choose([position] * batch, logits, [vocab] * batch)

    decode = MethodBatch(methods).decode
    decode(generate)  # warm-up
    start = time.perf_counter()
    for _ in range(calls):
        decode(generate)
    return (time.perf_counter() - start) / (calls * len(slices))


def report_choose_costs(batches: tuple[int, ...] = (1, 8)) -> None:
    """The method layer's per-token cost on realistic slices, free of the model's noise."""
    print(f"\nchoose alone (µs per position; per sample-token in brackets), load average {os.getloadavg()[0]:.1f}:")
    for layout in CHOOSE_LAYOUTS:
        cells = [f"{method} B={b}: {(cost := choose_cost(method, layout, b)) * 1e6:.1f} ({cost / b * 1e6:.1f})"
                 for method in ("greedy", "scale") for b in batches]
        print(f"  {layout:<13} " + "   ".join(cells))


def observations(count: int, policy: str, seed: int = 0) -> list[Observation]:
    """A drifting synthetic scene, so consecutive calls (and SCALE's uncertainty history) differ."""
    base = np.random.default_rng(seed).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    return [Observation(np.roll(base, (3 * i, 5 * i), axis=(0, 1)), INSTRUCTION[policy], np.zeros(7), 1.0, STATE)
            for i in range(count)]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = ArgumentParser(prog="python -m simpler_scale.bench decoding",
                            description=__doc__.splitlines()[0])
    parser.add_argument("--policy", choices=sorted(BENCHES), required=True)
    parser.add_argument("--size", choices=sorted(SIZES), default="tiny")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default=None,
                        help="default: float32 for tiny, bfloat16 for full")
    parser.add_argument("--steps", type=int, default=None, help="timed rounds (calls per variant); "
                        "default 30 tiny, 2 full")
    parser.add_argument("--warmup", type=int, default=None,
                        help="untimed plain calls first (they run every kernel the variants use); default 2 tiny, 1 full")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads; 1 keeps a shared machine from oversubscribing (0: torch's)")
    parser.add_argument("--tokens", type=int, default=None,
                        help="π0-FAST: cap on generated tokens per call (max_decoding_steps); default the model's. "
                             "Random full-size weights rarely stop early, so every call runs to the cap")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help=f"comma-separated subset of {','.join(METHODS)} (greedy is always run; default all)")
    parser.add_argument("--best-of", default="1,2,4,8,16",
                        help="comma-separated N for the best-of-N variants ('' for none)")
    parser.add_argument("--save", action="store_true", help="write the figures as JSON under --out")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="folder for --save (default: benchmarks/)")
    args = parser.parse_args(argv)
    full = args.size == "full"
    args.dtype = args.dtype or ("bfloat16" if full else "float32")
    args.steps = args.steps if args.steps is not None else (2 if full else 30)
    args.warmup = args.warmup if args.warmup is not None else (1 if full else 2)
    if args.steps < 1 or args.warmup < 0 or (args.tokens is not None and args.tokens < 1):
        raise UsageError("--steps and --tokens must be >= 1, --warmup >= 0")
    unknown = sorted(set(args.methods.split(",")) - set(METHODS))
    if unknown:
        raise UsageError(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    args.methods = [name for name in METHODS if name == "greedy" or name in args.methods.split(",")]
    try:
        args.best_of = [int(n) for n in args.best_of.split(",") if n.strip()]
    except ValueError:
        raise UsageError(f"--best-of: {args.best_of!r} is not a comma-separated list of integers") from None
    if any(n < 1 for n in args.best_of):
        raise UsageError("--best-of: every N must be >= 1")
    if args.tokens is not None and args.policy != "pi0fast":
        raise UsageError("--tokens applies to --policy pi0fast only (SpatialVLA always generates 12 tokens, "
                         "OpenVLA 7)")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: torch sees no CUDA device here")
    return args


def peak_memory(device: str) -> int:
    """Bytes: the process's peak RSS on CPU (Linux reports KiB), the allocator's peak since the last reset on CUDA."""
    if device == "cuda":
        return torch.cuda.max_memory_allocated()
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def machine() -> dict:
    return {"platform": platform.platform(), "processor": _cpu_model(), "cpus": os.cpu_count(),
            "load_average": list(os.getloadavg()), "python": platform.python_version(), "torch": torch.__version__,
            "cuda_device": torch.cuda.get_device_name() if torch.cuda.is_available() else None}


def _cpu_model() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    return next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), "")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    config = resolve(args.policy)
    options = {"max_decoding_steps": args.tokens} if args.tokens else {}
    started = time.perf_counter()
    print(f"building {args.policy} {args.size} ({SIZES[args.size]}) on {args.device} in {args.dtype} …", flush=True)
    policy = policies.load(args.policy, SIZES[args.size], device=args.device, dtype=args.dtype, **options)
    build_seconds = time.perf_counter() - started
    build_memory = peak_memory(args.device)
    print(f"built in {build_seconds:.1f} s, peak memory {build_memory / 2**30:.2f} GiB", flush=True)
    if args.size == "full":
        print("NOTE: random weights and stand-in tokenizers (real vocabulary sizes and special ids; the real "
              "tokenizer files are not available offline): timings only, the actions are noise", flush=True)

    timer = ChooseTimer()
    bench = BENCHES[args.policy](policy, timer)
    methods = {name: build_run_method(config, name) for name in args.methods}
    for method in methods.values():
        method.reset(seed=0)
    variants: dict[str, Callable[[Observation], None]] = {"plain": bench.plain}
    variants |= {name: (lambda observation, m=method: bench.call(observation, m)) for name, method in methods.items()}
    for count in args.best_of:
        samplers = [build_run_method(config, "sampling") for _ in range(count)]
        for seed, sampler in enumerate(samplers):
            sampler.reset(seed=seed)
        variants[f"best-of-{count}"] = lambda observation, m=samplers: bench.sample_chunks(observation, m)
    names = list(variants)
    times: dict[str, list[float]] = {name: [] for name in names}
    choose: dict[str, list[float]] = {name: [] for name in names if name != "plain"}
    tokens: dict[str, list[int]] = {name: [] for name in names}
    memory: dict[str, int] = {}
    scenes = observations(args.warmup + args.steps, args.policy)
    for index, observation in enumerate(scenes[: args.warmup]):
        bench.plain(observation)
        print(f"warm-up call {index + 1}/{args.warmup} done, {time.perf_counter() - started:.0f} s so far", flush=True)
    for index, observation in enumerate(scenes[args.warmup:]):
        order = names[index % len(names):] + names[: index % len(names)]
        for name in order:
            if args.device == "cuda":
                torch.cuda.reset_peak_memory_stats()
            start = time.perf_counter()
            variants[name](observation)
            if args.device == "cuda":
                torch.cuda.synchronize()
            elapsed = time.perf_counter() - start
            per_token, count = timer.take()
            memory[name] = max(memory.get(name, 0), peak_memory(args.device))
            times[name].append(elapsed)
            tokens[name].append(bench.generated if name == "plain" else count)
            if name != "plain":
                choose[name].append(per_token)
        print(f"round {index + 1}/{args.steps} done, {time.perf_counter() - started:.0f} s so far", flush=True)

    figures = summarise(times, choose, tokens, memory)
    report(args, figures, build_seconds, build_memory)
    report_choose_costs()
    if args.save:
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / f"decoding-{args.policy}-{args.size}-{args.device}-{args.dtype}.json"
        record = {"benchmark": "decoding", "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
                  "machine": machine(), "device": args.device, "dtype": args.dtype, "threads": torch.get_num_threads(),
                  "policy": args.policy, "size": args.size, "checkpoint": SIZES[args.size],
                  "steps": args.steps, "warmup": args.warmup, "tokens_cap": args.tokens,
                  "build_seconds": build_seconds, "build_peak_memory_bytes": build_memory,
                  "command": " ".join(["python -m simpler_scale.bench decoding", *(sys.argv[2:] if argv is None
                                                                                    else argv)]), **figures}
        path.write_text(json.dumps(record, indent=2) + "\n")
        print(f"saved {path}")
    return 0


def summarise(times, choose, tokens, memory) -> dict:
    variants = {}
    for name, seconds in times.items():
        variants[name] = {
            "median_s": statistics.median(seconds), "p10_s": float(np.percentile(seconds, 10)),
            "p90_s": float(np.percentile(seconds, 90)), "seconds": seconds,
            "tokens_per_call": statistics.fmean(tokens[name]), "peak_memory_bytes": memory[name],
            "choose_s_per_token": statistics.median(choose[name]) if name in choose else None,
        }
    greedy = variants["greedy"]["median_s"]
    ratios = {"greedy/plain": greedy / variants["plain"]["median_s"]}
    ratios |= {f"{name}/greedy": row["median_s"] / greedy for name, row in variants.items()
               if name not in ("plain", "greedy")}
    return {"variants": variants, "ratios": ratios}


def report(args, figures, build_seconds, build_memory) -> None:
    variants, unit = figures["variants"], ("s" if args.size == "full" else "ms")
    scale = 1.0 if unit == "s" else 1e3
    print(f"\n{args.policy} {args.size} on {args.device} ({args.dtype}), {torch.get_num_threads()} threads, "
          f"{args.steps} timed calls per variant after {args.warmup} warm-up call(s); load average "
          f"{os.getloadavg()[0]:.1f}")
    print(f"{'variant':<10} {'median ' + unit:>10} {'p10':>9} {'p90':>9} {'tokens':>7} {'choose µs/token':>16} "
          f"{'peak GiB':>9}")
    for name, row in variants.items():
        per_token = "—" if row["choose_s_per_token"] is None else f"{row['choose_s_per_token'] * 1e6:.1f}"
        print(f"{name:<10} {row['median_s'] * scale:>10.3f} {row['p10_s'] * scale:>9.3f} {row['p90_s'] * scale:>9.3f} "
              f"{row['tokens_per_call']:>7.1f} {per_token:>16} {row['peak_memory_bytes'] / 2**30:>9.2f}")
    for name, ratio in figures["ratios"].items():
        goal = GOALS.get(name)
        verdict = "" if goal is None else (f"  (goal ≈ {goal})" if name == "two-step/greedy"
                                           else f"  (goal <= {goal}: {'OK' if ratio <= goal else 'ABOVE GOAL'})")
        print(f"{name:<16} {ratio:.3f}{verdict}")


if __name__ == "__main__":
    sys.exit(run_command(main))
