"""The real-time agent: the user's audio in, a backchannel decision every 25 ms out; export to ONNX.

docs/design.md box ``agent/``: it imports ``features``, ``learn``, the action model and ``config``, never
``evaluate`` or ``sim``. ``Agent`` runs one stream; ``load_agent_model`` reads a RUN folder or an
exported ONNX file (both self-sufficient); ``export_onnx`` writes the graph with explicit state.
"""

from backchannel.agent._agent import Agent, Decision, Stream
from backchannel.agent._asgi import create_app
from backchannel.agent._client import AsyncClient, Client, ServerError
from backchannel.agent._export import export_onnx
from backchannel.agent._model import METADATA_KEY, AgentModel, OnnxBackend, TorchBackend, load_agent_model
from backchannel.agent._protocol import PROTOCOL, ServerConfig
from backchannel.agent._run import Replay, run_recording
from backchannel.agent._server import serve

__all__ = [
    "METADATA_KEY",
    "PROTOCOL",
    "Agent",
    "AgentModel",
    "AsyncClient",
    "Client",
    "Decision",
    "Replay",
    "ServerConfig",
    "ServerError",
    "Stream",
    "create_app",
    "serve",
    "OnnxBackend",
    "TorchBackend",
    "export_onnx",
    "load_agent_model",
    "run_recording",
]
