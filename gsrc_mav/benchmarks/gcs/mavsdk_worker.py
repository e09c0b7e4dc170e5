"""MAVSDK itself as a ground station, one operation in a process of its own (MAVSDK's C++ threads stay out of the
bench's): ``python -m gsrc_mav.benchmarks.gcs.mavsdk_worker URL OP N_PARAMS ITEMS_JSON RESULT_PATH``.

OP is ``params`` (``Param.get_all_params``: done when N_PARAMS values came) or ``missionN`` (``MissionRaw``'s
upload of ITEMS_JSON, then its download, compared item by item), with MAVSDK's own timeouts and retries. The
outcome rows go to RESULT_PATH as JSON; stdout and stderr (MAVSDK's log) are the bench's log of this peer."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def _why(e: Exception) -> str:
    return f"{type(e).__name__}: {str(e).split(';')[0]}"


class Rows(list):
    def add(self, name: str, t0: float, ok: bool, why: str | None = None) -> None:
        self.append({"op": name, "outcome": "done" if ok else "gave_up", "seconds": time.monotonic() - t0,
                     "retries": None, **({"why": why} if why else {})})


def params(system, n: int, rows: Rows) -> None:
    from mavsdk.plugins.param import Param

    t0 = time.monotonic()
    try:
        p = Param(system).get_all_params()
    except Exception as e:
        rows.add("params", t0, False, _why(e))
        return
    got = len(p.int_params) + len(p.float_params) + len(p.custom_params)
    rows.add("params", t0, got >= n, None if got >= n else f"{got}/{n} values")


def mission(system, op: str, items: list, rows: Rows) -> None:
    """Upload ``items`` (MissionItem's fields in order), then download and compare (seq, frame, command, x, y)."""
    from mavsdk.plugins.mission_raw import MissionItem, MissionRaw

    plugin = MissionRaw(system)
    t0 = time.monotonic()
    try:
        plugin.upload_mission([MissionItem(*i) for i in items])
        rows.add(op + " up", t0, True)
    except Exception as e:
        rows.add(op + " up", t0, False, _why(e))
    t0 = time.monotonic()
    try:
        back = plugin.download_mission()
    except Exception as e:
        rows.add(op + " down", t0, False, _why(e))
        return
    same = [(b.seq, b.frame, b.command, b.x, b.y) for b in back] == [tuple(i[:3]) + tuple(i[9:11]) for i in items]
    rows.add(op + " down", t0, same, None if same else f"{len(back)} items, not those uploaded")


def main(argv: list[str]) -> int:
    from mavsdk import ComponentType, Configuration, Mavsdk

    url, op, n, items, result = argv[0], argv[1], int(argv[2]), json.loads(argv[3]), Path(argv[4])
    rows = Rows()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(url)
        system = sdk.first_autopilot(15.0)
        if system is None:
            raise RuntimeError("MAVSDK heard no autopilot in 15 s")
        if op == "params":
            params(system, n, rows)
        else:
            mission(system, op, items, rows)
    except Exception as e:
        rows.append({"op": op, "outcome": "gave_up", "seconds": 0.0, "retries": None, "why": _why(e)})
    finally:
        sdk.destroy()
    result.write_text(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
