"""The built-in corpus: simulated dialogs written in the folder format, with their hidden truth beside.

``simulate_corpus(out)`` writes ``out/corpus.toml`` and one folder per dialog (each person's audio,
``events.csv``), and ``out/_hidden/<dialog>.npz`` with what no pipeline may read: the engagement of
both persons at every step, the humour cue in their voices, the opportunity windows and whether
they were taken, and the connection events per step. Dialogs are simulated in small batches by a
process pool; each dialog depends only on (seed, its index), so the corpus is byte-identical
whatever the worker count, and a killed run resumes dialog by dialog.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Sequence
from concurrent.futures import as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backchannel._io import atomic_binary, remove_temporaries
from backchannel._workers import default_workers, in_parallel, worker_pool
from backchannel.corpus import CORPUS_FILE, DialogRecord, EventRecord, FolderCorpusWriter, write_dialog_folder
from backchannel.errors import DataError, ParameterError
from backchannel.sim._config import SimConfig
from backchannel.sim._people import session_persons
from backchannel.sim._render import RenderState, render_block
from backchannel.sim._world import World

__all__ = ["HIDDEN", "SimulatedDialog", "dialog_ids", "simulate_corpus", "simulate_dialogs"]

HIDDEN = "_hidden"
BLOCK_STEPS = 256


def dialog_ids(config: SimConfig) -> list[tuple[str, int]]:
    """(dialog id, session index) of every dialog, sessions in contiguous blocks like IEMOCAP's."""
    out = []
    for i in range(config.dialogs):
        session = i * config.sessions // config.dialogs
        out.append((f"sim{session + 1}_{i:03d}", session))
    return out


def speaker_ids(session: int) -> tuple[str, str]:
    """The two persons of a session."""
    return f"S{session + 1}_A", f"S{session + 1}_B"


@dataclass
class SimulatedDialog:
    """One simulated dialog: channel audio, events, and the hidden traces."""

    id: str
    session: int
    channels: np.ndarray  # (2, n_samples) float32: each person's microphone
    events: list[EventRecord]
    hidden: dict[str, np.ndarray]


def _voices(config: SimConfig, seed: int, sessions: Sequence[int]) -> tuple[list[Any], np.ndarray]:
    persons = [session_persons(config, seed, s) for s in sessions]
    voices = np.array([[[p.f0, *p.formants] for p in pair] for pair in persons])
    return persons, voices


def render_seeds(seed: int, index: int) -> np.ndarray:
    """The two persons' audio seeds of dialog ``index``."""
    return np.random.SeedSequence([seed, 3, index]).generate_state(2, np.uint64)


def world_seed(seed: int, index: int) -> np.random.SeedSequence:
    """The dynamics seed of dialog ``index``."""
    return np.random.SeedSequence([seed, 2, index])


def render_steps(render: RenderState, outs: list[Any], config: SimConfig) -> np.ndarray:
    """Render the voices of a run of steps (``StepOut`` list); (N, 2, len(outs) * hop) float32."""
    stack = {
        k: np.stack([getattr(o, k) for o in outs], axis=2)
        for k in ("speaking", "laughing", "backchannel", "cue", "engagement")
    }
    n = render.voice.shape[0]
    audio = np.empty((n, 2, len(outs) * config.hop), np.float32)
    render_block(
        np.ascontiguousarray(stack["speaking"]),
        np.ascontiguousarray(stack["laughing"]),
        np.ascontiguousarray(stack["backchannel"]),
        np.ascontiguousarray(stack["cue"], dtype=np.float64),
        np.ascontiguousarray(stack["engagement"], dtype=np.float64),
        render.voice,
        render.seeds,
        render.sample,
        render.state,
        config.hop,
        float(config.sample_rate),
        config.syllable_rate,
        config.cue_pitch_raise,
        config.cue_pitch_spread,
        config.cue_energy_db,
        config.cue_rate_factor,
        10.0 ** (config.noise_floor_db / 20.0),
        audio,
    )
    render.sample += len(outs) * config.hop
    return audio


def mix(own: np.ndarray, crosstalk: float) -> np.ndarray:
    """Each microphone hears its person and a little of the partner: (..., 2, n) -> (..., 2, n)."""
    return own + crosstalk * own[..., ::-1, :]


def simulate_dialogs(config: SimConfig, seed: int, indices: Sequence[int]) -> list[SimulatedDialog]:
    """Simulate the dialogs ``indices`` of the corpus (together, vectorised) with audio and truth."""
    ids = dialog_ids(config)
    sessions = [ids[i][1] for i in indices]
    persons, voices = _voices(config, seed, sessions)
    world = World(config, persons, [world_seed(seed, i) for i in indices], log=True)
    render = RenderState(voices, np.stack([render_seeds(seed, i) for i in indices]))
    chunks = []
    for start in range(0, config.n_steps, BLOCK_STEPS):
        outs = [world.step() for _ in range(min(BLOCK_STEPS, config.n_steps - start))]
        chunks.append(render_steps(render, outs, config))
    world.finish()
    audio = mix(np.concatenate(chunks, axis=2), config.crosstalk)
    log = world.log
    assert log is not None
    result = []
    for row, index in enumerate(indices):
        dialog_id, session = ids[index]
        names = speaker_ids(session)
        last = config.n_steps
        events = [
            EventRecord(names[p], kind, start * config.step_s, min(end, last) * config.step_s)
            for p, kind, start, end in sorted(log.events[row], key=lambda e: (e[2], e[3], e[0], e[1]))
            if end >= start and start < last
        ]
        hidden: dict[str, np.ndarray] = {
            "engagement": np.array(log.engagement[row], np.float32),
            "cue": np.array(log.cue[row], np.float32),
            "ce": np.array(log.ce[row], np.int16),
            "opportunities": np.array(log.opportunities[row], np.int64).reshape(-1, 4),
            "step_s": np.array(config.step_s),
        }
        result.append(SimulatedDialog(dialog_id, session, np.clip(audio[row], -1, 1), events, hidden))
    return result


def _write_batch(out: str, config_json: str, seed: int, indices: list[int]) -> list[tuple[str, dict[str, Any]]]:
    """Worker: simulate and write a batch of dialogs; return their corpus.toml entries."""
    config = SimConfig.from_dict(json.loads(config_json))
    root = Path(out)
    entries = []
    for d in simulate_dialogs(config, seed, indices):
        names = speaker_ids(d.session)
        record = DialogRecord(
            d.id,
            f"S{d.session + 1}",
            names,
            {names[0]: d.channels[0], names[1]: d.channels[1]},
            config.sample_rate,
            d.events,
            metadata={"simulated": True, "seed": seed},
        )
        entry = write_dialog_folder(root, record)
        with atomic_binary(root / HIDDEN / f"{d.id}.npz") as f:
            np.savez_compressed(f, **d.hidden)  # type: ignore[arg-type]
        entries.append((d.id, entry))
    return entries


def _simulated_toml(root: Path) -> dict[str, Any]:
    """The corpus.toml of the simulated corpus at ``root``; a DataError for any other non-empty folder."""
    import tomllib

    path = root / CORPUS_FILE
    entries = sorted(p.name for p in root.iterdir())
    shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
    if not path.is_file():
        raise DataError(
            f"{root}: expected a simulated corpus (its {CORPUS_FILE}) or a new or empty folder, found a folder "
            f"that is not a corpus ({shown}); nothing was changed, choose another folder"
        )
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise DataError(f"{path}: expected the TOML of a simulated corpus, found an unreadable file ({exc})") from None
    metadata = data.get("metadata")
    if not isinstance(metadata, dict) or metadata.get("generator") != "backchannel.sim":
        raise DataError(
            f"{path}: expected a corpus written by backchannel.sim (metadata.generator), found another corpus; "
            "nothing was changed, choose another folder"
        )
    return data


def _complete(root: Path, config: SimConfig, seed: int) -> bool:
    """Whether ``root`` holds the finished simulated corpus of ``config`` and ``seed`` (nothing left to simulate).

    ``reproduce`` asks before simulating: a run killed after the corpus was finished, before its own
    marker, would otherwise meet simulate_corpus's refusal of a complete corpus.
    """
    if not (root / CORPUS_FILE).is_file():
        return False
    try:
        data = _simulated_toml(root)
    except DataError:
        return False
    identity = {"generator": "backchannel.sim", "seed": seed, "config": config.to_dict()}
    listed = data.get("dialogs", {})
    return data.get("metadata") == json.loads(json.dumps(identity)) and len(listed) >= config.dialogs


def _remove_simulated(root: Path, corpus_toml: dict[str, Any]) -> None:
    """Delete a simulated corpus: its corpus.toml, dialog folders, hidden truth and temporaries only.

    A file the simulator did not write is refused first (DataError), so nothing is deleted then.
    """
    listed = corpus_toml.get("dialogs", {})
    own = {CORPUS_FILE, HIDDEN} | {str(e.get("folder", d)) if isinstance(e, dict) else d for d, e in listed.items()}
    foreign = sorted(
        p.name
        for p in root.iterdir()
        if p.name not in own and not p.name.startswith(".") and not re.fullmatch(r"sim\d+_\d+", p.name)
    )
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise DataError(
            f"{root}: expected only what the simulator writes, found other files ({shown}); nothing was deleted, "
            "move them or choose another folder"
        )
    for entry in sorted(root.iterdir()):
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def simulate_corpus(
    out: str | os.PathLike[str],
    *,
    config: SimConfig | None = None,
    seed: int = 0,
    workers: int | None = None,
    overwrite: bool = False,
    progress: bool = False,
    batch: int = 4,
) -> Path:
    """Write the simulated corpus to ``out`` (see the module docstring); returns ``out``.

    A folder that exists is refused unless ``overwrite``, except an unfinished simulated corpus of
    the same config and seed, which is resumed: the dialogs it lists are kept, the rest simulated.
    ``overwrite`` replaces only a simulated corpus (what the simulator wrote, nothing else in it);
    any other non-empty folder is refused, deleting nothing.
    """
    config = config or SimConfig()
    root = Path(out)
    identity = {"generator": "backchannel.sim", "seed": seed, "config": config.to_dict()}
    resume = False
    if root.exists() and not root.is_dir():
        raise ParameterError(f"{root}: expected a folder for the corpus, found a file")
    if root.exists() and any(root.iterdir()):
        existing = _simulated_toml(root)
        if overwrite:
            _remove_simulated(root, existing)
        else:
            if existing.get("metadata", {}) != json.loads(json.dumps(identity)):
                raise DataError(f"{root}: holds another corpus (other config or seed); pass --overwrite to replace it")
            listed = existing.get("dialogs", {})
            if len(listed) >= config.dialogs:
                raise DataError(
                    f"{root}: exists and is complete ({len(listed)} dialogs); pass --overwrite to regenerate"
                )
            resume = True
    writer = FolderCorpusWriter(root, name="simulated", metadata=identity, resume=resume)
    (root / HIDDEN).mkdir(exist_ok=True)
    if resume:
        remove_temporaries(root / HIDDEN)  # of a hidden-truth write that was killed
    todo = [i for i, (dialog_id, _) in enumerate(dialog_ids(config)) if dialog_id not in writer.written]
    batches = [todo[k : k + batch] for k in range(0, len(todo), batch)]
    config_json = json.dumps(config.to_dict())
    workers = max(1, min(workers or default_workers(), len(batches) or 1))
    from tqdm import tqdm

    bar = tqdm(total=config.dialogs, initial=config.dialogs - len(todo), unit="dialog", disable=not progress)
    if not in_parallel(workers) or not batches:
        for b in batches:
            for dialog_id, entry in _write_batch(str(root), config_json, seed, b):
                writer.add(dialog_id, entry)
                bar.update(1)
    else:
        with worker_pool(workers, "fork") as pool:
            futures = [pool.submit(_write_batch, str(root), config_json, seed, b) for b in batches]
            for future in as_completed(futures):
                for dialog_id, entry in future.result():
                    writer.add(dialog_id, entry)
                    bar.update(1)
    bar.close()
    return root
