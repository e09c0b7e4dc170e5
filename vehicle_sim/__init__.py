"""The vehicle stub: a MAVLink vehicle (sysid 1, compid 1) that is a thin runtime over the model's receiver queue
(:mod:`gsrc_mav.model.queues`) and kinematics (:class:`gsrc_mav.model.kinematics.Uav`), run on the shared clock.

The MAVLink side is split by capability, as MAVSDK splits its plugins: :mod:`.telemetry` (heartbeat, status,
position), :mod:`.action` (arm, modes, takeoff, message requests -> COMMAND_ACK), :mod:`.offboard` (velocity
setpoints -> the receiver queue, the failsafe, the track). :mod:`.runtime` wires them to a UDP endpoint and a clock.
"""
