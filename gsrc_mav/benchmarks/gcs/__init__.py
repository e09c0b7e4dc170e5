"""GCS operations through the radio: parameter download, mission upload/download, command round trips, per link.

Each link (a radio preset, or SiK with the A2G channel on its air packets at p_0 and near the disk's edge) gets a
fresh ``gsrc-mav vehicle`` (posing as ArduPilot, its full parameter list streamed at 200/s) and a
``gsrc-mav proxy`` with that radio in front of it, the ``realistic`` scenario at time_scale 1: a GCS scenario, not
the paper's C&C (no setpoint is sent, so Alg. 3 carries nothing and the proxy only forwards, every frame through
the radio). A ground station in this process runs each operation with the timeouts and retries of a real one, a
*profile*; with ``--peers pymavlink,mavsdk``, MAVSDK itself too. docs/radio.md describes the bench and its numbers.

The parts, one job each:

- :mod:`.profiles` -- QGroundControl's and MAVSDK's timeouts and retries, each cited to its source;
- :mod:`.transfers` -- the operations as state machines on an injected clock (their give-up logic);
- :mod:`.bound` -- the lower bound from bytes and the radio model's one-way rate;
- :mod:`.socket_gcs` -- the ground station on a UDP socket that drives a transfer;
- :mod:`.mavsdk_worker` (run with ``-m``) and :mod:`.mavsdk_peer` -- MAVSDK itself, in a process of its own;
- :mod:`.vehicle` -- what the bench knows of the stub, imported from ``vehicle_sim``;
- :mod:`.measure` -- one link: its processes, the operations, the radio's accounts;
- :mod:`.cli` and :mod:`.table` -- the command's flags, its links in threads, its output.
"""

from .cli import add_args, run

__all__ = ["add_args", "run"]
