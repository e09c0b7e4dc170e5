"""A telemetry radio between the GCS side and the vehicle side (docs/radio.md), as SiK's firmware is built: a few
small parts, each one job, composed under the one scheduling contract (docs/design.md §2).

- :mod:`.air` -- the serial line, the byte-limited air queue, the packetiser (whole MAVLink frames per packet);
- :mod:`.timing` -- air time, and SiK's TDM windows (``tdm.c: tdm_init``);
- :mod:`.medium` -- who transmits when: TDM (the sides take turns, an idle side yields) or full duplex;
- :mod:`.loss` -- why an air packet is lost: the A2G channel, Gilbert-Elliott bursts, outages, byte loss;
- :mod:`.stats` -- what RADIO_STATUS reports;
- :mod:`.link` -- :class:`RadioLink`, the two radios and the air, one process.

Pure model code: time comes in as an argument, randomness from the numpy Generators passed in, no sockets.
"""

from .link import SIDES, RadioLink, RadioStatusFields

__all__ = ["SIDES", "RadioLink", "RadioStatusFields"]
