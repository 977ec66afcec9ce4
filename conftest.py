"""Collection of the whole tree: the Pipecat processor's module is imported (doctests) only where pipecat-ai is."""

import importlib.util

collect_ignore = [] if importlib.util.find_spec("pipecat") else ["src/backchannel/agent/pipecat.py"]
