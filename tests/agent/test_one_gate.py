"""The agent acts through the simulator's gate for every action set: one kind is the old laugh agent, K kinds act
as the simulator's network policy acts on the same states (streaming equals batch), and older agent specs load."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from agent_fixtures import user_audio
from backchannel.actions import ActionModel, draw
from backchannel.agent import Agent, AgentModel, export_onnx, load_agent_model
from backchannel.features import extract_states
from backchannel.learn import Choice, NetworkPolicy, load_network

HOP = 400  # samples of one 25 ms step at 16 kHz
NEVER = 1 << 30


def turns(steps: int, seed: int) -> np.ndarray:
    """(steps,) bool: the agent's own speech, turns of 1-3 s."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(40, 120, size=steps // 40 + 1)
    return np.repeat(np.arange(len(lengths)) % 2 == 1, lengths)[:steps]


def old_laugh_agent(model: ActionModel, q: list[np.ndarray | None], speaking: np.ndarray, threshold: float) -> list:
    """The laugh agent's rule before the one gate, as its scalar code had it: laugh where softmax(Q)[laugh]
    exceeds ``threshold`` and the agent does not speak; a laugh continues with its lengths' hazard and starts
    only at a ready step with the onset rate; one uniform per step (seed 3)."""
    rng, laughing, elapsed, silent, out = np.random.default_rng(3), False, 0, NEVER, []
    cont, onset = [float(p) for p in model.continuations[1]], model.config.onset_rate
    for t, v in enumerate(q):
        score = math.nan if v is None else 0.5 * (1.0 + math.tanh(0.5 * (v[1] - v[0])))
        chosen = v is not None and not speaking[t] and score > threshold
        elapsed, silent = (elapsed + 1, 0) if laughing else (0, min(silent + 1, NEVER))
        if elapsed > 0:
            p = cont[min(elapsed, model.max_steps)]
        else:
            p = onset if chosen and silent >= model.gaps[0] else 0.0
        laughing = bool(rng.random() < p)
        out.append(laughing)
    return out


def listening_only(model: AgentModel) -> AgentModel:
    """The model with laughs allowed only while the agent listens (as the laugh agent always had it)."""
    config = dataclasses.replace(model.actions.config, while_speaking=())
    actions = ActionModel(config, model.actions.step_s, model.actions.lengths, model.actions.base_onset)
    return dataclasses.replace(model, actions=actions)


@pytest.mark.parametrize("listening", [True, False])
def test_one_kind_acts_as_the_old_laugh_agent(runs: dict[str, Path], listening: bool) -> None:
    """Draw for draw, over Q-values of every sign, thresholds and the agent's speech: where laughs may only
    start while the agent listens (or it always listens), the one gate is the laugh agent's rule."""
    model = load_agent_model(runs["mlp"])
    assert model.actions.k == 1 and model.action_names == ("none", "laugh")
    rng = np.random.default_rng(0)
    q: list[np.ndarray | None] = [None] * 5 + list(rng.normal(size=(3000, 2)) + np.array([0.0, 0.6]))
    speaking = turns(len(q), seed=1) if listening else np.zeros(len(q), bool)
    for threshold in (0.4, 0.7):
        agent = Agent(listening_only(model) if listening else model, threshold=threshold, min_gap_s=0.2, seed=3)
        got = []
        for t, values in enumerate(q):
            agent.stream.speaking = bool(speaking[t])
            got.append(agent.stream.act(values).laughing)
        want = old_laugh_agent(agent.actions, q, speaking, threshold)
        assert sum(want) > 100 and got == want


@dataclass
class View:
    """What the simulator's policy sees at a step (rows of one)."""

    observation: np.ndarray
    agent_doing: np.ndarray
    agent_speaking: np.ndarray

    @property
    def agent_laughing(self) -> np.ndarray:
        return self.agent_doing > 0


def as_the_simulator(run: Path, audio: np.ndarray, speaking: np.ndarray, threshold: float, seed: int) -> list[str]:
    """The actions of the run's network deployed by the simulator (``NetworkPolicy``, for one kind
    and for several, deterministic, its model folder's action model) over the batch
    states of ``audio``, the agent's speech ``speaking``, drawn with the agent's uniforms."""
    model = load_agent_model(run).actions
    net = load_network(run / "model")
    sim = NetworkPolicy(net, model, choice=Choice("greedy", "greedy", threshold), deterministic=True)
    states = extract_states(audio)
    first = len(speaking) - len(states)  # no state before 1 s of history: nothing acts
    u = np.random.default_rng(seed).random(len(speaking))
    sim.reset(1)
    codes = [0] * first
    for t, x in enumerate(states, start=first):
        view = View(x[None], model.world_codes[codes[-1:] or [0]], speaking[t : t + 1])
        p = sim(view)
        p = np.stack([1 - p, p], axis=1) if p.ndim == 1 else p  # a laugh policy's P(laugh)
        codes.append(int(draw(p, u[t : t + 1])[0]))
    return [model.names[c] for c in codes]


@pytest.mark.parametrize("net", ["mlp", "fc-lstm"])
@pytest.mark.parametrize("kinds", [1, 5])
def test_the_agent_acts_as_the_simulators_policy(
    runs: dict[str, Path], kind_runs: dict[str, Path], net: str, kinds: int
) -> None:
    """Streamed in chunks while the agent speaks in turns, the agent takes the actions the simulator's policy
    takes on the batch states of the same audio: one gate, one decision rule, for one kind as for five."""
    run = runs[net] if kinds == 1 else kind_runs[net]
    audio = user_audio(runs["wav"], 30.0)
    speaking = turns(len(audio) // HOP, seed=2)
    threshold = 0.3 if kinds == 1 else 0.55
    agent = Agent(run, threshold=threshold, seed=4)
    bounds = [0, *(np.flatnonzero(np.diff(speaking.astype(np.int8))) + 1), len(speaking)]
    got = []
    for a, b in zip(bounds, bounds[1:], strict=False):  # each turn in chunks of 700 samples, with its flag
        turn = audio[a * HOP : b * HOP]
        for at in range(0, len(turn), 700):
            got += agent.push(turn[at : at + 700], agent_speaking=bool(speaking[a]))
    assert [d.speaking for d in got] == speaking.tolist()
    actions = [d.action for d in got]
    assert actions == as_the_simulator(run, audio, speaking, threshold, seed=4)
    assert len({d.kind_onset for d in got}) > min(kinds, 3)  # bouts started (of three kinds or more)


def old_laugh_spec(spec: dict) -> dict:
    """A laugh-only agent spec as ``train`` wrote it before the one action model: an ``ActionModelConfig``,
    one kind's lengths and onset as scalars, no action names."""
    model = ActionModel.from_dict(spec["action_model"])
    c = model.config
    config = {"type": "ActionModelConfig", "kind": c.model, "min_gap_s": c.gap_s("laugh"), "lengths": c.lengths}
    config |= {"median_s": c.median("laugh"), "sigma": c.sigma, "prior_laughs": c.prior_laughs, "max_s": c.max_s}
    config |= {"onset_rate": c.onset_rate, "explore": c.explore}
    laugh = {"config": config, "step_s": model.step_s, "lengths": model.lengths[0].to_dict()}
    return {k: v for k, v in spec.items() if k != "actions"} | {"action_model": laugh | {"base_onset": model.h0[0]}}


def old_kind_spec(spec: dict) -> dict:
    """A spec of several kinds as ``train`` wrote it before: a ``kind_model`` beside the laugh's placeholder."""
    return spec | {"kind_model": spec["action_model"], "action_model": ActionModel().to_dict()}


def rewrite_onnx_spec(path: Path, change: object) -> None:
    import onnx

    proto = onnx.load(str(path))
    entry = next(p for p in proto.metadata_props if p.key == "backchannel.agent")
    entry.value = json.dumps(change(json.loads(entry.value)))  # type: ignore[operator]
    onnx.save(proto, str(path))


@pytest.mark.parametrize("kinds", [1, 5])
def test_older_specs_load_as_the_one_action_model(
    runs: dict[str, Path], kind_runs: dict[str, Path], kinds: int, tmp_path: Path
) -> None:
    """A model folder and an ONNX file whose agent spec has the older form act as the new form does."""
    run, older = (runs["fc-lstm"], old_laugh_spec) if kinds == 1 else (kind_runs["fc-lstm"], old_kind_spec)
    moved = tmp_path / "run"
    shutil.copytree(run / "model", moved / "model")
    meta = json.loads((moved / "model" / "model.json").read_text())
    assert "kind_model" not in meta["agent"] and meta["agent"]["actions"] == list(load_agent_model(run).action_names)
    meta["agent"] = older(meta["agent"])
    (moved / "model" / "model.json").write_text(json.dumps(meta))
    export_onnx(run, tmp_path / "m.onnx", check_steps=10)
    rewrite_onnx_spec(tmp_path / "m.onnx", older)
    new, old = load_agent_model(run), load_agent_model(moved)
    assert old.actions.k == kinds and old.action_names == new.action_names
    assert np.array_equal(old.actions.gaps, new.actions.gaps)
    audio = user_audio(runs["wav"], 10.0)
    want = [(d.action, d.kind_onset) for d in Agent(new, threshold=0.2, seed=5).push(audio)]
    assert len({a for a, _ in want}) > 1
    for source in (old, load_agent_model(tmp_path / "m.onnx")):
        assert [(d.action, d.kind_onset) for d in Agent(source, threshold=0.2, seed=5).push(audio)] == want
    # exporting an older folder writes the one action model
    export_onnx(moved, tmp_path / "again.onnx", check_steps=10)
    again = load_agent_model(tmp_path / "again.onnx").spec
    assert "kind_model" not in again and ActionModel.from_dict(again["action_model"]).k == kinds


def test_the_spec_writes_one_action_model(runs: dict[str, Path]) -> None:
    """``agent_spec`` writes one ``action_model`` and the action names; on a laugh dataset the model is the one
    the laugh spec fitted (its kinds' config, the agent's speech ignored: laughs may start while it speaks)."""
    from backchannel.dataset import Dataset
    from backchannel.learn._train import agent_spec

    ds = Dataset(runs["dataset"])
    train = ds.split(0, "train")
    spec = agent_spec(ds, train)
    assert "kind_model" not in spec and spec["actions"] == ["none", "laugh"]
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in train])
    laugh = ActionModel.fit(np.asarray(ds.actions[rows]), np.array([t.length for t in train]), step_s=train[0].step_s)
    written = json.loads((runs["mlp"] / "model" / "model.json").read_text())["agent"]["action_model"]
    assert spec["action_model"] == laugh.to_dict() and written == json.loads(json.dumps(laugh.to_dict()))
