"""RADIO_STATUS, the way a SiK radio reports its link: signal, queue room, errors and fixes.

Two sources, one encoding (system 51, component 68, SiK's own ids):

- without a radio (the ``clean`` preset), :class:`RadioStatus` towards the GCS, ``hz`` times a wall second; it
  waits while a release is near, but at most ``RADIO_DEFER_S`` (a busy link). rssi and noise are on the SiK scale
  from the channel's recent SNRs; ``rxerrors`` counts lost C&C frames and ``fixed`` the repetitions beyond the
  first (Alg. 3's proactive copies);
- with a radio (docs/radio.md), :class:`SideStatus`: each radio's own report to its own device, when the radio model
  asks (SiK: as that device's HEARTBEAT enters it; elrs: at a fixed rate), from
  :class:`~gsrc_mav.model.radio.RadioStatusFields` (``txbuf``: percent free of that side's air queue).
"""

from __future__ import annotations

import math

from gsrc_mav.model.radio.stats import sik_rssi

from . import frames as fr

RADIO_SYSID = 51       # SiK radios report RADIO_STATUS as system '3' (51), component 'D' (68)
RADIO_COMPID = 68      # MAV_COMP_ID_TELEMETRY_RADIO
RADIO_DEFER_S = 0.1    # how long RADIO_STATUS may wait for a moment clear of releases
UINT8_MAX = 255
UINT16_MAX = 65535


def rssi_from_snr_db(snr_db: float | None, noise_dbm: float) -> int:
    """RADIO_STATUS rssi on the SiK scale (dBm ~ rssi / 1.9 - 127) from an SNR: received power = SNR + noise.

    0..254; 255 (UINT8_MAX) means unknown, as the message definition says.
    """
    if snr_db is None or not math.isfinite(snr_db):
        return UINT8_MAX
    return sik_rssi(snr_db, noise_dbm)


class RadioStatus:
    def __init__(self, hz: float, noise_dbm: float):
        self.period = 1.0 / hz if hz > 0 else math.inf
        self.noise_dbm = noise_dbm
        self.next = math.inf
        self.sent = 0
        self._mav = fr.dialect.MAVLink(None, srcSystem=RADIO_SYSID, srcComponent=RADIO_COMPID)

    def start(self, wall: float) -> None:
        self.next = wall + self.period

    def due(self, t: float, next_release: float | None, spin: float) -> bool:
        """Time to send: the period is up, and no release is within ``spin`` (or it waited RADIO_DEFER_S)."""
        if t < self.next:
            return False
        return next_release is None or next_release - t >= spin or t - self.next >= RADIO_DEFER_S

    def frame(self, t: float, link) -> bytes:
        """The next RADIO_STATUS frame, from the link's state at wall time ``t``; the period moves on."""
        rssi = rssi_from_snr_db(link.mean_recent_snr_db(t), self.noise_dbm)
        noise = rssi_from_snr_db(0.0, self.noise_dbm)
        txbuf = int(round(100 * (1 - len(link.inflight) / link.max_inflight)))
        # The A2G channel is taken as reciprocal, so the local and remote radio see the same signal.
        msg = self._mav.radio_status_encode(rssi, rssi, txbuf, noise, noise, min(link.lost, UINT16_MAX),
                                            min(link.repetitions_beyond_first, UINT16_MAX))
        data = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.next += self.period * max(1, math.floor((t - self.next) / self.period) + 1)
        return data


class SideStatus:
    """One radio's RADIO_STATUS frames to its own device (its own sequence numbers), from the radio model's fields."""

    def __init__(self):
        self.sent = 0
        self._mav = fr.dialect.MAVLink(None, srcSystem=RADIO_SYSID, srcComponent=RADIO_COMPID)

    def frame(self, f) -> bytes:
        msg = self._mav.radio_status_encode(f.rssi, f.remrssi, f.txbuf, f.noise, f.remnoise,
                                            min(f.rxerrors, UINT16_MAX), min(f.fixed, UINT16_MAX))
        data = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return data
