"""Reference trajectories (:mod:`.trajectories`) and their full-state feed-forward by
differential flatness (:mod:`.flatness`)."""

from groundstation.reference.flatness import (
    YAW_CONVENTIONS,
    YawConvention,
    flat_to_state,
    flat_to_state_batch,
    reference_horizon,
    rotmat_to_quat_batch,
)
from groundstation.reference.trajectories import (
    DEFAULT_DURATION_S,
    DEFAULT_RAMP_S,
    GERONO_UNIT_PERIMETER,
    TRAJECTORIES,
    Circle,
    FlatOutput,
    FlatSamples,
    Hover,
    Lemniscate,
    Trajectory,
    TrajectoryConfig,
    load_trajectory,
    load_trajectory_config,
    make_trajectory,
    sample_flat,
    smootherstep7,
)

__all__ = [
    "DEFAULT_DURATION_S",
    "DEFAULT_RAMP_S",
    "GERONO_UNIT_PERIMETER",
    "TRAJECTORIES",
    "YAW_CONVENTIONS",
    "Circle",
    "FlatOutput",
    "FlatSamples",
    "Hover",
    "Lemniscate",
    "Trajectory",
    "TrajectoryConfig",
    "YawConvention",
    "flat_to_state",
    "flat_to_state_batch",
    "load_trajectory",
    "load_trajectory_config",
    "make_trajectory",
    "reference_horizon",
    "rotmat_to_quat_batch",
    "sample_flat",
    "smootherstep7",
]
