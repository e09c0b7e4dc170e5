"""The vehicle stub: a MAVLink vehicle (sysid 1, compid 1) that is a thin runtime over the model's receiver
(:class:`gsrc_mav.model.receiver.Receiver`: the receiver queue, the kinematics, the failsafe, the fence), run on the
shared clock.

The MAVLink side is split by capability, as MAVSDK splits its plugins: :mod:`.telemetry` (heartbeat, status,
position, stream rates), :mod:`.action` (arm, modes, takeoff, message requests -> COMMAND_ACK), :mod:`.setpoints`
(velocity setpoints -> the receiver), :mod:`.params`, :mod:`.mission` (with :mod:`.auto`, which flies the mission in
AUTO). Each registers the messages it answers with the one dispatch table (:mod:`.dispatch`), which checks a frame's
addressing once. :mod:`.runtime` wires them to a UDP endpoint and a clock.
"""
