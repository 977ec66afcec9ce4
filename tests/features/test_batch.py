"""Many streams in lock step give each stream's own streaming numbers, bit for bit."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from backchannel import ParameterError
from backchannel.features import BatchStreamingExtractor, StreamingExtractor, extract_frames, extract_states

HOP = 400


@pytest.fixture(scope="module")
def audio() -> np.ndarray:
    rng = np.random.default_rng(0)
    rows, steps = 5, 110
    t = np.arange(steps * HOP) / 16000
    x = rng.standard_normal((rows, steps * HOP)) * np.linspace(0.005, 0.3, rows)[:, None]
    x[1] += 0.3 * np.sin(2 * np.pi * 180 * t) * (t % 1.0 < 0.6)  # voiced bursts: pitch and its running peak
    x[3, : 30 * HOP] = 0.0  # silence first
    x[0] += np.where(t < 1.0, 0.9, 0.02) * np.sin(2 * np.pi * 140 * t)  # loud, then quiet: the running peak
    return x.astype(np.float32)


def test_fresh_rows_equal_their_own_streaming_extractors(audio: np.ndarray) -> None:
    rows, steps = audio.shape[0], audio.shape[1] // HOP
    batch = BatchStreamingExtractor(rows=rows)
    singles = [StreamingExtractor() for _ in range(rows)]
    seen = 0
    kept: list[list[np.ndarray]] = [[] for _ in range(rows)]
    frames: list[list[np.ndarray]] = [[] for _ in range(rows)]
    for k in range(steps):
        states, ready = batch.push(audio[:, k * HOP : (k + 1) * HOP])
        for r, ex in enumerate(singles):
            own = ex.push(audio[r, k * HOP : (k + 1) * HOP])
            assert bool(ready[r]) == (len(own) == 1)
            frames[r].append(batch.last_frames[r])
            if len(own):
                np.testing.assert_array_equal(states[r], own[0])
                kept[r].append(states[r])
                seen += 1
    assert seen == rows * (steps - 39)
    for r in range(rows):  # and the batch extractor's on each row's whole recording: a reference of its own
        np.testing.assert_array_equal(np.stack(frames[r]), extract_frames(audio[r]))
        np.testing.assert_array_equal(np.stack(kept[r]), extract_states(audio[r]))


def test_rows_continue_extractors_and_hand_back_to_them(audio: np.ndarray) -> None:
    rows = audio.shape[0]
    singles = [StreamingExtractor() for _ in range(rows)]
    for k in range(50):
        for r, ex in enumerate(singles):
            ex.push(audio[r, k * HOP : (k + 1) * HOP])
    batch = BatchStreamingExtractor.from_states([copy.deepcopy(e.state) for e in singles])
    for k in range(50, 80):
        states, ready = batch.push(audio[:, k * HOP : (k + 1) * HOP])
        assert ready.all()
        for r, ex in enumerate(singles):
            np.testing.assert_array_equal(states[r], ex.push(audio[r, k * HOP : (k + 1) * HOP])[0])
    back = StreamingExtractor.from_state(batch.state(2))
    batch.set_state(0, singles[2].state)  # and a stream moved onto another row goes on there
    for k in range(80, 110):
        states, _ = batch.push(audio[[2, 2, 2, 3, 4], k * HOP : (k + 1) * HOP])
        want = singles[2].push(audio[2, k * HOP : (k + 1) * HOP])
        np.testing.assert_array_equal(back.push(audio[2, k * HOP : (k + 1) * HOP]), want)
        np.testing.assert_array_equal(states[[0, 2]], np.repeat(want, 2, axis=0))


def test_rows_stepped_at_their_own_times_equal_their_own_streaming_extractors(audio: np.ndarray) -> None:
    """The live server's use: each call steps a random subset of rows; a row that is cleared starts afresh."""
    rows, steps = audio.shape[0], audio.shape[1] // HOP
    rng = np.random.default_rng(1)
    batch = BatchStreamingExtractor(rows=2)
    batch.ensure(rows)
    singles = [StreamingExtractor() for _ in range(rows)]
    at = np.zeros(rows, np.int64)
    compared = 0
    kept: dict[int, list[np.ndarray]] = {r: [] for r in range(rows)}
    while (at < steps).any():
        live = np.flatnonzero((at < steps) & (rng.random(rows) < 0.6))
        if not len(live):
            continue
        if at[4] == 60 and 4 in live:  # row 4's stream ends; a new one starts on its row
            batch.clear(4)
            singles[4] = StreamingExtractor()
            first_stream, kept[4] = kept[4], []
        x = np.stack([audio[r, at[r] * HOP : (at[r] + 1) * HOP] for r in live])
        states, ready = batch.push_rows(live, x)
        for j, r in enumerate(live):
            own = singles[r].push(x[j])
            np.testing.assert_array_equal(batch.last_frames[j], singles[r].last_frames[0])
            assert bool(ready[j]) == (len(own) == 1)
            if len(own):
                np.testing.assert_array_equal(states[j], own[0])
                kept[r].append(states[j])
                compared += 1
            at[r] += 1
    assert compared == rows * (steps - 39) - 39  # row 4 waited a second time for its first second
    for r in range(4):  # and the batch extractor's on each row's whole recording
        np.testing.assert_array_equal(np.stack(kept[r]), extract_states(audio[r]))
    np.testing.assert_array_equal(np.stack(first_stream), extract_states(audio[4, : 60 * HOP]))
    np.testing.assert_array_equal(np.stack(kept[4]), extract_states(audio[4, 60 * HOP :]))


def test_a_partial_step_or_a_wrong_shape_is_refused() -> None:
    ex = StreamingExtractor()
    ex.push(np.zeros(100, np.float32))
    with pytest.raises(ParameterError, match="no partial step"):
        BatchStreamingExtractor.from_states([ex.state])
    too_long = dataclasses.replace(StreamingExtractor().state, history=np.zeros((40, 19), np.float32))
    with pytest.raises(ParameterError, match="history must be at most"):
        BatchStreamingExtractor(rows=1).set_state(0, too_long)
    with pytest.raises(ParameterError, match="samples must be"):
        BatchStreamingExtractor(rows=2).push(np.zeros((2, 10), np.float32))


def test_rows_out_of_range_or_repeated_are_refused() -> None:
    """The compiled step indexes rows without bounds checks: a bad row is refused before it gets there."""
    batch = BatchStreamingExtractor(rows=3)
    for rows, message in (([3], "must lie in"), ([-1], "must lie in"), ([1, 1], "distinct")):
        with pytest.raises(ParameterError, match=message):
            batch.push_rows(np.array(rows), np.zeros((len(rows), HOP), np.float32))
    assert (batch._frames_seen == 0).all()  # nothing was stepped
