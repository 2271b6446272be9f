"""Our FAST tokenizer against the published processor's outputs (fixture A) and its own guarantees."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest
from scipy.fft import idct

from policies.pi0fast import FASTTokenizer
from tests.conftest import shared_path

T, D = 5, 7


@pytest.fixture(scope="module")
def reference() -> dict:
    return json.loads(shared_path("fixtures", "pi0fast-tiny-a", "fast_reference.json").read_text())


@pytest.fixture(scope="module")
def arrays() -> dict:
    return dict(np.load(shared_path("fixtures", "pi0fast-tiny-a", "fast_reference.npz")))


@pytest.fixture()
def tokenizer() -> FASTTokenizer:
    return FASTTokenizer.from_pretrained(shared_path("fixtures", "pi0fast-tiny-a", "fast_tokenizer"))


def smooth_chunks(rng: np.random.Generator, n: int, t: int = 8, d: int = 4) -> np.ndarray:
    """Quadratic-in-time motions in about [-1, 1], like normalised robot deltas."""
    time = np.linspace(0.0, 1.0, t)[None, :, None]
    a, b, c = rng.uniform(-0.6, 0.6, size=(3, n, 1, d))
    return a + b * time + c * time**2


def test_saved_config_is_read(tokenizer, reference):
    assert (tokenizer.scale, tokenizer.min_token, tokenizer.vocab_size) == (10, reference["min_token"], 1024)
    assert tokenizer.bpe_vocab_size == reference["bpe_actual_vocab_len"] == 707
    # The BPE can spell only symbols it saw: the fitted range [0, 68] minus the values that never occurred.
    assert tokenizer.alphabet.min() == 0
    assert tokenizer.alphabet.max() == reference["fit_quantized_max"] - reference["min_token"]


def test_cases_give_identical_ids_and_decodes(tokenizer, reference):
    for case in reference["cases"]:
        chunk = np.array(case["chunk"])
        assert tokenizer.quantize(chunk).tolist() == case["dct_quantized"]
        assert tokenizer.symbols(chunk).tolist() == case["pre_bpe_symbols"]
        assert tokenizer.encode(chunk) == case["bpe_ids"], case["index"]
        np.testing.assert_allclose(tokenizer.decode(case["bpe_ids"], T, D), case["decoded"], rtol=0, atol=1e-12)
    assert tokenizer.counts.clipped == 0 and tokenizer.counts.failures == 0


def test_batch_matches_the_reference_call(tokenizer, reference, arrays):
    assert [tokenizer.encode(chunk) for chunk in arrays["test_chunks"][:3]] == reference["batch_call_first3"]


def test_malformed_sequences_decode_as_the_reference_and_are_counted(tokenizer, reference, caplog):
    with caplog.at_level(logging.WARNING, logger="policies.pi0fast.fast_tokenizer"):
        for case in reference["malformed"]:
            np.testing.assert_allclose(tokenizer.decode(case["ids"], T, D), case["decoded"], rtol=0, atol=1e-12)
    zeros = [c for c in reference["malformed"] if c["all_zero"]]
    assert tokenizer.counts.failures == len(zeros) == 6
    assert tokenizer.counts.dropped_ids == 1  # id 712 of "id_beyond_trained_vocab_appended": beyond the 707 trained
    assert sum("returning zeros" in r.getMessage() for r in caplog.records) == 6
    assert any("outside the vocabulary" in r.getMessage() for r in caplog.records)


def test_stress_cases_clip_where_the_reference_silently_drops(tokenizer, reference):
    """The intentional difference: out-of-range coefficients are moved into the representable set and counted,
    so the chunk still decodes; the reference drops them and decodes to zeros."""
    for case in reference["stress"]:
        chunk = np.array(case["chunk"])
        # The reference's ids really are short: strict decoding of them gives its zeros (and counts a failure).
        failures = tokenizer.counts.failures
        np.testing.assert_array_equal(tokenizer.decode(case["bpe_ids"], T, D), np.zeros((T, D)))
        assert tokenizer.counts.failures == failures + 1
        raw = np.array(case["pre_bpe_symbols"])  # the reference's symbols (clipped at 0 below, not above)
        unrepresentable = ~np.isin(np.array(tokenizer.quantize(chunk)).ravel() - tokenizer.min_token,
                                   tokenizer.alphabet)
        clipped = tokenizer.counts.clipped
        ids = tokenizer.encode(chunk)
        assert ids != case["bpe_ids"]
        assert tokenizer.counts.clipped == clipped + int(unrepresentable.sum()) > clipped
        symbols = tokenizer.symbols(chunk)
        assert np.isin(symbols, tokenizer.alphabet).all()
        np.testing.assert_array_equal(symbols[~unrepresentable], raw[~unrepresentable])
        assert symbols.max() <= tokenizer.alphabet.max()
        # Our ids decode to exactly the moved coefficients: nothing is lost.
        expected = idct((symbols + tokenizer.min_token).reshape(T, D) / tokenizer.scale, axis=0, norm="ortho")
        np.testing.assert_allclose(tokenizer.decode(ids, T, D), expected, rtol=0, atol=1e-12)


def test_fit_reproduces_the_published_processor(arrays):
    saved = json.loads(shared_path("fixtures", "pi0fast-tiny-a", "fast_tokenizer", "bpe_tokenizer",
                                   "tokenizer.json").read_text())
    fitted = FASTTokenizer.fit(arrays["fit_chunks"], vocab_size=1024, scale=10)
    assert fitted.min_token == -40
    assert json.loads(fitted.bpe.to_str()) == saved


def test_both_folder_layouts_and_save_round_trip(tmp_path, arrays, reference):
    source = shared_path("fixtures", "pi0fast-tiny-a", "fast_tokenizer")
    flat = tmp_path / "published_layout"  # physical-intelligence/fast: the BPE files beside the processor config
    flat.mkdir()
    shutil.copy(source / "processor_config.json", flat)
    for name in ("tokenizer.json", "tokenizer_config.json"):
        shutil.copy(source / "bpe_tokenizer" / name, flat)
    saved = tmp_path / "saved"
    FASTTokenizer.from_pretrained(flat).save_pretrained(saved)
    assert (saved / "bpe_tokenizer" / "tokenizer.json").is_file()
    for folder in (flat, saved):
        loaded = FASTTokenizer.from_pretrained(folder)
        assert [loaded.encode(c) for c in arrays["test_chunks"]] == [c["bpe_ids"] for c in reference["cases"]]


def test_round_trip_within_the_quantisation_bound():
    """|error| ≤ 0.5/scale per DCT coefficient, carried through the orthonormal IDCT: |e_t| ≤ Σ_k |C_tk|·0.5/scale."""
    rng = np.random.default_rng(1)
    held_out = smooth_chunks(rng, 40)
    scale = 10.0
    tokenizer = FASTTokenizer.fit(np.concatenate([smooth_chunks(rng, 400), held_out]), vocab_size=2048, scale=scale)
    inverse = idct(np.eye(held_out.shape[1]), axis=0, norm="ortho")  # column k = IDCT of the k-th unit coefficient
    bound = np.abs(inverse).sum(axis=1)[:, None] * 0.5 / scale
    for chunk in held_out:
        error = tokenizer.decode(tokenizer.encode(chunk), *chunk.shape) - chunk
        assert (np.abs(error) <= bound + 1e-12).all()
    assert tokenizer.counts.clipped == 0 and tokenizer.counts.failures == 0
    assert tokenizer.bpe_vocab_size <= 2048


def test_two_byte_symbols_round_trip_and_split_bytes_fail(caplog):
    """With a range over 128 symbols some characters take two UTF-8 bytes; ids that split one decode to zeros."""
    rng = np.random.default_rng(2)
    chunks = smooth_chunks(rng, 300)
    tokenizer = FASTTokenizer.fit(chunks, vocab_size=2048, scale=60.0)
    assert tokenizer.alphabet.max() >= 128
    for chunk in chunks[:20]:
        np.testing.assert_allclose(tokenizer.decode(tokenizer.encode(chunk), *chunk.shape), chunk, atol=0.05)
    lead_byte = next(i for i in range(tokenizer.bpe_vocab_size) if "\ufffd" in tokenizer.bpe.decode([i]))
    with caplog.at_level(logging.WARNING, logger="policies.pi0fast.fast_tokenizer"):
        np.testing.assert_array_equal(tokenizer.decode([lead_byte], 8, 4, relaxed=True), np.zeros((8, 4)))
    assert tokenizer.counts.failures == 1 and "valid UTF-8" in caplog.text


def test_relaxed_decoding_pads_and_truncates(tokenizer, reference):
    ids = reference["cases"][0]["bpe_ids"]
    full = tokenizer.decode(ids, T, D)
    short = tokenizer.decode(ids[:-1], T, D, relaxed=True)
    long = tokenizer.decode(ids + ids[:3], T, D, relaxed=True)
    np.testing.assert_allclose(long, full, atol=1e-12)
    assert not np.allclose(short, 0) and short.shape == (T, D)
    assert (tokenizer.counts.padded, tokenizer.counts.truncated, tokenizer.counts.failures) == (1, 1, 0)


def test_bad_inputs_are_clear_errors(tokenizer, tmp_path):
    with pytest.raises(ValueError, match=r"\(T, D\)"):
        tokenizer.encode(np.zeros(7))
    with pytest.raises(ValueError, match="finite"):
        tokenizer.encode(np.full((T, D), np.nan))
    with pytest.raises(ValueError, match="time_horizon and action_dim"):
        tokenizer.decode([1, 2, 3])
    with pytest.raises(FileNotFoundError, match=r"processor_config\.json"):
        FASTTokenizer.from_pretrained(tmp_path)
    with pytest.raises(ValueError, match="vocab_size 8 is smaller"):
        FASTTokenizer.fit(smooth_chunks(np.random.default_rng(0), 5), vocab_size=8)
    with pytest.raises(ValueError, match="at least one"):
        FASTTokenizer.fit([])
