"""The live agent's per-step cost with five backchannel kinds beside laugh-only, on the same audio in the same run.

Two untrained FC-LSTMs of the paper's size, the same weights but for the last layer (2 outputs: none,
laugh; 6: none and the five kinds), saved as model folders as ``train`` saves them and exported to
ONNX. A minute of speech is pushed 25 ms at a time through an ``Agent`` of each (features + the
network stepping statefully + the action model: the bout gate, or the K-kind gate with its speaking
rule; the agent "speaks" every other 2 s so that both branches of the rule run). A second laugh-only
agent is the control: its ratio to the first is the noise floor of this shared machine. The agents
take turns every 100 steps, their order rotating from turn to turn, so that the machine's load falls
on all alike; ``--repeats`` passes over the audio. Per backend (ONNX Runtime, PyTorch): the median,
p99 and mean per step of each and their ratios to laugh-only (the goal: five kinds within 10 %), and
the action model alone (``Stream.act`` on given Q-values). The ratio is what to read; the absolute
times move with the machine. ``--json PATH`` writes the figures.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _speech import speech  # noqa: E402

HOP = 400  # one 25 ms step at 16 kHz
TURN = 100  # steps each agent runs before the other takes its turn
SPEAKING_S = 2.0  # the agent speaks every other this many seconds


def model_folders(root: Path) -> dict[str, Path]:
    """The laugh-only and the five-kind FC-LSTM, each a self-sufficient model folder (the agent spec inside)."""
    import torch

    from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig
    from backchannel.config import FeatureConfig, config_hash, config_to_dict
    from backchannel.learn import save_network
    from backchannel.learn._networks import NetworkConfig, QNetwork

    base = {
        "features": config_to_dict(FeatureConfig()),
        "feature_config_hash": config_hash(FeatureConfig()),
        "step_s": 0.025,
        "action_model": ActionModel().to_dict(),
    }
    kinds = ActionModel(ActionsConfig(actions=ACTION_KINDS))
    out = {}
    for name, actions, extra in (
        ("laugh-only", 2, {}),
        ("five kinds", len(ACTION_KINDS) + 1, {"kind_model": kinds.to_dict(), "actions": list(kinds.names)}),
    ):
        torch.manual_seed(0)  # the same LSTM and first head layer for both
        net = QNetwork(NetworkConfig(kind="fc-lstm", actions=actions))
        save_network(net, root / name / "model", extra={"agent": {**base, **extra}})
        out[name] = root / name
    return out


def per_step(agents: dict[str, Any], audio: np.ndarray, repeats: int) -> dict[str, np.ndarray]:
    """Seconds per 25 ms step of each agent over ``audio`` (``repeats`` times), taking turns every TURN
    steps in an order that rotates from turn to turn."""
    for agent in agents.values():
        agent.push(audio[: 16000 * 2])  # warm-up: past the first state
    steps = list(range(16000 * 2, len(audio) - HOP, HOP)) * repeats
    times: dict[str, list[float]] = {name: [] for name in agents}
    names = list(agents)
    for turn, first in enumerate(range(0, len(steps), TURN)):
        for name in names[turn % len(names) :] + names[: turn % len(names)]:
            agent = agents[name]
            for at in steps[first : first + TURN]:
                speaking = int(at / 16000 / SPEAKING_S) % 2 == 1
                t0 = time.perf_counter()
                agent.push(audio[at : at + HOP], agent_speaking=speaking)
                times[name].append(time.perf_counter() - t0)
    return {name: np.array(t) for name, t in times.items()}


def gate_alone(agents: dict[str, Any], steps: int = 20000) -> dict[str, float]:
    """Microseconds per ``Stream.act`` (the action model alone) on random Q-values of each agent's width."""
    rng = np.random.default_rng(0)
    out = {}
    for name, agent in agents.items():
        q = rng.normal(size=(steps, len(agent.action_names))) * 0.5
        stream = agent.stream
        t0 = time.perf_counter()
        for t in range(steps):
            stream.speaking = (t // 80) % 2 == 1
            stream.act(q[t])
        out[name] = 1e6 * (time.perf_counter() - t0) / steps
    return out


def summary(ms: np.ndarray) -> dict[str, float]:
    return {"p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=1.0, help="of speech pushed through each agent")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the speech")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    from backchannel.agent import Agent, export_onnx

    audio = speech(args.minutes)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        runs = model_folders(Path(tmp))
        onnx = {name: Path(tmp) / f"{name.replace(' ', '-')}.onnx" for name in runs}
        for name, run in runs.items():
            export_onnx(run, onnx[name], check_steps=200)
        for backend, sources in (("ONNX Runtime", onnx), ("PyTorch", runs)):
            kind = "onnx" if backend == "ONNX Runtime" else "torch"
            agents = {name: Agent(source, backend=kind) for name, source in sources.items()}
            agents["laugh-only again"] = Agent(sources["laugh-only"], backend=kind)  # the control
            times = per_step(agents, audio, args.repeats)
            figures = {name: summary(1e3 * t) for name, t in times.items()}
            ratios = {
                name: {k: figures[name][k] / figures["laugh-only"][k] for k in ("p50_ms", "p99_ms", "mean_ms")}
                for name in ("five kinds", "laugh-only again")
            }
            del agents["laugh-only again"]
            results[backend] = {"per_step": figures, "ratio": ratios, "gate_us": gate_alone(agents)}
            print(f"{backend}, features + policy per 25 ms step (1 thread, {len(times['laugh-only'])} steps each):")
            for name, r in figures.items():
                print(f"  {name:16s} p50 {r['p50_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms  mean {r['mean_ms']:.3f} ms")
            for name, ratio in ratios.items():
                print(
                    f"  {name} / laugh-only: p50 {ratio['p50_ms']:.3f}  p99 {ratio['p99_ms']:.3f}  "
                    f"mean {ratio['mean_ms']:.3f}" + ("  (goal: within 1.10)" if name == "five kinds" else "  (noise)")
                )
            gate = results[backend]["gate_us"]
            alone = ", ".join(f"{name} {us:.1f} us" for name, us in gate.items())
            print(f"  the action model alone (Stream.act): {alone}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
