"""The live dashboard of ``gsrc-mav up`` fits the console it is drawn on: at 80 x 24 nothing is cut mid-table."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import pytest
from rich.console import Console

from gsrc_mav.cli.dashboard import COMMAND_COLUMNS, RECENT, Dashboard, RunFeed, child_status
from gsrc_mav.cli.launcher import Child, RunState
from gsrc_mav.model.scenario import load_scenario

K_MAX = 5
Q_MAX = 10


def write_run(d: Path, n: int = 99) -> None:
    """A finished run's trace and track at their widest: K_MAX repetitions with three-digit SNRs, every tenth
    command lost, a full VA-QOM queue of Q_MAX commands at every breakpoint."""
    with open(d / "trace.jsonl", "w") as f:
        for i in range(1, n + 1):
            lost = i % 10 == 0
            reps = [{"k": k, "los": k % 2 == 0, "snr_db": -12.345 + 0.5 * k, "decoded": not lost and k == K_MAX}
                    for k in range(1, K_MAX + 1)]
            f.write(json.dumps({"n": i - 1, "i": i, "t_gen": (i - 1) * 1e-3, "transmissions": K_MAX,
                                "repetitions": reps, "t_arrival": None if lost else (i - 1) * 1e-3 + 123.4e-6,
                                "delivered": not lost, "final": True,
                                "release_error_us": None if lost else 1234.56}) + "\n")
    with open(d / "track.jsonl", "w") as f:
        for i in range(n + 1):
            queue = [[i - q, 123.4e-6 * q, 12.34 * q, 1.234e-3 * q, 456.7e-6] for q in range(Q_MAX)]
            f.write(json.dumps({"t": i * 1e-3, "event": "tti_end", "p": [80.0 + 3 * i, 80.0 + 2 * i, 20.0],
                                "v": [3000.0, 2000.0, 0.0], "cmd": i, "queue": queue, "tti": i}) + "\n")


def finished_feed(tmp_path: Path) -> RunFeed:
    write_run(tmp_path)
    sc = load_scenario("paper", [f"link.k_max={K_MAX}", "link.t_rep=1e-5"])
    state = RunState(tmp_path, sc, "gsrc", 0, time.time() - 20.0)
    for name, code, stopped in (("vehicle", 143, True), ("proxy", 0, False), ("bs", 0, False)):
        state.children[name] = Child(name, [], tmp_path / f"{name}.log", returncode=code, stopped=stopped)
    feed = RunFeed(state)
    feed.update()
    return feed


def render(feed: RunFeed, width: int, height: int) -> list[str]:
    console = Console(record=True, width=width, height=height, file=io.StringIO(), color_system=None)
    console.print(Dashboard(feed))
    return console.export_text().rstrip("\n").split("\n")


def render_run(run_dir: Path, sc) -> list[str]:
    """The dashboard of the run in ``run_dir`` at 80 x 24, checked to fit."""
    feed = RunFeed(RunState(run_dir, sc, "tucf", 0, time.time() - 20.0))
    feed.update()
    try:
        lines = render(feed, 80, 24)
    finally:
        feed.close()
    assert len(lines) <= 24 and all(len(line) <= 80 for line in lines)
    return lines


def header(lines: list[str], title: str) -> list[str]:
    """The column titles of the table whose title line starts with ``title``."""
    k = next(n for n, line in enumerate(lines) if line.strip("│ ").startswith(title))
    return lines[k + 1].strip("│ ").split()


@pytest.mark.parametrize("width,height", [(80, 24), (100, 30), (120, 40), (60, 16)])
def test_dashboard_fits_the_console_and_cuts_nothing(tmp_path, width, height):
    feed = finished_feed(tmp_path)
    try:
        lines = render(feed, width, height)
    finally:
        feed.close()
    assert len(lines) <= height
    assert all(len(line) <= width for line in lines)
    text = "\n".join(lines)
    assert "…" not in text and "..." not in text
    assert lines[0].startswith("╭") and lines[-1].startswith("╰")     # the panel closes: nothing below was cut
    cmd_header = header(lines, "link outcome per command")
    assert cmd_header[:2] == ["i", "tx"] and "delay" in cmd_header
    assert header(lines, "receiver queue")[:2] == ["cmd", "AoI"]
    # Every row of a table is one line: count them between the header's rule and the next table's title.
    k = next(n for n, line in enumerate(lines) if "link outcome per command" in line)
    q = next(n for n, line in enumerate(lines) if "receiver queue" in line)
    cmd_rows = lines[k + 3:q]
    assert 1 <= len(cmd_rows) <= RECENT
    assert [row.strip("│ ").split()[0] for row in cmd_rows] == [str(i) for i in range(100 - len(cmd_rows), 100)]
    queue_rows = lines[q + 3:-1]
    assert 1 <= len(queue_rows) <= Q_MAX
    if len(queue_rows) < Q_MAX:                                       # the rest counted, not cut
        assert queue_rows[-1].strip("│ ").split()[:2] == [f"+{Q_MAX - len(queue_rows) + 1}", "more"]


def test_at_80_columns_the_widest_columns_drop_and_at_120_all_show(tmp_path):
    feed = finished_feed(tmp_path)
    try:
        narrow = header(render(feed, 80, 24), "link outcome per command")
        wide = header(render(feed, 120, 40), "link outcome per command")
    finally:
        feed.close()
    assert " ".join(wide) == " ".join(COMMAND_COLUMNS)                # "delay µs" is two words either way
    assert len(narrow) < len(wide) and "LoS" not in narrow


def test_a_child_the_launcher_stopped_shows_as_stopped_not_as_its_exit_code(tmp_path):
    feed = finished_feed(tmp_path)
    try:
        text = "\n".join(render(feed, 80, 24))
    finally:
        feed.close()
    assert "vehicle stopped" in text and "proxy done" in text and "143" not in text
    assert child_status(Child("bs", [], tmp_path / "bs.log", returncode=1)) == "exit 1"
    assert child_status(Child("bs", [], tmp_path / "bs.log")) == "up"


def test_with_a_radio_its_state_shows_on_one_line_and_still_fits_80_by_24(tmp_path):
    from emulator import frames as fr

    write_run(tmp_path)
    mav = fr.dialect.MAVLink(None, srcSystem=51, srcComponent=68)
    for side, (rssi, remrssi, txbuf, rxerrors) in (("gcs", (67, 66, 98, 21)), ("vehicle", (66, 67, 40, 2))):
        with open(tmp_path / f"proxy-{side}.tlog", "wb") as f:
            for k in range(3):        # the latest report is the one shown
                frame = mav.radio_status_encode(rssi, remrssi, txbuf - 2 + k, 44, 44, rxerrors, 0).pack(mav)
                f.write((1_000_000 * k).to_bytes(8, "big") + frame)
            f.write(b"\x00" * 8 + frame[:5])      # a record still being written
    sc = load_scenario("paper", [f"link.k_max={K_MAX}", "link.t_rep=1e-5", "radio.preset=sik-lossy"])
    lines = render_run(tmp_path, sc)
    assert lines[-1].startswith("╰")
    radio = next(line for line in lines if "radio sik-lossy" in line)
    # air queue fill = 100 - txbuf of each radio's latest RADIO_STATUS
    assert "GCS buf 2% rssi 67/66 err 21" in radio and "UAV buf 60% rssi 66/67 err 2" in radio


def test_a_fleet_of_16_shows_the_worst_rows_that_fit_at_80_by_24_and_the_totals(tmp_path):
    n, n_tti = 16, 20
    sc = load_scenario("paper", [f"fleet.vehicles={n}"])
    with open(tmp_path / "trace.jsonl", "w") as f:
        for sysid in range(1, n + 1):            # vehicle s loses its first s - 1 commands of 20
            for i in range(1, n_tti + 1):
                lost = i < sysid
                f.write(json.dumps({"n": i - 1, "i": i, "t_gen": (i - 1) * 1e-3, "transmissions": 2,
                                    "repetitions": [], "delivered": not lost, "final": True, "sysid": sysid}) + "\n")
    from gsrc_mav.model.fleet import offsets

    for sysid in range(1, n + 1):               # vehicle s flies its trajectory s metres off in x, every TTI end
        off = offsets(sc)[sysid - 1]
        with open(tmp_path / f"track-{sysid}.jsonl", "w") as f:
            for i in range(n_tti + 1):
                p = [80.0 + 3000.0 * i * 1e-3 + sysid + off[0], 80.0 + 2000.0 * i * 1e-3 + off[1], 20.0 + off[2]]
                f.write(json.dumps({"t": i * 1e-3, "event": "tti_end", "p": p, "tti": i}) + "\n")
    lines = render_run(tmp_path, sc)
    assert lines[0].startswith("╭") and lines[-1].startswith("╰")
    k = next(j for j, line in enumerate(lines) if "fleet: 16 vehicles" in line)
    rows = [line.strip("│ ").split() for line in lines[k + 3:-1]]
    # 24 lines: the panel 2, progress 2, counters 2, the table's title, header and rule 3: 15 rows, so the worst 13
    # by MSE (an offset of s metres: MSE s^2, vehicles 4..16), a line for the 3 others, and the totals.
    assert len(rows) == 15
    assert [r[0] for r in rows[:13]] == [str(s) for s in range(4, 17)]
    assert rows[13][:2] == ["+3", "more"]
    # By hand: vehicle s delivered 21 - s of 20; all: 20 * 16 - (0 + 1 + ... + 15) = 200 delivered, 120 lost.
    assert rows[0][:3] == ["4", "17", "3"] and rows[12][:3] == ["16", "5", "15"]
    assert rows[14][:4] == ["all", "200", "120", f"{120 / 320:.3f}"]
    assert float(rows[12][5]) == pytest.approx(16.0 ** 2, abs=0.05)
    mean = sum(s * s for s in range(1, n + 1)) / n
    assert float(rows[14][5]) == pytest.approx(mean, abs=0.05)
