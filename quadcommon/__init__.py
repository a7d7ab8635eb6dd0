"""The foundations both programs stand on: the ground station (``groundstation``) and the
vehicle emulator (``firmware_sim``) import these, and these import neither.

State layout and units (:mod:`.state`), rotations (:mod:`.rotation`), the ENU/NED edge
(:mod:`.frames`), integrators (:mod:`.integrators`), the TOML config loader
(:mod:`.config`), the wire: MAVLink dialect helpers (:mod:`.mavlink_wire`), signing
(:mod:`.signing`), the mocap pose codec (:mod:`.pose_cdr`) and its Zenoh session
(:mod:`.zenoh_wire`); the log formats (:mod:`.logbook`); the realtime loops' garbage
collection (:mod:`.idle_gc`). See ``docs/architecture.md``.
"""
