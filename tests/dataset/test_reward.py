"""Actions, connection events and the pace, on hand-made dialogs and against the simulator's own count."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backchannel import ParameterError
from backchannel.corpus import AudioSource, Dialog, Event, Speaker, read_corpus
from backchannel.dataset import RewardConfig, actions_of, ce_per_step, connection_events, pace
from backchannel.sim import HIDDEN, SimConfig, simulate_corpus


def speaker(name: str, *events: tuple[str, float, float]) -> Speaker:
    evs = tuple(
        sorted((Event(k, a, b, "test") for k, a, b in events), key=lambda e: e.start)  # type: ignore[arg-type]
    )
    return Speaker(name, AudioSource(Path("x.wav")), evs)


def test_pace_windows_closed_form() -> None:
    ce = np.zeros(100, np.int64)
    ce[[10, 20, 50]] = 1
    c = RewardConfig(window_s=0.5)  # 20 steps of 25 ms
    future = pace(ce, step_s=0.025, config=c)
    assert future[0] == pytest.approx(1 / 0.5) and future[5] == pytest.approx(2 / 0.5)  # steps 10 and 20 ahead
    assert future[21] == pytest.approx(0.0) and future[40] == pytest.approx(2.0)
    past = pace(ce, step_s=0.025, config=RewardConfig(window_s=0.5, alignment="past"))
    assert (
        past[9] == 0
        and past[10] == pytest.approx(2.0)
        and past[29] == pytest.approx(4.0)
        and past[30] == pytest.approx(2.0)
    )
    centered = pace(ce, step_s=0.025, config=RewardConfig(window_s=0.5, alignment="centered"))
    assert centered[50] == pytest.approx(2.0) and centered[61] == 0
    assert future[-1] == 0  # truncated at the end: nothing is invented


def test_actions_mark_every_step_a_laugh_overlaps() -> None:
    s = speaker("A", ("laugh", 0.030, 0.100), ("laugh", 0.5, 0.5))
    a = actions_of(s, n_steps=30, step_s=0.025)
    assert np.flatnonzero(a).tolist() == [1, 2, 3, 20]


def test_connection_event_kinds() -> None:
    a = speaker(
        "A",
        ("utterance", 0.0, 2.0),
        ("utterance", 5.0, 6.0),
        ("gaze", 1.0, 3.0),
        ("laugh", 3.0, 3.5),
        ("laugh", 4.0, 4.5),
        ("nod", 2.5, 3.0),
    )
    b = speaker(
        "B",
        ("utterance", 2.3, 4.0),
        ("utterance", 8.0, 9.0),
        ("gaze", 2.0, 2.5),
        ("gaze", 2.8, 4.0),
        ("smile", 1.0, 2.0),
    )
    d = Dialog("d", "s", (a, b))
    assert RewardConfig().whose == "environment"  # the user's engagement is the default reward
    ev = connection_events(d, environment="A", agent="B", config=RewardConfig(whose="both"))
    assert ev["adjacency_pair"] == [2.3]  # 5.0 is 1 s after B's turn: too late; 8.0 is 2 s after A's
    assert ev["mutual_gaze"] == [2.0, 2.8]
    assert ev["laugh"] == [3.0]  # 4.0 resumes within 0.75 s of 3.5: the same laugh
    assert ev["nod"] == [2.5] and ev["smile"] == [1.0]
    only_env = connection_events(d, environment="A", agent="B", config=RewardConfig(whose="environment"))
    assert only_env["smile"] == [] and only_env["nod"] == [2.5]
    counts = ce_per_step(ev, step_s=0.025, n_steps=400)
    assert counts.sum() == 6 and counts[92] == 1  # 2.3 s is step 92


def test_bad_reward_configs() -> None:
    with pytest.raises(ParameterError, match="kinds"):
        RewardConfig(kinds=("gaze_at_objects",))
    with pytest.raises(ParameterError, match="alignment"):
        RewardConfig(alignment="sideways")  # type: ignore[arg-type]
    assert RewardConfig.from_dict(RewardConfig(window_s=10).to_dict()) == RewardConfig(window_s=10)


def test_connection_events_from_the_corpus_equal_the_simulators_own(tmp_path: Path) -> None:
    """The dataset's definitions, applied to the recorded events, count exactly what the world counted."""
    simulate_corpus(tmp_path / "c", config=SimConfig(dialogs=4, sessions=2, minutes=2.0), seed=9, workers=2)
    corpus = read_corpus(tmp_path / "c")
    total = 0
    for d in corpus:
        truth = np.load(tmp_path / "c" / HIDDEN / f"{d.id}.npz")["ce"]
        a, b = d.speakers
        for env, agent in ((a, b), (b, a)):
            mine = ce_per_step(
                connection_events(d, environment=env.id, agent=agent.id, config=RewardConfig(whose="both")),
                step_s=0.025,
                n_steps=len(truth),
            )
            np.testing.assert_array_equal(mine, truth)
        total += int(truth.sum())
    assert total > 100
