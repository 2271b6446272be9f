"""The per-step table: its rows and declared schema, p_max, and the store's crash safety (kill -9, then resume)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch

import policies
from simpler_scale.core.methods import build_method
from simpler_scale.core.traces import StepRecord, StepTrace, TokenTrace, p_max_mean
from simpler_scale.core.vocab import VocabSlice
from simpler_scale.evaluation.config import build_run_method, resolve
from simpler_scale.results.episodes import ResultsStore
from simpler_scale.results.folder import STEPS_FOLDER
from simpler_scale.results.steps import STEPS_SCHEMA, TOKEN_COLUMNS, StepsStore, part_name, read_steps
from tests.evaluation.commands import SHORT_EPISODE, wait_for
from tests.policies.test_methods_on_policies import observations

EPISODE = {"policy": "spatialvla", "checkpoint": "tiny", "method": "scale", "task": "carrot", "episode_id": 3,
           "seed": 1}


def info(step: int, success: bool = False, grasping: bool = False) -> dict:
    return {"success": success, "src_on_target": success, "is_src_obj_grasped": grasping,
            "consecutive_grasp": False, "grasping": grasping, "elapsed_steps": step + 1}


def token(position: int, u: float, p_max: float, active: bool = True, tau: float | None = 0.3) -> TokenTrace:
    return TokenTrace(position=position, factor="translation", token_id=100 + position, u=u, tau=tau,
                      active=active, p_max=p_max)


def records(count: int, call_every: int = 1, offset: float = 0.0) -> list[StepRecord]:
    """An episode whose model is called every ``call_every`` steps, with two tokens per call (the second inactive)."""
    steps = []
    for step in range(count):
        trace = None
        if step % call_every == 0:
            trace = StepTrace(gamma=1.0 + step / 100, tokens=[token(0, step + offset, 0.5), token(1, 9.0, 0.9, False,
                                                                                             None)],
                              u=step + offset, ema=step / 2, delta=step / 4)
        steps.append(StepRecord(step, trace, np.arange(7, dtype=np.float64) + step, info(step, step == count - 1)))
    return steps


def test_rows_hold_every_step_with_its_trace_tokens_action_and_flags(tmp_path):
    StepsStore(tmp_path, done=[]).write(EPISODE, records(6, call_every=3))
    frame = pd.read_parquet(tmp_path / STEPS_FOLDER)
    assert list(frame.columns) == STEPS_SCHEMA.names
    assert frame["step"].tolist() == list(range(6)) and (frame["episode_id"] == 3).all()
    assert frame["model_call"].tolist() == [True, False, False, True, False, False]
    calls, queued = frame[frame["model_call"]], frame[~frame["model_call"]]
    assert calls["u"].tolist() == [0.0, 3.0] and calls["gamma"].tolist() == [1.0, 1.03]
    assert calls["ema"].tolist() == [0.0, 1.5] and calls["delta"].tolist() == [0.0, 0.75]
    assert queued[["u", "ema", "delta", "gamma"]].isna().all().all()
    assert queued["token_u"].isna().all()
    assert list(calls.iloc[1]["token_u"]) == [3.0, 9.0] and list(calls.iloc[1]["token_p_max"]) == [0.5, 0.9]
    assert list(calls.iloc[1]["token_active"]) == [True, False]
    assert calls.iloc[1]["token_tau"][0] == 0.3 and np.isnan(calls.iloc[1]["token_tau"][1])  # greedy: no τ
    assert frame.loc[4, ["action_x", "action_gripper"]].tolist() == [4.0, 10.0]
    assert frame["success"].tolist() == [False] * 5 + [True]
    assert frame["elapsed_steps"].tolist() == list(range(1, 7))
    tokens = frame.explode(["token_position", "token_u", "token_p_max", "token_tau", "token_active",
                            "token_factor", "token_id"])  # the long per-token table, as documented
    assert len(tokens.dropna(subset=["token_u"])) == 4


def test_p_max_mean_is_over_active_tokens_of_model_calls_only():
    traces = [StepTrace(1.0, [token(0, 1.0, 0.2), token(1, 1.0, 0.9, active=False)]), None,
              StepTrace(1.0, [token(0, 1.0, 0.6)])]
    assert p_max_mean(traces) == pytest.approx(0.4)
    assert p_max_mean([None, StepTrace(1.0)]) is None  # the scripted expert: no call, no value


def test_token_trace_p_max_is_the_top_probability_over_the_positions_slice():
    method = build_method("greedy")
    logits = torch.tensor([5.0, 0.0, 1.0, 2.0, 30.0])  # the argmax over the full vocabulary lies outside the slice
    vocab = VocabSlice("translation", 0, 4)

    def generate(choose):
        return [choose(0, logits, vocab)]

    _, trace = method.decode(generate)
    expected = float(torch.softmax(logits[:4], -1).max())
    assert trace.tokens[0].p_max == pytest.approx(expected) and expected < 1.0


def real_rollout(name: str, count: int) -> list[StepRecord]:
    policy = policies.load(name, "tiny")
    method = build_run_method(resolve(name), "scale")
    method.reset(0)
    policy.reset()
    steps = []
    for t, observation in enumerate(observations(count)):
        step = policy.act_batch([observation], [method])
        steps.append(StepRecord(t, step.traces[0], step.actions[0], info(t)))
    return steps


def test_every_policy_writes_the_one_declared_schema(tmp_path):
    store = StepsStore(tmp_path, done=[])
    episodes = {"spatialvla": real_rollout("spatialvla", 3), "pi0fast": real_rollout("pi0fast", 5),
                "scripted": [StepRecord(t, None, np.zeros(7), info(t)) for t in range(3)]}  # the expert calls no model
    for episode_id, (name, steps) in enumerate(episodes.items()):
        path = store.write({**EPISODE, "policy": name, "episode_id": episode_id}, steps)
        assert pq.read_schema(path).equals(STEPS_SCHEMA), name
    frame = read_steps(tmp_path)
    calls = frame.groupby("policy")["model_call"].sum()
    assert calls["spatialvla"] == 3 and calls["pi0fast"] == 2 and calls["scripted"] == 0  # π0-FAST: a 4-step chunk
    for name in ("spatialvla", "pi0fast"):
        rows = frame[(frame["policy"] == name) & frame["model_call"]]
        assert rows["u"].notna().all() and rows["gamma"].notna().all()
        assert all(len(p) and ((p > 0) & (p <= 1)).all() for p in rows["token_p_max"])


def test_opening_removes_parts_without_a_row_and_temp_files_and_a_redo_replaces_its_part(tmp_path):
    store = StepsStore(tmp_path, done=[])
    store.write(EPISODE, records(4))
    store.write({**EPISODE, "episode_id": 4}, records(4))  # killed before its row was appended
    temp = tmp_path / STEPS_FOLDER / f".{part_name('carrot', 5, 1)}.123.tmp"
    temp.write_bytes(b"PAR1 torn")
    reopened = StepsStore(tmp_path, done=[("carrot", 3, 1)])
    assert sorted(p.name for p in (tmp_path / STEPS_FOLDER).iterdir()) == [part_name("carrot", 3, 1)]
    reopened.write(EPISODE, records(4, offset=100.0))  # a redo of the same episode
    frame = read_steps(tmp_path)
    assert len(frame) == 4 and frame["u"].tolist() == [100.0, 101.0, 102.0, 103.0]


def test_an_empty_store_reads_as_an_empty_table_with_every_column(tmp_path):
    StepsStore(tmp_path, done=[])
    frame = read_steps(tmp_path)
    assert frame.empty and list(frame.columns) == STEPS_SCHEMA.names


WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from simpler_scale.core.methods import StepTrace, TokenTrace
    from simpler_scale.results.episodes import ResultsStore
    from simpler_scale.evaluation.worker import StepRecord
    from simpler_scale.results.steps import StepsStore

    run_dir, episodes, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    results = ResultsStore(run_dir)
    done = results.done_keys()
    store = StepsStore(run_dir, done)
    info = dict(success=False, src_on_target=False, is_src_obj_grasped=False, consecutive_grasp=False,
                grasping=False, elapsed_steps=0)
    tokens = [TokenTrace(k, "fast", k, 1.0, 0.3, True, 0.5) for k in range(40)]
    for episode_id in range(episodes):
        if ("carrot", episode_id, 0) in done:
            continue
        row = dict(policy="pi0fast", checkpoint="tiny", method="scale", task="carrot", episode_id=episode_id, seed=0)
        records = [StepRecord(t, StepTrace(1.0, tokens, u=float(t), ema=0.0, delta=0.0), np.zeros(7), info)
                   for t in range(steps)]
        store.write(row, records)  # the driver's order: the steps, then the row
        results.append({**row, **dict.fromkeys(("config_hash", "success", "first_success_step", "any_grasped",
                        "any_consecutive_grasp", "steps", "model_calls", "u_mean", "u_max", "gamma_mean", "p_max_mean",
                        "decode_failures", "sim_seconds", "policy_seconds", "record_seconds", "asset_source")),
                        "success": False})
        print("done", episode_id, flush=True)
""")


@pytest.mark.slow
def test_kill_9_at_any_moment_leaves_a_readable_table_and_resume_gives_each_step_once(tmp_path):
    episodes, steps = 12, 3000
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    run_dir = tmp_path / "run"
    rng = np.random.default_rng(0)
    kills = 0
    while kills < 6:
        process = subprocess.Popen([sys.executable, str(script), str(run_dir), str(episodes), str(steps)],
                                   stdout=subprocess.PIPE, text=True)
        assert process.stdout.readline().startswith("done") or process.wait() == 0
        time.sleep(rng.uniform(0.0, 0.4))  # somewhere inside the next episodes' writes
        if process.poll() is not None:
            break
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
        kills += 1
        pd.read_parquet(run_dir / STEPS_FOLDER)  # readable after every kill
    final = subprocess.run([sys.executable, str(script), str(run_dir), str(episodes), str(steps)],
                           capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stderr
    done = ResultsStore(run_dir).done_keys()
    assert done == {("carrot", e, 0) for e in range(episodes)}
    frame = read_steps(run_dir)
    assert not frame.duplicated(["task", "episode_id", "seed", "step"]).any()
    assert len(frame) == episodes * steps
    assert (frame.groupby("episode_id")["step"].apply(list) == [list(range(steps))] * episodes).all()
    assert kills >= 3, "the writer finished before it could be interrupted enough times"


@pytest.mark.sim
def test_the_steps_of_an_episode_do_not_depend_on_the_batch_size(tmp_path):
    """Tiny SpatialVLA with SCALE on two carrot episodes, one at a time and as one batch of 2: the same rows and the
    same step tables."""
    from tests.evaluation.test_worker import assert_rows_equal, play_both_ways

    sequential, batched = play_both_ways("spatialvla", "scale", batch_size=2)
    assert_rows_equal(sequential, batched)
    tables = {}
    for batch_size, results in ((1, sequential), (2, batched)):
        store = StepsStore(tmp_path / f"b{batch_size}", done=[])
        for result in results:
            store.write(result.row, result.steps)
            assert p_max_mean(s.trace for s in result.steps) == result.row["p_max_mean"]
        tables[batch_size] = read_steps(tmp_path / f"b{batch_size}")
    assert len(tables[1]) == 2 * SHORT_EPISODE and tables[1]["model_call"].all()
    tokens = {b: table.explode(list(TOKEN_COLUMNS), ignore_index=True).infer_objects() for b, table in tables.items()}
    assert tokens[2]["token_id"].tolist() == tokens[1]["token_id"].tolist()  # the same decisions, token by token
    # a batched forward pass is not bitwise equal to B single ones: its float32 sums may differ in the last digits
    pd.testing.assert_frame_equal(tokens[2], tokens[1], check_exact=False, rtol=1e-5, atol=1e-4)


@pytest.mark.sim
@pytest.mark.slow
def test_a_real_run_killed_mid_way_resumes_with_every_step_once(tmp_path):
    """The scripted expert on shortened cube episodes 0-2: kill -9 after the first episode, resume, read the table."""
    out = tmp_path / "run"
    args = [sys.executable, "-m", "simpler_scale.run", "--policy", "scripted", "--tasks", "cube", "--episodes", "0:3",
            "--set", f"env.max_steps={SHORT_EPISODE}", "--out", str(out), "--no-progress"]
    process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    wait_for(f"a finished episode in {out}", lambda: ResultsStore(out).rows(), process)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    finished = ResultsStore(out).rows()
    assert 1 <= len(finished) < 3
    pd.read_parquet(out / STEPS_FOLDER)  # readable right after the kill
    result = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    rows = ResultsStore(out).rows()
    assert sorted(r["episode_id"] for r in rows) == [0, 1, 2] and rows[: len(finished)] == finished
    frame = pd.read_parquet(out / STEPS_FOLDER)
    assert len(frame) == 3 * SHORT_EPISODE and not frame.duplicated(["task", "episode_id", "seed", "step"]).any()
    assert sorted(p.name for p in (out / STEPS_FOLDER).iterdir()) == [part_name("cube", e, 0) for e in range(3)]
    assert not frame["model_call"].any() and frame[["u", "gamma", "token_u"]].isna().all().all()
    assert all(pq.read_schema(p).equals(STEPS_SCHEMA) for p in (out / STEPS_FOLDER).iterdir())
    episodes = pd.read_parquet(out / "episodes.parquet")
    last = frame[frame["step"] == SHORT_EPISODE - 1].set_index("episode_id")["success"]
    assert (episodes.set_index("episode_id")["success"] == last).all() and episodes["p_max_mean"].isna().all()
