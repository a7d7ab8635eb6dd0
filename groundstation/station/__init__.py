"""The ground station: the L1-KNODE-MPC loop at the acceleration level (paper Sec. IV-B).

Pure parts (no sockets, threads or files): :mod:`.mission` (the reference the vehicle flies:
take-off, settle, trajectory), :mod:`.estimation` (velocity from mocap and IMU),
:mod:`.watchdog` (mocap staleness), :mod:`.core` (one control step from a clock reading
and the inputs; its controller is the one loop of :mod:`groundstation.control.loop` at the
acceleration level, :class:`groundstation.control.levels.AccelLevel`). The loops that feed
the core from MAVLink and Zenoh, in realtime or lockstep, are in :mod:`.runner`.
"""
