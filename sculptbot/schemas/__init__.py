"""All message types. Importing this package registers every schema, so any payload can be decoded."""
from sculptbot.schemas.runtime import *  # noqa: F401,F403
from sculptbot.schemas.world import *  # noqa: F401,F403
from sculptbot.schemas.model import *  # noqa: F401,F403
from sculptbot.schemas.planner import *  # noqa: F401,F403
