"""Collection of the whole tree: an adapter's module is imported (doctests) only where its framework is."""

import importlib.util

collect_ignore = [
    f"src/backchannel/agent/{module}.py"
    for module, framework in (("pipecat", "pipecat"), ("livekit", "livekit.agents"))
    if importlib.util.find_spec(framework.split(".")[0]) is None or importlib.util.find_spec(framework) is None
]
