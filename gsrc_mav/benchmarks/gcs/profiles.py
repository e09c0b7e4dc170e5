"""Ground-station profiles: QGroundControl's and MAVSDK's timeouts and retries, each value cited to its source.

A :class:`Cite` names the constants a value comes from (file and name in the ground station's repository, at the
commit in ``COMMITS``) and the rule that turns them into the profile's unit (seconds; retries = sends after the
first), or says why there is no constant to cite. tests/test_bench_gcs.py checks every value against a record of
the cited source lines (tests/data/gcs_sources.json), so a value that drifts from its source fails there.
"""

from __future__ import annotations

from dataclasses import dataclass

MAVSDK_LIB = "mavsdk-lib"      # not a profile: MAVSDK itself, its own timeouts and retries (.mavsdk_peer)

QGC, MAVSDK = "mavlink/qgroundcontrol", "mavlink/MAVSDK"
# The versions read, per file (QGroundControl 4.x's layout, before its parameter loader became a state machine;
# MAVSDK's main as of August 2026, the v4 line the mavsdk Python package 4.1.0 bundles).
COMMITS = {
    (QGC, "src/FactSystem/ParameterManager.h"): "d6909fc615e352f5a6a50658d4daaeb0cd7400f9",
    (QGC, "src/FactSystem/ParameterManager.cc"): "e7680e08cb5469f5cd830623114d71770b540381",
    (QGC, "src/MissionManager/PlanManager.h"): "8a1deef6733b8eb039a21f61731cb90008a25090",
    (QGC, "src/Vehicle/Vehicle.h"): "49a0b1d371314844a58e013e09e7c73f76b64618",
    **{(MAVSDK, f"cpp/src/mavsdk/core/{f}"): "158e33932461464a9cad473a84349fa0c376d94d"
       for f in ("mavsdk_impl.hpp", "mavlink_parameter_client.hpp", "mavlink_parameter_client.cpp",
                 "mavlink_mission_transfer_client.hpp", "mavlink_command_sender.hpp")},
}


@dataclass(frozen=True)
class Profile:
    """A ground station's timeouts (seconds) and retry counts (sends after the first)."""

    name: str
    list_timeout: float          # PARAM_REQUEST_LIST unanswered: asked again
    list_retries: int
    stall_timeout: float         # no PARAM_VALUE for this long once values flow: the missing ones re-requested
    read_timeout: float          # a round of re-requests unanswered: the next round
    read_batch: int              # indices per re-request round
    read_retries: int | None     # re-requests of one index before giving up (None: no limit)
    mission_timeout: float       # a mission step waiting on the vehicle (its count, its next request, its ack)
    item_timeout: float          # a download's MISSION_REQUEST_INT unanswered
    mission_retries: int         # per step
    upload_waits: int            # timeouts in a row an upload waits for the vehicle's next request, sending nothing
    ignores_invalid_sequence: bool   # ArduPilot's MISSION_ACK INVALID_SEQUENCE (a duplicate request answered) ignored
    command_timeout: float
    command_retries: int
    upload_resends_item: bool = False  # a timeout once items flow resends the last item (neither GCS does; a test's)


@dataclass(frozen=True)
class Cite:
    """``refs``: (file, constant) pairs in ``repo``, read as a, b, ...; ``rule``: the value from them (a Python
    expression); ``why``: how the code uses them, or, without refs, why the value has no constant behind it."""

    repo: str
    refs: tuple[tuple[str, str], ...] = ()
    rule: str = "a"
    why: str = ""


PM_H, PM_CC = "src/FactSystem/ParameterManager.h", "src/FactSystem/ParameterManager.cc"
PLAN_H, VEH_H = "src/MissionManager/PlanManager.h", "src/Vehicle/Vehicle.h"
CORE = "cpp/src/mavsdk/core/"
TIMEOUT_S = (CORE + "mavsdk_impl.hpp", "DEFAULT_TIMEOUT_S")    # every MAVSDK timeout: SystemImpl::timeout_s()
PARAMS_H, PARAMS_CC = CORE + "mavlink_parameter_client.hpp", CORE + "mavlink_parameter_client.cpp"
MISSION_RETRIES = (CORE + "mavlink_mission_transfer_client.hpp", "retries")

PROFILES = {
    "qgc": Profile("qgc", list_timeout=5.0, list_retries=4, stall_timeout=3.0, read_timeout=3.0, read_batch=10,
                   read_retries=5, mission_timeout=1.5, item_timeout=0.25, mission_retries=6, upload_waits=1,
                   ignores_invalid_sequence=True, command_timeout=3.0, command_retries=2),
    "mavsdk": Profile("mavsdk", list_timeout=2.0, list_retries=5, stall_timeout=2.0, read_timeout=0.5,
                      read_batch=10, read_retries=None, mission_timeout=0.5, item_timeout=0.5, mission_retries=4,
                      upload_waits=5, ignores_invalid_sequence=False, command_timeout=0.5, command_retries=3),
}

CITES: dict[str, dict[str, Cite]] = {
    "qgc": {
        "list_timeout": Cite(QGC, ((PM_CC, "_initialRequestTimeoutTimer.setInterval"),), "a / 1000"),
        "list_retries": Cite(QGC, ((PM_H, "_maxInitialRequestListRetry"),),
                             why="_initialRequestTimeout asks again while ++count <= it"),
        "stall_timeout": Cite(QGC, ((PM_CC, "_waitingParamTimeoutTimer.setInterval"),), "a / 1000",
                              why="restarted on every PARAM_VALUE"),
        "read_timeout": Cite(QGC, ((PM_CC, "_waitingParamTimeoutTimer.setInterval"),), "a / 1000",
                             why="the same timer paces the re-request rounds (_waitingParamTimeout)"),
        "read_batch": Cite(QGC, ((PM_CC, "maxBatchSize"),),
                           why="_fillIndexBatchQueue, refilled as each re-requested value comes"),
        "read_retries": Cite(QGC, ((PM_H, "_maxInitialLoadRetrySingleParam"),),
                             why="_fillIndexBatchQueue gives an index up once its count passes it"),
        "mission_timeout": Cite(QGC, ((PLAN_H, "_ackTimeoutMilliseconds"),), "a / 1000"),
        "item_timeout": Cite(QGC, ((PLAN_H, "_retryTimeoutMilliseconds"),), "a / 1000",
                             why="_startAckTimeout(AckMissionItem)"),
        "mission_retries": Cite(QGC, ((PLAN_H, "_maxRetryCount"),), "a + 1",
                                why="_ackTimeout resends while _retryCount > _maxRetryCount is false, counting "
                                    "up first: six resends"),
        "upload_waits": Cite(QGC, why="no constant: _ackTimeout (AckMissionRequest) ends an upload whose items "
                                      "have begun at its first timeout ('Vehicle did not request all items')"),
        "ignores_invalid_sequence": Cite(QGC, why="no constant: _handleMissionAck drops ArduPilot's "
                                                  "MAV_MISSION_INVALID_SEQUENCE (PlanManager.cc)"),
        "command_timeout": Cite(QGC, ((VEH_H, "_mavCommandAckTimeoutMSecs"),), "a / 1000"),
        "command_retries": Cite(QGC, ((VEH_H, "_mavCommandMaxRetryCount"),), "a - 1",
                                why="MavCommandListEntry::maxTries: tries in all"),
    },
    "mavsdk": {
        "list_timeout": Cite(MAVSDK, (TIMEOUT_S, (PARAMS_H, "_get_all_timeout_factor")), "a * b"),
        "list_retries": Cite(MAVSDK, ((PARAMS_H, "retries_to_do"),),
                             why="receive_timeout sends the list again while count is 0 and retries_to_do > 0"),
        "stall_timeout": Cite(MAVSDK, (TIMEOUT_S, (PARAMS_H, "_get_all_timeout_factor")), "a * b",
                              why="the list's timeout, refreshed on every PARAM_VALUE"),
        "read_timeout": Cite(MAVSDK, (TIMEOUT_S,), why="receive_timeout, once re-requesting"),
        "read_batch": Cite(MAVSDK, ((PARAMS_CC, "chunk_size"),),
                           why="request_next_missing; the next chunk once the last of this one is answered"),
        "read_retries": Cite(MAVSDK, why="no limit: receive_timeout re-requests the missing chunk without counting "
                                         "(only --max-op-s ends it)"),
        "mission_timeout": Cite(MAVSDK, (TIMEOUT_S,)),
        "item_timeout": Cite(MAVSDK, (TIMEOUT_S,)),
        "mission_retries": Cite(MAVSDK, (MISSION_RETRIES,), "a - 1",
                                why="process_timeout gives up at _retries_done >= retries, each send counted: five "
                                    "sends a step"),
        "upload_waits": Cite(MAVSDK, (MISSION_RETRIES,),
                             why="UploadWorkItem::process_timeout in Step::SendItems counts a timeout and sends "
                                 "nothing; the item's send counted one, the fifth timeout ends it"),
        "ignores_invalid_sequence": Cite(MAVSDK, why="no constant: UploadWorkItem::process_mission_ack ends the "
                                                     "transfer on any error"),
        "command_timeout": Cite(MAVSDK, ((CORE + "mavlink_command_sender.hpp", "timeout_s"),),
                                why="set from SystemImpl::timeout_s(), DEFAULT_TIMEOUT_S"),
        "command_retries": Cite(MAVSDK, ((CORE + "mavlink_command_sender.hpp", "DEFAULT_RETRIES"),)),
    },
}
