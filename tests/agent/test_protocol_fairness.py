"""The batcher's fair shares: a session's backlog is stepped a share per round, so a real-time session's
step submitted meanwhile is decided in the next round, not after the backlog (issue 31, item 5).
Checked by the order of rounds, never by a clock."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np

from agent_fixtures import user_audio
from backchannel.agent import load_agent_model
from backchannel.agent._protocol import SHARE_STEPS, Batcher


def test_a_backlog_takes_its_turn_and_decides_as_if_stepped_alone(runs: dict[str, Path]) -> None:
    model = load_agent_model(runs["mlp"])
    hop = model.features.hop_length
    backlog = user_audio(runs["wav"], 1.2)[: 48 * hop].reshape(48, hop)  # 48 steps: past the first state
    one = backlog[:1].copy()

    async def scenario() -> tuple[list[tuple[str, int, Any]], Any]:
        batcher = Batcher(model)
        free, live, alone = batcher.take_row(), batcher.take_row(), batcher.take_row()
        events: list[tuple[str, int, Any]] = []

        def record(name: str) -> Any:
            return lambda result: events.append((name, batcher.rounds, result))

        batcher.submit(free, backlog, record("free"))
        await asyncio.sleep(0)  # one turn of the loop: the first round runs
        batcher.submit(live, one, record("live"))
        while len(events) < 2:
            await asyncio.sleep(0)
        return events, batcher.step_now([(alone, backlog)])[0]

    events, reference = asyncio.run(scenario())
    assert [(name, rounds) for name, rounds, _ in events] == [("live", 2), ("free", 48 // SHARE_STEPS)]
    qs, frames = events[1][2]
    ref_qs, ref_frames = reference
    assert np.array_equal(frames, ref_frames)
    assert sum(q is not None for q in qs) > 0
    assert all((q is None and r is None) or np.array_equal(q, r) for q, r in zip(qs, ref_qs, strict=True))
