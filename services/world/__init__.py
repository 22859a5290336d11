"""World service pieces. The simulated clay: `ClaySim` (see clay.py for the API and geometry)."""
from services.world.clay import FIDELITIES, ClaySim, neck_extent, neck_width

__all__ = ["ClaySim", "FIDELITIES", "neck_extent", "neck_width"]
