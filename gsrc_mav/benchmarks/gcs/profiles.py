"""Ground-station profiles: a real one's timeouts and retries."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Profile:
    """A ground station's timeouts (seconds) and retry counts (sends after the first)."""

    name: str
    list_timeout: float          # PARAM_REQUEST_LIST unanswered: asked again
    list_retries: int
    read_timeout: float          # no PARAM_VALUE for this long once values flow: the missing ones re-requested
    read_batch: int              # indices per re-request round
    read_retries: int            # re-requests of one index before giving up
    mission_timeout: float       # one step of a mission transfer
    mission_retries: int
    upload_resends_item: bool    # an upload's timeout resends the last item (MAVSDK) or gives up (QGC)
    command_timeout: float
    command_retries: int


PROFILES = {
    "qgc": Profile("qgc", 5.0, 4, 3.0, 10, 5, 1.5, 5, False, 3.0, 2),
    "mavsdk": Profile("mavsdk", 0.5, 3, 0.5, 1, 3, 0.5, 5, True, 0.5, 3),
}
MAVSDK_LIB = "mavsdk-lib"      # not a profile: MAVSDK itself, its own timeouts and retries (.mavsdk_peer)
