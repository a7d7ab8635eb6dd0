"""Reference trajectories and their full-state feed-forward (being split in two modules)."""

from groundstation.reference.trajectories import *  # noqa: F403
from groundstation.reference.trajectories import __all__  # noqa: F401
