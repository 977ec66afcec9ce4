"""Every parameter of the simulated dyadic world, in one typed, documented, validated config."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from backchannel.config import config_from_dict, config_to_dict
from backchannel.errors import ParameterError, field_error_if

__all__ = ["SimConfig"]


@dataclass(frozen=True)
class SimConfig:
    """The simulated world: who talks when, what invites a laugh, how engagement moves, what is recorded.

    Rates are per second, durations in seconds, engagement in [0, 1]. ``docs/simulator.md`` explains
    the model. The defaults keep the paper's statistics (about 1.5 % of steps laugh) and were set by
    measurement (``scripts/tune_world.py``) so that, with the user's events as the reward, timing
    decides: deployed over 40 dialogs, the oracle is worth 1.47x the recorded behaviour, never
    laughing 0.90x and random bouts at the data's rate 0.86x.
    """

    # size
    persons_per_session: int = 2
    """persons who talk with each other in a session (the world is dyadic: exactly 2)"""
    sessions: int = 5
    """sessions, each with its own two persons (IEMOCAP: 5 sessions x 2 actors)"""
    dialogs: int = 151
    """dialogs in the corpus, spread evenly over the sessions"""
    minutes: float = 4.5
    """length of each dialog"""
    sample_rate: int = 16000
    """Hz of the rendered audio"""
    step_s: float = 0.025
    """seconds per world step (the feature step)"""

    # turn-taking
    turn_log_median_s: float = 2.6
    """median turn length (log-normal)"""
    turn_log_sigma: float = 0.55
    """sigma of log turn length"""
    turn_engagement_gain: float = 0.6
    """turns get longer by this factor times (engagement - 0.5)"""
    gap_mean_s: float = 0.6
    """mean gap between turns (negative gaps are overlaps)"""
    gap_sd_s: float = 0.8
    """spread of the gap"""
    gap_engagement_gain_s: float = 1.0
    """an engaged responder answers this much faster per unit of (engagement - 0.5)"""
    switch_prob: float = 0.85
    """probability that the next turn is the other person's"""
    syllable_rate: float = 4.5
    """syllables per second of ordinary speech"""
    listener_backchannel_rate: float = 0.1
    """verbal backchannels ("mm-hmm") per second of listening, at engagement 1"""

    # humour and laughter opportunities
    humor_prob: float = 0.25
    """probability that a turn invites a laugh, at engagement 0.5"""
    cue_s: float = 1.1
    """the prosodic cue fills the first part of a humorous turn"""
    cue_pitch_raise: float = 0.35
    """relative F0 raise during the cue"""
    cue_pitch_spread: float = 2.2
    """factor on F0 variability during the cue"""
    cue_energy_db: float = 6.0
    """louder by this during the cue"""
    cue_rate_factor: float = 1.35
    """faster syllables during the cue"""
    cue_residue_max: float = 0.6
    """after the cue, a residue of random strength in [0, this] lasts to the end of the turn"""
    min_gap_after_cue_s: float = 1.3
    """a humorous turn lasts at least this long after its cue, so the opportunity is > 1 s after it"""
    opportunity_s: float = 1.6
    """a laugh is welcome from the end of a humorous turn for this long"""

    # engagement
    engagement_low: float = 0.35
    """persons' baseline engagement is uniform in [low, high]"""
    engagement_high: float = 0.65
    """see engagement_low"""
    drift_tau_s: float = 120.0
    """engagement relaxes to the baseline with this time constant"""
    hit_gain: float = 0.5
    """a partner's laugh inside my opportunity moves my engagement this far towards 1"""
    out_of_place_loss: float = 0.25
    """a partner's laugh outside any opportunity moves my engagement this far towards 0"""
    ignored_loss: float = 0.15
    """an opportunity that closes without a laugh moves my engagement this far towards 0"""
    annoyance_tau_s: float = 25.0
    """each laugh of the partner adds 1 to my annoyance, which decays with this time constant"""
    annoyance_threshold: float = 2.0
    """annoyance above this wears engagement down ..."""
    annoyance_rate: float = 0.03
    """... at this rate per second per unit above the threshold"""

    # connection events (rates per second, made of engagement e)
    nod_base: float = 0.005
    """nods per second of listening: base + gain * e^2"""
    nod_gain: float = 0.6
    """see nod_base"""
    smile_base: float = 0.003
    """smiles per second: base + gain * e"""
    smile_gain: float = 0.1
    """see smile_base"""
    shake_rate: float = 0.006
    """head shakes per second of listening, times (1.5 - e)"""
    gaze_on_s: float = 2.0
    """mean look at the partner: on + gain * e seconds"""
    gaze_on_gain_s: float = 6.0
    """see gaze_on_s"""
    gaze_off_s: float = 14.0
    """mean look away: off - gain * e seconds"""
    gaze_off_gain_s: float = 5.0
    """see gaze_off_s"""
    adjacency_gap_s: float = 0.5
    """a turn that starts within this of the partner's turn end is an adjacency pair"""
    reward_window_s: float = 15.0
    """pace = connection events in [t, t + window) / window"""

    # the recorded (human, imperfect) laugh behaviour
    hit_prob: float = 0.3
    """probability of laughing at an opportunity ..."""
    late_prob: float = 0.35
    """... of which this fraction comes late (after the window: out of place)"""
    spontaneous_rate: float = 1 / 200
    """laughs per second out of nowhere"""
    laugh_median_s: float = 1.2
    """median laugh length (log-normal, sigma 0.35)"""
    laugh_merge_s: float = 0.75
    """a laugh resumed within this of the person's last one continues it: no new connection event,
    but half a unit of the partner's annoyance (flickering earns nothing while it lasts; short laughs
    spaced wider than this still count, see docs/simulator.md)"""

    # more backchannel kinds than laughs (only when ``kinds`` names more than laughs; see docs/simulator.md)
    kinds: tuple[str, ...] = ("laugh",)
    """the listener's backchannel kinds the world gives openings and effects to (any of laugh, nod,
    head_shake, smile, verbal); ("laugh",) is the paper's world, unchanged number for number"""
    negative_prob: float = 0.15
    """probability that a plain turn is a negative statement (a head shake is welcome after it)"""
    negative_cue: float = 0.6
    """a negative statement's voice: the humour cue's changes turned the other way, at this strength
    (lower, flatter, quieter, slower) for the whole turn"""
    pause_prob: float = 0.5
    """probability that a plain turn of at least 3 s holds a turn-internal pause ("mm-hmm" is welcome)"""
    pause_s: float = 0.5
    """length of a turn-internal pause"""
    opening_s: float = 1.2
    """a nod (after a plain turn), a head shake (after a negative one) or an "mm-hmm" (in a pause) is
    welcome for this long; a smile while the partner tells a humorous turn"""
    nod_hit_gain: float = 0.15
    """a nod in its opening moves the speaker's engagement this far towards 1 (half in a pause)"""
    shake_hit_gain: float = 0.3
    """a head shake after a negative statement"""
    verbal_hit_gain: float = 0.15
    """an "mm-hmm" in a pause (half after a plain turn)"""
    smile_hit_gain: float = 0.12
    """a smile while the partner tells a humorous turn or in its laugh opportunity"""
    wrong_kind_loss: float = 0.3
    """a laugh or smile at a negative statement, a head shake anywhere but after one: this far towards 0"""
    misplaced_loss: float = 0.04
    """a nod or "mm-hmm" outside any opening (interrupting): this far towards 0"""
    kind_hit_prob: float = 0.35
    """the recorded behaviour answers an opening with its kind with this probability (in the first
    70 % of the opening, as a per-step hazard), beside its spontaneous backchannels"""

    # audio
    noise_floor_db: float = -62.0
    """dBFS of the background noise in every channel"""
    crosstalk: float = 0.04
    """amplitude of the partner's voice leaking into a channel"""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                continue
            if value < 0 and f.name not in ("gap_mean_s", "noise_floor_db"):
                raise ParameterError(f"SimConfig.{f.name}={value!r} must be >= 0")
        probabilities = (
            "switch_prob hit_prob late_prob cue_residue_max hit_gain out_of_place_loss ignored_loss negative_prob "
            "pause_prob kind_hit_prob nod_hit_gain shake_hit_gain verbal_hit_gain smile_hit_gain wrong_kind_loss "
            "misplaced_loss negative_cue"
        )
        for name in probabilities.split():
            field_error_if(not 0 <= getattr(self, name) <= 1, self, name, "must be a probability in [0, 1]")
        from backchannel.actions import ACTION_KINDS

        if (
            "laugh" not in self.kinds
            or any(k not in ACTION_KINDS for k in self.kinds)
            or len(set(self.kinds)) != len(self.kinds)
        ):
            raise ParameterError(
                f"SimConfig.kinds={self.kinds!r} must be distinct kinds of {', '.join(ACTION_KINDS)}, laugh among them"
            )
        if not 0 <= self.engagement_low <= self.engagement_high <= 1:
            raise ParameterError(
                f"SimConfig.engagement_low={self.engagement_low!r} / engagement_high={self.engagement_high!r} "
                "must satisfy 0 <= low <= high <= 1"
            )
        two = self.persons_per_session == 2
        field_error_if(not two, self, "persons_per_session", "must be 2: a dialog has two persons")
        if self.sessions < 1 or self.dialogs < 1:
            raise ParameterError(f"SimConfig.sessions={self.sessions!r} and dialogs={self.dialogs!r} must be >= 1")
        field_error_if(self.minutes * 60 < 2 * self.reward_window_s / 15, self, "minutes", "is too short for a dialog")
        if self.sample_rate * self.step_s != int(self.sample_rate * self.step_s):
            raise ParameterError(f"SimConfig.step_s={self.step_s!r} must be a whole number of samples")
        for name in "turn_log_median_s syllable_rate drift_tau_s annoyance_tau_s laugh_median_s step_s".split():
            field_error_if(getattr(self, name) <= 0, self, name, "must be > 0")

    @property
    def multi(self) -> bool:
        """The world of several backchannel kinds (openings and effects beyond laughs)."""
        return self.kinds != ("laugh",)

    @property
    def hop(self) -> int:
        """Samples per step."""
        return int(round(self.sample_rate * self.step_s))

    @property
    def n_steps(self) -> int:
        """Steps per dialog."""
        return int(round(self.minutes * 60 / self.step_s))

    def steps(self, seconds: float) -> int:
        """Seconds as a whole number of steps (at least 1)."""
        return max(1, int(round(seconds / self.step_s)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SimConfig:
        """Inverse of :meth:`to_dict`."""
        return config_from_dict(cls, data)
