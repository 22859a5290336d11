"""Apps: the command line, the bus client of a cell, the in-process cell, the episode loop, collection,
training, evaluation and experiments. The top layer: nothing imports it (DEVELOPERS.md "Layers")."""
import os

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # where launch/, reports/ are
