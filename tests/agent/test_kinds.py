"""The live agent with five backchannel kinds: it acts as the K-kind gate steps them, streaming equals batch,
listening kinds wait while the agent speaks, and the kinds travel through ONNX, the server and ``agent run``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import soundfile as sf
import torch
from starlette.testclient import TestClient

from agent_fixtures import serve, user_audio
from backchannel import CheckpointError
from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig, Gate, draw
from backchannel.agent import Agent, Client, create_app, export_onnx, load_agent_model
from backchannel.features import extract_states
from backchannel.learn import Choice, load_network

HOP = 400  # samples of one 25 ms step at 16 kHz
NAMES = ["none", *ACTION_KINDS]
LISTENING = ("nod", "head_shake", "verbal")  # the kinds that start only while the agent listens


def talking(steps: int, seed: int = 0) -> np.ndarray:
    """(steps,) bool: the agent's own speech, alternating turns of 1-3 s (listening first)."""
    rng = np.random.default_rng(seed)
    turns: list[np.ndarray] = []
    speaking = False
    while sum(len(t) for t in turns) < steps:
        turns.append(np.full(int(rng.integers(40, 120)), speaking))
        speaking = not speaking
    return np.concatenate(turns)[:steps]


def stream(agent: Agent, audio: np.ndarray, speaking: np.ndarray, seed: int) -> list[Any]:
    """Push ``audio`` in random chunks, each cut where the agent starts or stops speaking, with its flag."""
    rng = np.random.default_rng(seed)
    flag = np.repeat(speaking, HOP)
    changes = np.flatnonzero(np.diff(flag.astype(np.int8))) + 1
    decisions, at = [], 0
    while at < len(audio):
        later = changes[changes > at]
        end = min(len(audio), at + int(rng.integers(1, 2000)), int(later[0]) if len(later) else len(audio))
        decisions += agent.push(audio[at:end], agent_speaking=bool(flag[at]))
        at = end
    return decisions


def codes(decisions: list[Any]) -> list[int]:
    return [NAMES.index(d.action) for d in decisions]


def q_values(decisions: list[Any]) -> np.ndarray:
    return np.array([[d.q[n] for n in NAMES] for d in decisions])


def reference(kinds: ActionModel, q: list[np.ndarray | None], speaking: np.ndarray, seed: int) -> list[int]:
    """The codes of ``NetworkPolicy``'s stepping, deterministic, by hand: observe the last code, the
    greedy choice among the ready kinds, its onset, the gate's probabilities, one uniform per step."""
    gate, choose, draws = Gate(kinds), Choice("greedy"), np.random.default_rng(seed)
    gate.reset(1)
    code, out = np.zeros(1, np.int64), []
    for t, values in enumerate(q):
        gate.observe(code)
        talk = np.array([speaking[t]])
        choice = np.zeros(1, np.int64)
        if values is not None:
            choice = choose.choose(values[None], kinds.ready(gate.current, gate.silent, talk))
        code = draw(gate.probabilities(kinds.chosen_onset(choice), talk), np.array([draws.random()]))
        out.append(int(code[0]))
    return out


def bouts(decisions: list[Any]) -> list[tuple[int, int, str]]:
    """(first step, last step, kind) of each bout."""
    out: list[tuple[int, int, str]] = []
    for d in decisions:
        if d.action == "none":
            continue
        if out and out[-1][1] == d.step - 1 and out[-1][2] == d.action and d.kind_onset is None:
            out[-1] = (out[-1][0], d.step, d.action)
        else:
            out.append((d.step, d.step, d.action))
    return out


@pytest.mark.parametrize("kind", ["mlp", "fc-lstm"])
def test_the_agent_acts_as_the_kind_gate_steps_the_batch_features(
    runs: dict[str, Path], kind_runs: dict[str, Path], kind: str
) -> None:
    """Any chunking acts the same, and as Gate + Choice stepped by hand over the batch features."""
    audio = user_audio(runs["wav"], 30.0)
    speaking = talking(len(audio) // HOP)
    a = stream(Agent(kind_runs[kind], seed=1), audio, speaking, seed=0)
    b = stream(Agent(kind_runs[kind], seed=1), audio, speaking, seed=1)
    assert [d.step for d in a] == list(range(len(audio) // HOP))
    assert codes(a) == codes(b)
    assert [d.speaking for d in a] == speaking.tolist()
    # the reference: the batch states of the whole recording through the model's own backend, row by row
    model = load_agent_model(kind_runs[kind])
    assert list(model.action_names) == NAMES
    states = extract_states(audio)
    model.backend.reset(1)
    q = [model.backend.step(s[None])[0] for s in states]
    first = len(speaking) - len(states)  # the steps before 1 s of history have no state
    assert codes(a) == reference(model.actions, [None] * first + q, speaking, seed=1)
    assert len({d.action for d in a}) >= 4  # three kinds or more acted
    # the Q-values are the network's over the batch features, state carried, one per action name
    net = load_network(kind_runs[kind] / "model")
    x = torch.from_numpy(states)
    with torch.no_grad():
        batch = (net(x[None])[0][0] if net.recurrent else net(x)[0]).numpy()
    got = q_values(a[first:])
    assert got.shape == batch.shape == (len(states), 6)
    np.testing.assert_allclose(got, batch, atol=1e-5)
    assert all(d.action == "none" and np.isnan(d.q["nod"]) for d in a[:first])
    # the laugh's own fields keep their meaning
    for d in a:
        assert d.laughing == (d.action == "laugh") and d.onset == (d.kind_onset == "laugh")
        assert d.chosen == (d.choice == "laugh") and d.q_laugh == d.q["laugh"] or np.isnan(d.q_laugh)


def test_the_streams_gate_step_is_the_kind_gate(kind_runs: dict[str, Path]) -> None:
    """Stream.act steps the gate one row at a time (``gate_step``); it must act as Gate does, draw for draw."""
    agent = Agent(kind_runs["mlp"], min_gap_s=0.2, seed=3)
    assert list(agent.actions.gaps) == [8] * 5
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5000, 6)) * 0.5 + np.array([0.0, 0.2, 0.1, 0.0, 0.1, 0.2])
    speaking = talking(5000, seed=1)
    got = []
    for t in range(5000):
        agent.stream.speaking = bool(speaking[t])
        got.append(NAMES.index(agent.stream.act(None if t < 5 else q[t]).action))
    want = reference(agent.actions, [None] * 5 + list(q[5:]), speaking, seed=3)
    assert got == want
    assert all(got.count(k) > 20 for k in range(6))  # every action acted (a few bouts of the rarest)
    onsets = [(NAMES[c], bool(speaking[t])) for t, c in enumerate(got) if c and (t == 0 or got[t - 1] != c)]
    assert {k for k, talk in onsets if talk} == {"laugh", "smile"}  # only these start while the agent speaks
    assert {k for k, talk in onsets if not talk} == set(ACTION_KINDS)


def test_listening_kinds_never_start_while_the_agent_speaks(runs: dict[str, Path], kind_runs: dict[str, Path]) -> None:
    audio = user_audio(runs["wav"], 30.0)
    speaking = talking(len(audio) // HOP)
    agent = Agent(kind_runs["fc-lstm"], threshold=0.0, seed=2)  # acts wherever a kind is ready: only the gate limits it
    decisions = stream(agent, audio, speaking, seed=0)
    onsets = [(d.kind_onset, d.speaking) for d in decisions if d.kind_onset is not None]
    while_speaking = {k for k, talk in onsets if talk}
    assert while_speaking and while_speaking <= {"laugh", "smile"}  # nods, head shakes, mm-hmms: listening only
    assert {k for k, talk in onsets if not talk} & set(LISTENING)
    # one thing at a time, and no onset within its kind's gap after the last bout
    gaps = dict(zip(ACTION_KINDS, agent.actions.gaps.tolist(), strict=True))
    found = bouts(decisions)
    assert len(found) > 10
    for (_, end, _), (start, _, kind) in zip(found, found[1:], strict=False):
        assert start - end - 1 >= gaps[kind]


def test_a_laugh_only_model_fills_the_new_fields_as_it_always_acted(runs: dict[str, Path]) -> None:
    audio = user_audio(runs["wav"], 12.0)
    listening = Agent(runs["mlp"], threshold=0.0, seed=2).push(audio)
    assert Agent(runs["mlp"]).action_names == ("none", "laugh") and sum(d.onset for d in listening) >= 2
    for d in listening:
        assert d.action == ("laugh" if d.laughing else "none") and d.kind_onset == ("laugh" if d.onset else None)
        assert d.choice == ("laugh" if d.chosen else "none") and not d.speaking
        assert list(d.q) == ["none", "laugh"]
        assert np.isnan(d.q_silent) or (d.q["none"], d.q["laugh"]) == (d.q_silent, d.q_laugh)
    # laughs may start while the agent speaks (the action model's while_speaking), as in the simulator
    speaking = Agent(runs["mlp"], threshold=0.0, seed=2).push(audio, agent_speaking=True)
    assert [d.action for d in speaking] == [d.action for d in listening] and all(d.speaking for d in speaking)


def test_a_spec_that_does_not_fit_the_network_is_refused(kind_runs: dict[str, Path], tmp_path: Path) -> None:
    moved = tmp_path / "run"
    shutil.copytree(kind_runs["mlp"] / "model", moved / "model")
    meta = json.loads((moved / "model" / "model.json").read_text())
    meta["agent"]["action_model"] = ActionModel().to_dict()  # laughs alone beside a network of six outputs
    (moved / "model" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="the network has 6 outputs, the action_model 2 actions"):
        load_agent_model(moved)
    order = ActionsConfig(actions=("nod", "laugh", "smile", "verbal", "head_shake"))
    meta["agent"]["kind_model"] = ActionModel(order).to_dict()  # an older spec's, its kinds in another order
    (moved / "model" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="are not the kind_model's"):
        load_agent_model(moved)


@pytest.mark.parametrize("kind", ["mlp", "fc-lstm"])
def test_onnx_carries_every_kind(runs: dict[str, Path], kind_runs: dict[str, Path], kind: str, tmp_path: Path) -> None:
    import onnxruntime

    report = export_onnx(kind_runs[kind], tmp_path / "m.onnx", check_steps=2000)
    assert report["max_abs_difference"] <= 1e-5 and report["actions"] == NAMES
    session = onnxruntime.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    q = next(o for o in session.get_outputs() if o.name == "q")
    assert q.shape[-1] == 6  # none and the five kinds
    model = load_agent_model(tmp_path / "m.onnx")
    assert model.backend.actions == 6 and list(model.action_names) == NAMES
    assert model.actions.to_dict() == load_agent_model(kind_runs[kind]).actions.to_dict()
    audio = user_audio(runs["wav"], 10.0)
    speaking = talking(len(audio) // HOP)
    torch_side = stream(Agent(kind_runs[kind], seed=3, threshold=0.0), audio, speaking, seed=0)
    onnx_side = stream(Agent(tmp_path / "m.onnx", seed=3, threshold=0.0), audio, speaking, seed=0)
    assert codes(torch_side) == codes(onnx_side) and len(set(codes(onnx_side))) >= 3
    np.testing.assert_allclose(q_values(onnx_side), q_values(torch_side), atol=1e-4, equal_nan=True)


def frames_and_flags(audio: np.ndarray, speaking: np.ndarray, frame: int) -> list[tuple[np.ndarray, bool]]:
    """The PCM cut into ``frame``-sample messages, each with the agent's speech at its last sample."""
    pcm = (np.clip(audio, -1, 1) * 32767).astype(np.int16)
    flag = np.repeat(speaking, HOP)
    return [(pcm[at : at + frame], bool(flag[min(at + frame, len(flag)) - 1])) for at in range(0, len(pcm), frame)]


def offline(run: Path, chunks: list[tuple[np.ndarray, bool]], **policy: Any) -> list[tuple[int, str, bool, str]]:
    agent = Agent(run, **policy)
    pushed = [d for x, talk in chunks for d in agent.push(x, agent_speaking=talk)]
    return [(d.step, d.action, d.kind_onset is not None, d.choice) for d in pushed]


def test_the_server_names_the_kinds_and_decides_as_the_agent(runs: dict[str, Path], kind_runs: dict[str, Path]) -> None:
    chunks = frames_and_flags(user_audio(runs["wav"], 8.0), talking(320), frame=320)  # 20 ms frames
    app = create_app(load_agent_model(kind_runs["fc-lstm"]))
    start = {"type": "session.start", "protocol": "bc/1", "pace": "free", "policy": {"seed": 4, "threshold": 0.0}}
    with TestClient(app) as client, client.websocket_connect("/ws") as ws:
        ws.send_text(json.dumps(start))
        started = ws.receive_json()
        assert started["type"] == "session.started" and started["actions"] == NAMES
        state = False
        for pcm, talk in chunks:
            if talk != state:  # as the clients send agent_speaking: agent.state before the frames
                ws.send_text(json.dumps({"type": "agent.state", "speaking": talk}))
                state = talk
            ws.send_bytes(pcm.tobytes())
        ws.send_text(json.dumps({"type": "session.end"}))
        got = []
        while (message := ws.receive_json())["type"] != "session.ended":
            assert message["type"] == "decision"
            got.append(message)
    assert [(m["step"], m["action"], m["onset"], m["choice"]) for m in got] == offline(
        kind_runs["fc-lstm"], chunks, seed=4, threshold=0.0
    )
    assert all(m["q"] is None or list(m["q"]) == NAMES for m in got) and got[-1]["q"] is not None
    assert {m["action"] for m in got if m["onset"]} >= {"laugh", "smile"}


@pytest.fixture
def kind_server(kind_runs: dict[str, Path], tmp_path: Path) -> Any:
    """``agent serve`` of the five-kind FC-LSTM in its own process on a free port, stopped at the end."""
    yield from serve(kind_runs["fc-lstm"], tmp_path)


def test_the_client_sends_agent_speaking_with_its_audio(
    runs: dict[str, Path], kind_runs: dict[str, Path], kind_server: int
) -> None:
    chunks = frames_and_flags(user_audio(runs["wav"], 8.0), talking(320, seed=2), frame=800)  # 50 ms calls
    with Client(f"ws://127.0.0.1:{kind_server}/ws", pace="free", policy={"threshold": 0.0}) as c:
        assert c.started["actions"] == NAMES
        got = [m for pcm, talk in chunks for m in c.send(pcm, agent_speaking=talk)]
        rest, ended = c.end()
    got += rest
    assert ended["steps"] == 320
    assert [(m["step"], m["action"], m["onset"], m["choice"]) for m in got] == offline(
        kind_runs["fc-lstm"], chunks, threshold=0.0
    )


def test_agent_run_writes_the_kinds_and_mixes_the_mm_hmms(
    runs: dict[str, Path], kind_runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import csv

    from cli_runner import run

    short = tmp_path / "user.wav"
    sf.write(short, user_audio(runs["wav"], 20.0), 16000)
    argv = ["agent", "run", str(kind_runs["mlp"]), "--audio", str(short), "--out", str(tmp_path / "d.csv")]
    code, _, err = run(capsys, *argv, "--mix", str(tmp_path / "mix.wav"), "--threshold", "0")
    assert code == 0, err
    with (tmp_path / "d.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 800
    assert list(rows[0]) == [
        "step", "time_s", "laughing", "onset", "chosen", "q_silent", "q_laugh", "action", "kind_onset",
        "q_nod", "q_head_shake", "q_smile", "q_verbal",
    ]  # fmt: skip
    actions = np.array([r["action"] for r in rows])
    assert set(actions) >= {"none", "laugh", "verbal", "nod"} and rows[-1]["q_verbal"] != ""
    starts = [
        r["action"]
        for r, before in zip(rows, [{"action": "none"}, *rows], strict=False)
        if r["action"] != before["action"]
    ]
    assert [r["kind_onset"] for r in rows if r["kind_onset"]] == [a for a in starts if a != "none"]
    mixed, rate = sf.read(tmp_path / "mix.wav")
    heard = np.abs(mixed[:, 1]).reshape(800, HOP).max(axis=1) > 0
    audible = np.isin(actions, ["laugh", "verbal"])
    assert not heard[~audible].any()  # nods, head shakes and smiles are silent, and so is none
    assert heard[actions == "verbal"].mean() > 0.5 and heard[actions == "laugh"].mean() > 0.5
