"""A simulated dyadic world: the built-in corpus, and the ground truth that off-policy evaluation is checked against.

``simulate_corpus`` writes the corpus (folder format, hidden truth beside it); ``World`` is the
vectorised dynamics; ``BackchannelEnv`` / ``BackchannelVectorEnv`` (``gymnasium.make("backchannel/LaughSim-v0")``)
put an agent in it; ``deployed_value`` and ``branch_value`` give a policy's true value. All of them hear the
user through one ``UserMicrophone``, with the feature config of the policy's dataset (``features=``).
"""

from backchannel.sim._config import SimConfig
from backchannel.sim._corpus import HIDDEN, dialog_ids, simulate_corpus, simulate_dialogs
from backchannel.sim._corpus import _complete as simulated_corpus_complete
from backchannel.sim._env import ENV_ID, BackchannelEnv, BackchannelVectorEnv, register_envs
from backchannel.sim._microphone import UserMicrophone
from backchannel.sim._policies import (
    BoutPolicy,
    CallablePolicy,
    Never,
    Oracle,
    PolicyView,
    RandomBouts,
    RestrictedOracle,
    SimPolicy,
)
from backchannel.sim._truth import (
    Estimate,
    branch_value,
    branch_values_many,
    deployed_value,
    deployed_values_many,
    reward_of,
    user_events,
    window_values,
)
from backchannel.sim._world import EventLog, PersonParams, StepOut, World, behavior_laugh_propensity, response_hazard

register_envs()

__all__ = [
    "ENV_ID",
    "HIDDEN",
    "BackchannelEnv",
    "BackchannelVectorEnv",
    "BoutPolicy",
    "CallablePolicy",
    "Estimate",
    "EventLog",
    "Never",
    "Oracle",
    "PersonParams",
    "PolicyView",
    "RandomBouts",
    "RestrictedOracle",
    "SimConfig",
    "SimPolicy",
    "StepOut",
    "UserMicrophone",
    "World",
    "behavior_laugh_propensity",
    "response_hazard",
    "reward_of",
    "user_events",
    "branch_value",
    "branch_values_many",
    "deployed_value",
    "deployed_values_many",
    "dialog_ids",
    "register_envs",
    "simulate_corpus",
    "simulated_corpus_complete",
    "simulate_dialogs",
    "window_values",
]
