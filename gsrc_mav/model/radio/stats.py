"""What a radio knows of its link, as SiK's RADIO_STATUS reports it (``Firmware/radio/mavlink.c``).

``rssi`` is the radio's received signal on SiK's scale (dBm ~ rssi / 1.9 - 127, ArduPilot wiki, SiK advanced
configuration), averaged over received packets as SiK does (avg = (last + 7 avg) / 8, integers); ``noise`` the
noise floor on the same scale (here the scenario's sigma^2: SiK's 4-tap average of a constant); ``rxerrors`` the
packets it received in error (lost on the air); ``fixed`` packets ECC corrected (ECC is off: 0). The remote values
are the other radio's, read directly (SiK carries them in statistics packets every 0.5 s; not modelled).
"""

from __future__ import annotations

import math

UNKNOWN = 255      # RADIO_STATUS: "255: invalid/unknown"


def sik_rssi(snr_db: float | None, noise_dbm: float) -> int:
    """rssi on the SiK scale, 0..254, from an SNR: received power = SNR + noise (dBm); 255 when unknown."""
    if snr_db is None or math.isnan(snr_db):
        return UNKNOWN
    if snr_db == math.inf:
        return 254
    if snr_db == -math.inf:
        return 0
    return int(min(254, max(0, round((snr_db + noise_dbm + 127.0) * 1.9))))


class RadioStats:
    __slots__ = ("noise_dbm", "rssi", "noise", "rxerrors", "fixed", "received")

    def __init__(self, noise_dbm: float):
        self.noise_dbm = noise_dbm
        self.rssi = UNKNOWN          # no packet received yet
        self.noise = sik_rssi(0.0, noise_dbm)
        self.rxerrors = 0
        self.fixed = 0
        self.received = 0

    def packet(self, snr_db: float, lost: bool) -> None:
        """A packet this radio received (or failed to): its signal enters the average."""
        last = sik_rssi(snr_db, self.noise_dbm)
        self.rssi = last if self.rssi == UNKNOWN else (last + 7 * self.rssi) // 8
        if lost:
            self.rxerrors += 1
        else:
            self.received += 1
