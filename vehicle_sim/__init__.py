"""The vehicle stub: a MAVLink vehicle (sysid 1, compid 1) that is a thin runtime over the model's receiver
(:class:`gsrc_mav.model.receiver.Receiver`: the receiver queue, the kinematics, the failsafe, the fence), run on the
shared clock.

The MAVLink side is split by capability, as MAVSDK splits its plugins: :mod:`.telemetry` (heartbeat, status,
position, stream rates), :mod:`.action` (arm, modes, takeoff, message requests -> COMMAND_ACK), :mod:`.setpoints`
(velocity setpoints -> the receiver), :mod:`.params`, :mod:`.mission` (the mission protocol) and :mod:`.auto`
(which flies the mission in AUTO, told of its changes as a listener). Each registers the messages it answers with
the one dispatch table (:mod:`.dispatch`, which checks a frame's addressing once and holds the wiring between
capabilities: timers and listener lists). :mod:`.runtime` composes them, as MAVSDK's core its plugins: it
registers each, keeps what each returns as a declared attribute of the vehicle, and wires them to a UDP endpoint
and a clock. No module imports one that imports it back (tests/test_vehicle_layout.py).
"""
