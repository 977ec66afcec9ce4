"""Protocol ``bc/1`` of the live agent, independent of the WebSocket library that carries it (``docs/agent.md``).

A :class:`Connection` is one WebSocket's protocol as a state machine its transport drives, in the
sans-I/O manner of h11 and wsproto: the transport hands it each message (:meth:`Connection.receive`)
and tells it when the client went away; the connection answers through the :class:`Transport` it was
given (``send``, ``close``, ``pause_reading``). Two transports drive it: picows for ``agent serve``
(``_server.py``: the fastest measured, about 2.5× less CPU per message than uvicorn's ASGI path) and
ASGI for embedding in another server and for in-process tests (``_asgi.py``). Both carry the same
protocol, errors and metrics, because both are this module.

Each session has its own :class:`~backchannel.agent._agent.Stream` (audio buffer and resampler,
gate — the laugh's bout gate or, for a model of several kinds, the K-kind gate —, draws) and a row
of one shared batch extractor and network backend. ``session.started`` names the model's actions;
each decision's ``action`` is a kind's name and its ``q`` an object over every action name. The
features and networks of all sessions step together: a frame's whole steps go to a :class:`Batcher`,
which steps whatever is pending at that moment as one batch (it never waits for more), so sessions
share the cost without waiting on each other.

A connection handles one message at a time, in order: while a frame's steps are at the batcher (or
the session is held to real-time pace) later messages wait in its inbox, and a full inbox stops the
transport reading that client, so a client that sends faster than real time is slowed by TCP
back-pressure (with ``pace: realtime``, held to at most ``max_lead_s`` ahead of the wall clock),
never by unbounded buffers.

Errors are JSON ``{"type": "error", "code": ..., "message": ...}``. Codes that leave the stream
usable (``bad_json``, ``unknown_type``, ``bad_message``) keep the session open; the others
(``unauthorized``, ``no_session``, ``start_timeout``, ``bad_protocol``, ``bad_format``, ``bad_frame``,
``frame_too_large``, ``session_exists``, ``busy``, ``bad_audio``, ``internal``) close it (1008
policy, 1003 data, 1013 busy, 1011 internal); ``worker_lost`` (1012) comes from the supervisor of
``--workers`` (``_server.py``). Every field of ``session.start`` is checked before a session takes
anything, so a refused start holds nothing.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import gc
import hmac
import json
import math
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from backchannel.actions import ActionModel
from backchannel.agent._agent import StepDecision, Stream, _actions, _threshold
from backchannel.agent._model import AgentModel
from backchannel.errors import BackchannelError, ParameterError, field_error_if
from backchannel.features import BatchStreamingExtractor, frame_feature_names

__all__ = ["LATENCY_BUCKETS_MS", "PROTOCOL", "Connection", "ServerConfig", "ServerState", "Transport"]

PROTOCOL = "bc/1"
ENCODINGS = ("pcm_s16le",)
RECOVERABLE = ("bad_json", "unknown_type", "bad_message")
LATENCY_BUCKETS_MS = (0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 250.0, 1000.0)
"""upper bounds of the decision latency histogram of ``/metrics`` (Prometheus ``le``), in ms"""
INBOX_LIMIT = 16
"""messages a connection holds while busy before its transport stops reading that client"""
MAX_JSON_CHARS = 16384
"""the longest text message read as a control message (``bad_json`` beyond it; the session goes on)"""
MAX_JSON_DEPTH = 8
"""the deepest nesting of arrays and objects in a control message (``session.start`` needs 3)"""
MAX_JSON_DIGITS = 40
"""the most digits of an integer in a control message (a seed below 2**64 has 20)"""
SHARE_STEPS = 4
"""the most steps of one session the batcher takes in a round (100 ms of audio): a session with more
pending waits for the next round, so one client's backlog never delays the others' decisions"""
SEED_LIMIT = 2**64
"""``policy.seed`` is an integer 0 .. SEED_LIMIT - 1 (``agent run --seed`` the same)"""


@dataclass(frozen=True)
class ServerConfig:
    """Limits and defaults of the server."""

    token: str | None = None
    """required of every client (``?token=`` or ``Authorization: Bearer``) when set"""
    max_sessions: int = 1000
    """connections held at once, with a session or still without one (``busy`` beyond them)"""
    start_timeout_s: float = 10.0
    """a connection that has sent no ``session.start`` this long after it opened is closed (``start_timeout``)"""
    max_frame_s: float = 1.0
    """the longest frame accepted (a frame is any whole number of 10 ms)"""
    max_lead_s: float = 2.0
    """pace realtime: how far a session's stream time may run ahead of the wall clock before it is held"""
    sample_rates: tuple[int, int] = (8000, 48000)
    """the input rates accepted (resampled to the features' rate)"""
    demo: bool = False
    """also serve the browser demo at ``/`` (microphone in, laughs / nods / smiles / mm-hmm out)"""
    latency_window: int = 20000
    """decisions kept for the latency quantiles of ``/metrics``"""

    def __post_init__(self) -> None:
        field_error_if(self.max_sessions < 1, self, "max_sessions", "must be >= 1")
        field_error_if(not self.start_timeout_s > 0, self, "start_timeout_s", "must be > 0")


StepResult = tuple[list[np.ndarray | None], np.ndarray]
"""a session's k steps: each step's Q (None before the first state) and its frame features (k, 19)"""


@dataclass(eq=False)
class _Job:
    """One session's submitted steps at the batcher, stepped a share at a time, and what they gave so far."""

    row: int
    samples: np.ndarray
    done: Callable[[StepResult | BaseException], None]
    qs: list[np.ndarray | None]
    frames: np.ndarray
    at: int = 0
    """the next step to take"""


class Batcher:
    """Steps features and network for every session with pending audio, as one batch each round.

    Each session is a row of one :class:`BatchStreamingExtractor` and of the network backend. A round
    runs at the event loop's next turn after the first submission and takes whatever steps are
    pending at that moment (it never waits for more), at most :data:`SHARE_STEPS` of each session: the
    t-th of them of every session is stepped as one batch through the extractor, and the rows that
    have a state through the network. A session with more steps pending (a free-paced client's long
    frames) takes its turn again in the next round, after the loop has read what arrived meanwhile, so
    its backlog never lengthens the others' round. Made on the loop it serves.
    """

    def __init__(self, model: AgentModel) -> None:
        self.backend = model.backend
        self.backend.reset(0)
        self.extractor = BatchStreamingExtractor(model.features, 0)
        self.free: list[int] = []
        self.rows = 0
        self.pending: list[_Job] = []
        self.loop = asyncio.get_running_loop()
        self.scheduled = False
        self.batches = 0
        self.batched_rows = 0
        self.rounds = 0

    def take_row(self) -> int:
        if self.free:
            row = self.free.pop()
        else:
            row = self.rows
            self.rows += 1
            self.backend.ensure(self.rows)
            self.extractor.ensure(self.rows)
        self.backend.clear(row)
        self.extractor.clear(row)
        return row

    def give_back(self, row: int) -> None:
        self.free.append(row)

    def _job(self, row: int, samples: np.ndarray, done: Callable[[StepResult | BaseException], None]) -> _Job:
        width = self.extractor.config.n_frame_features
        return _Job(row, samples, done, [None] * len(samples), np.empty((len(samples), width), np.float32))

    def submit(self, row: int, samples: np.ndarray, done: Callable[[StepResult | BaseException], None]) -> None:
        """One session's k consecutive steps of audio (k, hop); ``done`` gets their :data:`StepResult`
        (or the exception that failed a round) once the rounds that take them have run."""
        self.pending.append(self._job(row, samples, done))
        self._schedule()

    def step_now(self, work: list[tuple[int, np.ndarray]]) -> list[StepResult]:
        """Step ``(row, samples)`` of several rows to their end at once, outside the loop's rounds (the warm-up)."""
        jobs = [self._job(row, samples, lambda _: None) for row, samples in work]
        while any(job.at < len(job.samples) for job in jobs):
            self._step(jobs)
        return [(job.qs, job.frames) for job in jobs]

    def _schedule(self) -> None:
        if not self.scheduled:
            self.scheduled = True
            self.loop.call_soon(self._round)

    def _round(self) -> None:
        self.scheduled = False
        self.rounds += 1
        jobs, self.pending = self.pending, []
        try:
            self._step(jobs)
        except Exception as exc:  # features or network failed: every waiting session hears it
            for job in jobs:
                job.done(exc)
            return
        for job in jobs:
            if job.at < len(job.samples):
                self.pending.append(job)  # its next share, in a round after what arrives meanwhile
            else:
                job.done((job.qs, job.frames))
        if self.pending:
            self._schedule()

    def _step(self, jobs: list[_Job]) -> None:
        """Up to :data:`SHARE_STEPS` steps of each job, the t-th of every job that has one as one batch."""
        for _ in range(SHARE_STEPS):
            live = [job for job in jobs if job.at < len(job.samples)]
            if not live:
                return
            rows = np.array([job.row for job in live], np.int64)
            states, ready = self.extractor.push_rows(rows, np.stack([job.samples[job.at] for job in live]))
            for j, job in enumerate(live):
                job.frames[job.at] = self.extractor.last_frames[j]
            stated = np.flatnonzero(ready)
            if len(stated):
                q = self.backend.step(states[stated], rows[stated])
                for k, j in enumerate(stated.tolist()):
                    live[j].qs[live[j].at] = q[k]
                self.batches += 1
                self.batched_rows += len(stated)
            for job in live:
                job.at += 1


@dataclass
class Metrics:
    """The counters of ``/metrics`` (Prometheus text) of one server process."""

    sessions: int = 0
    connections: int = 0
    """open connections, with a session or not (what ``max_sessions`` bounds)"""
    sessions_total: int = 0
    frames: int = 0
    decisions: int = 0
    errors: collections.Counter[str] = field(default_factory=collections.Counter)
    latency_ms: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=20000))
    """received -> sent of the last decisions of real-time-paced sessions (the quantiles' window)"""
    histogram: list[int] = field(default_factory=lambda: [0] * (len(LATENCY_BUCKETS_MS) + 1))
    """every real-time-paced decision's received -> sent, counted in LATENCY_BUCKETS_MS (the last: beyond them)"""
    latency_sum_ms: float = 0.0
    paused: collections.Counter[str] = field(default_factory=collections.Counter)
    """times a client's reading was stopped, by why: ``inbox`` (it sent faster than its steps were
    decided) or ``unread`` (its replies waited unsent: it does not read)"""

    def decided(self, latency_ms: float) -> None:
        self.latency_ms.append(latency_ms)
        self.histogram[bisect.bisect_left(LATENCY_BUCKETS_MS, latency_ms)] += 1
        self.latency_sum_ms += latency_ms

    def text(self, batcher: Batcher) -> str:
        lat = np.array(self.latency_ms) if self.latency_ms else np.zeros(1)
        lines = [
            f"backchannel_sessions {self.sessions}",
            f"backchannel_connections {self.connections}",
            f"backchannel_batcher_rows_held {batcher.rows - len(batcher.free)}",
            f"backchannel_batcher_rows {batcher.rows}",
            f"backchannel_batcher_rounds_total {batcher.rounds}",
            f"backchannel_sessions_total {self.sessions_total}",
            f"backchannel_frames_total {self.frames}",
            f"backchannel_decisions_total {self.decisions}",
            f"backchannel_network_batches_total {batcher.batches}",
            f"backchannel_network_rows_total {batcher.batched_rows}",
        ]
        lines += [f'backchannel_errors_total{{code="{c}"}} {n}' for c, n in sorted(self.errors.items())]
        lines += [f'backchannel_reading_paused_total{{reason="{r}"}} {n}' for r, n in sorted(self.paused.items())]
        for q in (0.5, 0.9, 0.99):
            lines.append(f'backchannel_decision_latency_ms{{quantile="{q}"}} {float(np.quantile(lat, q)):.4f}')
        counts = np.cumsum(self.histogram)
        for le, n in zip([*map(str, LATENCY_BUCKETS_MS), "+Inf"], counts, strict=True):
            lines.append(f'backchannel_decision_latency_hist_ms_bucket{{le="{le}"}} {int(n)}')
        lines.append(f"backchannel_decision_latency_hist_ms_sum {self.latency_sum_ms:.3f}")
        lines.append(f"backchannel_decision_latency_hist_ms_count {int(counts[-1])}")
        return "\n".join(lines) + "\n"


class _BadJson(Exception):
    """A text message that is not JSON, or JSON beyond the bounds of a control message."""


_STRINGS = re.compile(r'"(?:[^"\\]|\\.)*"')
_BRACKETS = str.maketrans({"[": "(", "{": "(", "]": ")", "}": ")"})


def _too_deep(text: str) -> bool:
    """Whether ``text`` nests arrays and objects deeper than :data:`MAX_JSON_DEPTH` (outside its strings)."""
    bare = _STRINGS.sub("", text).translate(_BRACKETS)
    if bare.count("(") <= MAX_JSON_DEPTH:
        return False
    codes = np.frombuffer(bare.encode("utf-8", "replace"), np.uint8)
    depth = np.cumsum((codes == ord("(")).astype(np.int32) - (codes == ord(")")))
    return bool(depth.max() > MAX_JSON_DEPTH)


def _bounded_int(digits: str) -> int:
    if len(digits.lstrip("-")) > MAX_JSON_DIGITS:
        raise _BadJson(f"an integer of {len(digits.lstrip('-'))} digits: at most {MAX_JSON_DIGITS}")
    return int(digits)


def _no_constant(name: str) -> float:
    raise _BadJson(f"{name} is not JSON")


def _parse_json(text: str) -> Any:
    """A control message's JSON, bounded (size, depth, digits): a :class:`_BadJson` otherwise, never a
    RecursionError or an int conversion's ValueError."""
    if len(text) > MAX_JSON_CHARS:
        raise _BadJson(f"a text message of {len(text)} characters: at most {MAX_JSON_CHARS}")
    if _too_deep(text):
        raise _BadJson(f"nested deeper than {MAX_JSON_DEPTH} arrays or objects")
    try:
        return json.loads(text, parse_int=_bounded_int, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise _BadJson(f"not JSON ({exc.msg} at character {exc.pos})") from None


class _Close(Exception):
    def __init__(self, code: str, message: str, close: int) -> None:
        super().__init__(message)
        self.code, self.message, self.close = code, message, close


def _decision_message(
    d: StepDecision, compute_ms: float, features: dict[str, float] | None, names: tuple[str, ...] = ("none", "laugh")
) -> str:
    """The ``decision`` message of one :meth:`Stream.step` as JSON text, written directly (the server
    sends 40 a second per session).

    ``action`` is the kind performed (``"none"``, ``"laugh"``, ...), ``onset`` whether its bout starts
    here, ``chosen`` whether the policy chose to act, ``q`` an object over ``names``. A model of several
    kinds also says which kind it chose (``choice``); a laugh-only model's message is as it always was.
    """
    if all(math.isfinite(v) for v in d.q):
        q = "{" + ", ".join(f'"{n}": {round(v, 6)!r}' for n, v in zip(names, d.q, strict=True)) + "}"
    else:
        q = "null"
    choice = "" if len(names) == 2 else f', "choice": "{names[d.choice]}"'
    text = (
        f'{{"type": "decision", "step": {d.step}, "t_ms": {int(round(d.time_s * 1000))}, '
        f'"action": "{names[d.code]}", "onset": {"true" if d.onset else "false"}, '
        f'"chosen": {"true" if d.choice else "false"}{choice}, "q": {q}, '
        f'"compute_ms": {round(compute_ms, 4)!r}'
    )
    if features is not None:
        text += ', "features": ' + json.dumps(features)
    return text + "}"


def _strict_number(value: object, name: str) -> float:
    """A JSON number (not a boolean, not a string), finite: a ``bad_format`` :class:`_Close` otherwise."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _Close("bad_format", f"{name} {value!r}: expected a finite number", 1003)
    return float(value)


def _choice(value: object, name: str, allowed: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise _Close("bad_format", f"{name} {value!r}: expected {' or '.join(map(repr, allowed))}", 1003)
    return value


@dataclass(frozen=True)
class _Settings:
    """A ``session.start`` message, every field checked: what a session needs before it takes a batcher row."""

    rate: int
    emit: str
    pace: str
    threshold: float
    seed: int
    actions: ActionModel
    features: tuple[tuple[str, int], ...]
    session_id: str


def _settings(start: dict[str, Any], model: AgentModel, config: ServerConfig) -> _Settings:
    """The checked settings of ``start``, or a :class:`_Close` naming the first field that is wrong
    (nothing is taken before every field has passed, so a refused start holds nothing)."""
    if start.get("protocol", PROTOCOL) != PROTOCOL:
        raise _Close("bad_protocol", f"protocol {start.get('protocol')!r}: this server speaks {PROTOCOL}", 1008)
    audio = start.get("audio", {})
    if not isinstance(audio, dict):
        raise _Close("bad_format", "'audio' must be an object", 1003)
    _choice(audio.get("encoding", "pcm_s16le"), "encoding", ENCODINGS)
    rate = audio.get("sample_rate", 16000)
    lo, hi = config.sample_rates
    if not isinstance(rate, int) or isinstance(rate, bool) or not lo <= rate <= hi or rate % 100:
        raise _Close("bad_format", f"sample_rate {rate!r}: expected an integer {lo}..{hi} Hz, a multiple of 100", 1003)
    channels = audio.get("channels", 1)
    if not isinstance(channels, int) or isinstance(channels, bool) or channels != 1:
        raise _Close("bad_format", f"channels {channels!r}: expected 1 (the user's microphone)", 1003)
    policy = start.get("policy", {})
    if not isinstance(policy, dict):
        raise _Close("bad_format", f"policy {policy!r}: expected an object", 1003)
    seed = policy.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < SEED_LIMIT:
        raise _Close("bad_format", f"policy.seed {seed!r}: expected an integer 0..2**64-1", 1003)
    gap = policy.get("min_gap_ms")
    gap_s = None if gap is None else _strict_number(gap, "policy.min_gap_ms") / 1000
    try:
        threshold = _threshold(_strict_number(policy.get("threshold", 0.5), "policy.threshold"))
        actions = _actions(model, gap_s)
    except ParameterError as exc:
        raise _Close("bad_format", f"policy: {exc}", 1003) from None
    names = frame_feature_names(model.features)
    wanted = start.get("features", [])
    if not isinstance(wanted, list) or not all(isinstance(n, str) and n in names for n in wanted):
        raise _Close("bad_format", f"features {wanted!r}: expected a list of frame features of {names}", 1003)
    session_id = start.get("session_id", "")
    if not isinstance(session_id, str):
        raise _Close("bad_format", f"session_id {session_id!r}: expected a string", 1003)
    return _Settings(
        rate=rate,
        emit=_choice(start.get("emit", "all"), "emit", ("all", "changes")),
        pace=_choice(start.get("pace", "realtime"), "pace", ("realtime", "free")),
        threshold=threshold,
        seed=seed,
        actions=actions,
        features=tuple((n, names.index(n)) for n in wanted),
        session_id=session_id[:100],
    )


class _Session:
    """One session of a connection: its checked settings, its stream and its batcher row."""

    def __init__(self, settings: _Settings, model: AgentModel, batcher: Batcher, config: ServerConfig) -> None:
        s = settings
        self.emit, self.pace, self.features, self.id, self.rate = s.emit, s.pace, s.features, s.session_id, s.rate
        self.frame_bytes = 2 * s.rate // 100  # 10 ms of 16-bit samples
        self.max_bytes = int(config.max_frame_s * 100) * self.frame_bytes
        self.batcher, self.config = batcher, config
        self.row = batcher.take_row()
        try:
            self.stream = Stream(model, s.actions, threshold=s.threshold, seed=s.seed, input_rate=s.rate, row=self.row)
        except BaseException:
            batcher.give_back(self.row)  # whatever failed, the row is not lost with it
            raise
        self.names = model.action_names
        self.samples = 0
        self.frames = 0
        self.decisions = 0
        self.started = time.perf_counter()
        self.received = self.started
        """when the last frame arrived (its last sample completes the steps it decides)"""
        self.last_code = 0
        """the action code of the last step decided (0: none)"""

    def close(self) -> None:
        self.batcher.give_back(self.row)

    def hear(self, data: bytes, received: float) -> np.ndarray:
        """A frame of PCM received at ``received`` (perf_counter): the whole steps it completes (k, hop)."""
        self.received = received
        if len(data) % self.frame_bytes:
            raise _Close(
                "bad_frame",
                f"a frame of {len(data)} bytes: expected a whole number of 10 ms ({self.frame_bytes} bytes at "
                f"{self.rate} Hz, 16-bit mono)",
                1003,
            )
        if len(data) > self.max_bytes:
            raise _Close("frame_too_large", f"a frame of {len(data)} bytes: at most {self.max_bytes}", 1003)
        self.samples += len(data) // 2
        self.frames += 1
        return self.stream.hear_pcm(data)

    def decide(self, qs: list[np.ndarray | None], frames: np.ndarray) -> list[str]:
        """The decisions of the steps the last frame completed, given their Q-values: the messages to send."""
        steps = [self.stream.step(q) for q in qs]
        compute = (time.perf_counter() - self.received) * 1000
        out = []
        every = self.emit == "all"
        for i, step in enumerate(steps):
            if every or step.code != self.last_code:
                shown = {n: round(float(frames[i, j]), 4) for n, j in self.features} if self.features else None
                out.append(_decision_message(step, compute, shown, self.names))
            self.last_code = step.code
        self.decisions += len(steps)
        return out

    def hold_s(self) -> float:
        """pace realtime: how long to wait before the next frame (the stream ran more than
        max_lead_s ahead of the wall clock), else 0."""
        if self.pace != "realtime":
            return 0.0
        lead = self.samples / self.rate - (time.perf_counter() - self.started)
        return max(0.0, lead - self.config.max_lead_s)


class Transport(Protocol):
    """What a :class:`Connection` needs of the WebSocket that carries it (picows or ASGI implement it)."""

    def send(self, text: str) -> None:
        """Queue one text message to the client (never blocks)."""

    def close(self, code: int) -> None:
        """Send a close frame with ``code`` after what was queued, and end the connection."""

    def pause_reading(self) -> None:
        """Stop reading this client's messages (its inbox is full): TCP back-pressure slows it."""

    def resume_reading(self) -> None:
        """Read this client's messages again."""

    def idle(self) -> None:
        """The connection has handled every message it was given (a transport that reads one message
        at a time reads the next)."""


class HttpReply(NamedTuple):
    status: int
    content_type: str
    body: bytes


_DEMO_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".wav": "audio/wav"}


class ServerState:
    """What every connection of one server process shares: the model, the limits, the metrics, the
    batcher (made on the event loop at its first use) and the small HTTP routes."""

    def __init__(self, model: AgentModel, config: ServerConfig | None = None) -> None:
        self.model = model
        self.config = c = config or ServerConfig()
        self.metrics = Metrics(latency_ms=collections.deque(maxlen=c.latency_window))
        self._batcher: Batcher | None = None
        self.unsent: Callable[[], int] | None = None
        """the bytes written to clients and not yet sent, over every connection (given by the transport)"""
        self._demo: dict[str, HttpReply] = {}
        if c.demo:
            static = Path(__file__).parent / "demo"
            rate = model.features.sample_rate
            for path in static.iterdir():
                if path.suffix in _DEMO_TYPES:
                    self._demo[path.name] = HttpReply(200, _DEMO_TYPES[path.suffix], path.read_bytes())
            for name, sound in (("laugh.wav", _sound_wav("laugh", rate)), ("mmhmm.wav", _sound_wav("verbal", rate))):
                self._demo[name] = HttpReply(200, "audio/wav", sound)  # synthesised once

    @property
    def batcher(self) -> Batcher:
        if self._batcher is None:
            self._batcher = Batcher(self.model)
        return self._batcher

    def warm_up(self, rows: int = 4) -> None:
        """Step the features and the network past the first state, for one row and for ``rows`` at once,
        before any client is admitted: the first sessions do not pay for first calls (compiled kernels,
        the run-time's first runs). The rows are given back clean and the batch counters start at 0."""
        batcher = self.batcher
        c = self.model.features
        noise = np.random.default_rng(0).normal(0, 1e-3, (c.window_frames + 2, c.hop_length)).astype(np.float32)
        taken = [batcher.take_row() for _ in range(rows)]
        for width in (1, rows):
            batcher.step_now([(row, noise) for row in taken[:width]])
        for row in taken:
            batcher.give_back(row)
        batcher.batches = batcher.batched_rows = 0

    def http(self, path: str, *, authorised: bool = True) -> HttpReply:
        """The reply to ``GET path`` (the query left out): ``/health``, ``/metrics`` (to a client that gave
        the token, when one is set), the demo's pages."""
        if path == "/metrics" and not authorised:
            return HttpReply(401, "text/plain; charset=utf-8", b"a missing or wrong token")
        if path == "/health":
            # the pid tells a server's --workers apart (each answers for itself)
            health = {"status": "ok", "sessions": self.metrics.sessions, "protocol": PROTOCOL, "pid": os.getpid()}
            return HttpReply(200, "application/json", json.dumps(health).encode())
        if path == "/metrics":
            text = self.metrics.text(self.batcher) + f"backchannel_worker_pid {os.getpid()}\n"
            text += f"backchannel_gc_frozen_objects {gc.get_freeze_count()}\n"  # out of the collector's sight
            if self.unsent is not None:
                text += f"backchannel_unsent_bytes {self.unsent()}\n"
            return HttpReply(200, "text/plain; version=0.0.4", text.encode())
        if self._demo:
            name = "index.html" if path == "/" else path.removeprefix("/demo/")
            if path in ("/", f"/demo/{name}") and name in self._demo:
                return self._demo[name]
        return HttpReply(404, "text/plain; charset=utf-8", b"not found")


def authorised(token: str | None, query_token: str | None, authorization: str) -> bool:
    """Whether a client gave the server's token (``?token=`` or ``Authorization: Bearer``); always, without one."""
    if token is None:
        return True
    given = query_token or ""
    if authorization.lower().startswith("bearer "):
        given = given or authorization[7:]
    return hmac.compare_digest(given.encode(), token.encode())


class Connection:
    """bc/1 over one WebSocket, driven by its transport: one message at a time, in order.

    ``receive`` takes each text (str) or binary (bytes) message; ``disconnected`` says the client went
    away. A frame whose steps are at the batcher, or a session held to real-time pace, makes the
    connection *busy*: later messages wait in its inbox (the transport stops reading at
    :data:`INBOX_LIMIT`), and are handled in order once it is free. The session's batcher row is given
    back only when nothing of it is at the batcher, so a new session never inherits a pending step.
    """

    def __init__(self, state: ServerState, transport: Transport, *, authorised: bool) -> None:
        self.state, self.transport = state, transport
        self.session: _Session | None = None
        self.inbox: collections.deque[tuple[str | bytes, float]] = collections.deque()
        self.busy = False
        """a frame's steps are at the batcher, or the session is held to real-time pace"""
        self.blocked = False
        """the client does not read what was sent (the transport's buffer is full)"""
        self.closed = False
        """closed by either side: nothing more is handled or sent"""
        self._paused = False
        self._counted = False
        """this connection is one of the ``max_sessions`` held (with a session or not)"""
        self._timer: asyncio.TimerHandle | None = None
        c, metrics = state.config, state.metrics
        if not authorised:
            self._fail(_Close("unauthorized", "a missing or wrong token", 1008))
        elif metrics.connections >= c.max_sessions:
            self._fail(_Close("busy", f"the server holds its maximum of {c.max_sessions} connections", 1013))
        else:
            metrics.connections += 1
            self._counted = True
            self._timer = asyncio.get_running_loop().call_later(c.start_timeout_s, self._start_timed_out)

    def _start_timed_out(self) -> None:
        self._timer = None
        if self.session is None and not self.closed:
            self._fail(_Close("start_timeout", f"no session.start within {self.state.config.start_timeout_s} s", 1008))

    def _closing(self) -> None:
        """Closed, by either side: nothing more is handled, and the connection no longer counts."""
        self.closed = True
        self.inbox.clear()
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._counted:
            self._counted = False
            self.state.metrics.connections -= 1

    @property
    def idle(self) -> bool:
        return not self.busy and not self.blocked and not self.inbox

    def receive(self, message: str | bytes) -> None:
        """One message from the client: handled now, or after those before it."""
        if self.closed:
            return
        received = time.perf_counter()
        if self.busy or self.blocked or self.inbox:
            self.inbox.append((message, received))
            if len(self.inbox) >= INBOX_LIMIT and not self._paused:
                self._paused = True
                self.state.metrics.paused["inbox"] += 1
                self.transport.pause_reading()
            return
        self._handle(message, received)
        if self.idle and not self.closed:
            self.transport.idle()

    def pause_sending(self) -> None:
        """The client does not read what was sent: handle nothing more of it until it does, so its
        replies stop piling up here (its transport stops reading it too)."""
        self.blocked = True

    def resume_sending(self) -> None:
        """The client read what was waiting: go on with its inbox."""
        self.blocked = False
        if not self.closed:
            self._drain()

    def disconnected(self) -> None:
        """The client went away (mid-frame or not), or the server is shutting down: this session only."""
        self._closing()
        if not self.busy:
            self._release()

    def _release(self) -> None:
        if self.session is not None:
            self.state.metrics.sessions -= 1
            self.session.close()
            self.session = None

    def _handle(self, message: str | bytes, received: float) -> None:
        try:
            if isinstance(message, bytes):
                self._frame(message, received)
            else:
                self._text(message)
        except _Close as exc:
            self._fail(exc)
        except BackchannelError as exc:  # e.g. non-finite audio after decoding: that session only
            self._fail(_Close("bad_audio", str(exc), 1003))
        except Exception as exc:  # a bug: that session ends with a code (its row given back), the server goes on
            self._fail(_Close("internal", f"the server failed ({type(exc).__name__}: {exc})", 1011))

    def _error(self, code: str, message: str) -> None:
        self.state.metrics.errors[code] += 1
        self.transport.send(json.dumps({"type": "error", "code": code, "message": message}))

    def _fail(self, exc: _Close) -> None:
        self._error(exc.code, exc.message)
        self._end(exc.close)

    def _end(self, code: int) -> None:
        self._closing()
        self.transport.close(code)
        if not self.busy:
            self._release()

    def _frame(self, data: bytes, received: float) -> None:
        if self.session is None:
            raise _Close("no_session", "audio before session.start", 1008)
        steps = self.session.hear(data, received)
        if len(steps):
            self.busy = True
            self.state.batcher.submit(self.session.row, steps, self._decided)
        else:
            self._framed(self.session, 0)

    def _decided(self, result: StepResult | BaseException) -> None:
        """The batcher's answer for the frame that made this connection busy."""
        self.busy = False
        session = self.session
        if self.closed or session is None:  # the client went away while its steps were at the batcher
            self._release()
            return
        try:
            if isinstance(result, BaseException):
                raise result
            before = session.decisions
            metrics = self.state.metrics
            timed = session.pace == "realtime"  # a free-paced client's frames wait behind its own, by design
            for text in session.decide(*result):
                self.transport.send(text)
                if timed:
                    metrics.decided(1000 * (time.perf_counter() - session.received))
            self._framed(session, session.decisions - before)
        except _Close as exc:
            self._fail(exc)
        except BackchannelError as exc:
            self._fail(_Close("bad_audio", str(exc), 1003))
        except Exception as exc:  # the features or the network failed: this session ends, the server goes on
            self._fail(_Close("internal", f"the server could not decide ({type(exc).__name__}: {exc})", 1011))
        self._drain()

    def _framed(self, session: _Session, decisions: int) -> None:
        metrics = self.state.metrics
        metrics.frames += 1
        metrics.decisions += decisions
        hold = session.hold_s()
        if hold > 0:
            self.busy = True
            asyncio.get_running_loop().call_later(hold, self._unhold)

    def _unhold(self) -> None:
        self.busy = False
        if self.closed:
            self._release()
            return
        self._drain()

    def _drain(self) -> None:
        while self.inbox and not self.busy and not self.blocked and not self.closed:
            message, received = self.inbox.popleft()
            self._handle(message, received)
        if self.closed:
            return
        if self._paused and len(self.inbox) < INBOX_LIMIT // 2:
            self._paused = False
            self.transport.resume_reading()
        if self.idle:
            self.transport.idle()

    def _text(self, text: str) -> None:
        try:
            event = _parse_json(text)
        except _BadJson as exc:
            self._error("bad_json", str(exc))
            return
        if not isinstance(event, dict) or not isinstance(event.get("type"), str):
            self._error("bad_message", "expected a JSON object with a string 'type'")
            return
        kind = event["type"]
        if kind == "session.start":
            self._start(event)
        elif kind == "agent.state":
            if self.session is None:
                raise _Close("no_session", "agent.state before session.start", 1008)
            speaking = event.get("speaking", False)
            if not isinstance(speaking, bool):
                self._error("bad_message", f"agent.state speaking {speaking!r}: expected true or false")
                return
            self.session.stream.speaking = speaking
        elif kind == "ping":
            self.transport.send(json.dumps({"type": "pong", "t": event.get("t")}))
        elif kind == "session.end":
            session = self.session
            if session is None:
                raise _Close("no_session", "session.end before session.start", 1008)
            ended = {
                "type": "session.ended",
                "frames": session.frames,
                "steps": session.stream.steps,
                "stream_ms": round(1000 * session.samples / session.rate),
            }
            self.transport.send(json.dumps(ended))
            self._end(1000)
        else:
            self._error("unknown_type", f"unknown message type {kind!r}")

    def _start(self, event: dict[str, Any]) -> None:
        state, model = self.state, self.state.model
        if self.session is not None:
            raise _Close("session_exists", "session.start twice on one connection", 1008)
        settings = _settings(event, model, state.config)
        self.session = session = _Session(settings, model, state.batcher, state.config)
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        state.metrics.sessions += 1
        state.metrics.sessions_total += 1
        started = {
            "type": "session.started",
            "protocol": PROTOCOL,
            "session_id": session.id,
            "hop_ms": round(session.stream.step_s * 1000, 3),
            "history_ms": round(model.features.window_frames * session.stream.step_s * 1000),
            "model": {"source": Path(model.source).name, "network": model.spec.get("network")},
            "actions": list(model.action_names),
        }
        self.transport.send(json.dumps(started))


def _sound_wav(kind: str, rate: int) -> bytes:
    """The sound the demo page plays at each onset of ``kind``: :func:`onset_sound` as a 16-bit WAV."""
    import io

    import soundfile as sf

    from backchannel.agent._run import onset_sound

    buffer = io.BytesIO()
    sf.write(buffer, onset_sound(kind, rate), rate, subtype="PCM_16", format="WAV")
    return buffer.getvalue()
