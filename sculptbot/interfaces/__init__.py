"""Interfaces: every message type (the runtime's own re-exported here), and the domain facts every service
shares: the action (action.py), the cell's geometry (cell.py), the CD and scaled frame (chamfer.py).
Importing this package registers every schema, so any payload can be decoded."""
from sculptbot.runtime.schemas import *  # noqa: F401,F403
from sculptbot.interfaces.world import *  # noqa: F401,F403
from sculptbot.interfaces.model import *  # noqa: F401,F403
from sculptbot.interfaces.planner import *  # noqa: F401,F403
from sculptbot.interfaces.frames import *  # noqa: F401,F403
