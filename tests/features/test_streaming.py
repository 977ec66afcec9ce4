"""Streaming equals batch: the same states whatever the chunking, each as soon as its step ends."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from backchannel import FeatureConfig, StreamingExtractor, extract_frames, extract_states


def stream(y: np.ndarray, sizes: list[int], config: FeatureConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    ex = StreamingExtractor(config)
    states, frames = [], []
    i = 0
    k = 0
    while i < len(y):
        n = sizes[k % len(sizes)]
        states.append(ex.push(y[i : i + n]))
        frames.append(ex.last_frames)
        i += n
        k += 1
    return np.concatenate(states), np.concatenate(frames)


def assert_close_to_batch(streamed: np.ndarray, batch: np.ndarray) -> None:
    """Max abs difference <= 1e-4 of each feature's scale (its spread over the batch)."""
    assert streamed.shape == batch.shape
    scale = np.maximum(batch.max(axis=0) - batch.min(axis=0), np.abs(batch).max(axis=0) * 1e-3) + 1e-6
    worst = np.max(np.abs(streamed - batch) / scale, axis=0)
    assert worst.max() <= 1e-4, f"column {int(np.argmax(worst))} differs by {worst.max():.2e} of its scale"


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(st.one_of(st.integers(1, 50), st.integers(51, 2000), st.integers(2001, 40000)), min_size=1, max_size=12),
    st.integers(0, 3),
)
def test_streaming_equals_batch_over_random_chunkings(
    speech: np.ndarray, laugh: np.ndarray, noise: np.ndarray, sizes: list[int], which: int
) -> None:
    y = [speech[: 16000 * 4], laugh, noise, np.concatenate([laugh, speech[16000 * 5 : 16000 * 7]])][which]
    streamed_states, streamed_frames = stream(y, sizes)
    assert_close_to_batch(streamed_frames, extract_frames(y))
    assert_close_to_batch(streamed_states, extract_states(y))


def test_one_sample_at_a_time(speech: np.ndarray) -> None:
    y = speech[16000 : 16000 + 16000 + 4000]
    streamed, _ = stream(y, [1])
    assert_close_to_batch(streamed, extract_states(y))


@pytest.mark.parametrize("sizes", [[16000 * 6], [400], [1, 399, 7000, 3]])
def test_streaming_is_bitwise_batch(speech: np.ndarray, sizes: list[int]) -> None:
    """Stronger than the 1e-4 bound: every per-frame sum runs in a fixed order whatever the block
    size (no BLAS), so streamed numbers are the batch numbers exactly."""
    y = speech[: 16000 * 6]
    streamed_states, streamed_frames = stream(y, sizes)
    np.testing.assert_array_equal(streamed_frames, extract_frames(y))
    np.testing.assert_array_equal(streamed_states, extract_states(y))


def test_each_state_is_emitted_when_its_step_ends() -> None:
    config = FeatureConfig()
    ex = StreamingExtractor(config)
    hop = config.hop_length
    y = np.random.default_rng(3).standard_normal(hop * 45).astype(np.float32) * 0.1
    counts = []
    for step in range(45):
        counts.append(ex.push(y[step * hop : (step + 1) * hop - 1]).shape[0])  # one sample short
        counts.append(ex.push(y[(step + 1) * hop - 1 : (step + 1) * hop]).shape[0])  # completes the step
    short, complete = counts[0::2], counts[1::2]
    assert sum(short) == 0
    assert complete == [0] * 39 + [1] * 6
    assert ex.steps == 45


def test_reset_starts_a_new_recording(speech: np.ndarray) -> None:
    ex = StreamingExtractor()
    ex.push(speech[:20000])
    ex.reset()
    y = speech[30000:60000]
    np.testing.assert_array_equal(ex.push(y), extract_states(y))


@pytest.mark.parametrize("rate", [8000, 16000])
def test_a_reset_extractor_equals_a_fresh_one(speech: np.ndarray, rate: int) -> None:
    """reset() forgets the resampler's history too: a reset stream gives exactly a fresh one's states."""
    import soxr

    y = soxr.resample(speech[: 16000 * 4], 16000, rate).astype(np.float32) if rate != 16000 else speech[: 16000 * 4]
    chunks = [y[i : i + 333] for i in range(0, len(y), 333)]
    ex = StreamingExtractor(input_rate=rate)
    fresh = np.concatenate([ex.push(c) for c in chunks])
    ex.push(speech[16000 * 5 : 16000 * 6][: len(y) // 4])
    ex.reset()
    again = np.concatenate([ex.push(c) for c in chunks])
    assert again.shape == fresh.shape
    np.testing.assert_array_equal(again, fresh)


def test_resampling_stream_tracks_resampled_batch(speech: np.ndarray) -> None:
    """At another input rate the stream goes through libsoxr's streaming resampler: equal up to its
    edge behaviour, so compared away from the start and end."""
    import soxr

    y8 = soxr.resample(speech[: 16000 * 5], 16000, 8000).astype(np.float32)
    ex = StreamingExtractor(input_rate=8000)
    streamed = np.concatenate([ex.push(y8[i : i + 333]) for i in range(0, len(y8), 333)])
    batch = extract_states(soxr.resample(y8, 8000, 16000).astype(np.float32))
    n = min(len(streamed), len(batch))
    assert n >= len(batch) - 2
    mfcc_means = [i * 11 for i in range(13)]
    np.testing.assert_allclose(streamed[20 : n - 5][:, mfcc_means], batch[20 : n - 5][:, mfcc_means], atol=0.5)


def test_a_copy_mid_stream_goes_on_as_the_original(speech: np.ndarray) -> None:
    """A copy (deepcopy or pickle, as the simulator's snapshots take) carries the stream, not its step cache."""
    import copy
    import pickle

    hop = 400
    original, alone = StreamingExtractor(), StreamingExtractor()
    for at in range(0, 60 * hop, hop):  # one step per push: the row of the fused step follows the stream
        original.push(speech[at : at + hop])
        alone.push(speech[at : at + hop])
    copies = [copy.deepcopy(original), pickle.loads(pickle.dumps(original))]
    assert all(c._row is None for c in copies)
    for at in range(60 * hop, 120 * hop, hop):
        want = alone.push(speech[at : at + hop])
        for ex in [original, *copies]:
            np.testing.assert_array_equal(ex.push(speech[at : at + hop]), want)


@pytest.mark.parametrize(
    "config",
    [
        FeatureConfig(pitch_decimation=1, f0_max=500.0),
        FeatureConfig(mel_scale="htk", mel_norm="none", n_mels=26, n_fft=1024),
    ],
    ids=["no-decimation", "htk-1024"],
)
def test_one_step_pushes_are_bitwise_batch_for_other_configs(speech: np.ndarray, config: FeatureConfig) -> None:
    """The one-step path (the fused batch step) under configs other than the default."""
    y = speech[: 16000 * 3]
    streamed_states, streamed_frames = stream(y, [config.hop_length], config)
    np.testing.assert_array_equal(streamed_frames, extract_frames(y, config=config))
    np.testing.assert_array_equal(streamed_states, extract_states(y, config=config))
