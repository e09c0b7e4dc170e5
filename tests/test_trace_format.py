"""The proxy's trace lines as emulator/trace.py formats them are the reference text, ``dump_json(cmd.record(clock))``,
character for character and so field for field once read back; and a fixed-seed run through the proxy's per-frame
path gives the counts and the trace that the proxy gave before that path was trimmed (pinned from b547c12, the
version just before the trim): the counts exactly, the trace field for field with its floats to a stated tolerance
(docs/design.md §5: the last bits of numpy's exp/log differ between CPU paths)."""

from __future__ import annotations

import hashlib
import json
import lzma
import math
from pathlib import Path

import pytest

from emulator.forward import Side
from emulator.proxy import Proxy, ProxyConfig
from emulator.trace import TraceWriter, trace_line
from gsrc_mav.mavlink.endpoint import MemoryEndpoint
from gsrc_mav.mavlink.frames import cc_message, mavlink2
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.records import dump_json, read_jsonl

EPOCH = 1e9



def drive(overrides=(), n=600, rate=2000.0, every_other=3, seed=4, trace=None):
    """A proxy on a fake clock: ``n`` C&C frames at ``rate`` a wall second from the GCS, a COMMAND_LONG after every
    ``every_other``-th, and a frame of telemetry from the vehicle beside each; every deadline stepped to. Returns
    the proxy, every command in the order it became final; ``trace``: the proxy's trace file, left open."""
    sc = load_scenario("paper", ["channel.power_dbm=3", *overrides])     # some repetitions lost, most delivered
    wall = [EPOCH]
    p = Proxy(ProxyConfig(scenario=sc, scheme="gsrc", epoch=EPOCH, seed=seed, guard=0.0, radio_status_hz=0),
              clock_fn=lambda: wall[0])
    p.attach(Side("gcs", MemoryEndpoint(p.now)), [Side("vehicle", MemoryEndpoint(p.now))])
    if trace is not None:
        p.trace = TraceWriter(trace, p._trace_line, p.now)
    cmds = []
    p.link.cc.on_final = lambda cmd, f=p._on_final: (cmds.append(cmd), f(cmd))
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    veh = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)

    def pack(m, msg):
        data = bytes(msg.pack(m))
        m.seq = (m.seq + 1) % 256
        return data

    def until(t_end):
        last = None
        while (dl := p.next_wall()) is not None and dl <= t_end:
            # A radio's deadline, wall(t) on the float grid, may fall an ulp short of t: the next float is past it.
            wall[0] = max(wall[0], dl if dl != last else math.nextafter(dl, math.inf))
            last = dl
            p._release_due()
        wall[0] = max(wall[0], t_end)
        p._release_due()

    for k in range(n):
        t = EPOCH + k / rate
        until(t)
        clock = p.clock
        batch = [pack(mav, cc_message((3000.0, 2000.0, 0.0), clock.boot_ms(clock.emulated(t))))]
        if k % every_other == 0:
            batch.append(pack(mav, mavlink2.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)))
        p.side_gcs.ep.batch = batch
        p.ingress.forward(p.side_gcs)
        # The vehicle's telemetry; every fifth a position report, so the UAV moves under the draws.
        report = (mavlink2.MAVLink_local_position_ned_message(k, 0.37 * k, -0.11 * k, -20.0 - 0.01 * k, 1.5, 0.25, 0.0)
                  if k % 5 == 0 else mavlink2.MAVLink_attitude_message(k, 0, 0, 0, 0, 0, 0))
        p.side_vehicle.ep.batch = [pack(veh, report)]
        p.ingress.forward(p.side_vehicle)
    until(wall[0] + 1.0)
    return p, cmds


COUNTS = ("cc_received", "cc_delivered", "cc_lost", "cc_pending", "repetitions", "repetitions_beyond_first",
          "frames_gcs_to_vehicle", "frames_vehicle_to_gcs", "bytes_gcs_to_vehicle", "order_held",
          "frames_channel_lost", "duplicates_dropped")

# What b547c12's proxy gives for drive(overrides): its summary's COUNTS (a1d4aa5's too), and the reference trace text
# (every command's dump_json(cmd.record(clock)), in the order they became final) in tests/data, whose sha1 is the one
# pinned before: the text written on an AVX2 path; on AVX-512, numpy's exp/log may move a few snr_db and t_cc by ulps.
DATA = Path(__file__).parent / "data"
PINNED = {
    (): ({"cc_received": 600, "cc_delivered": 291, "cc_lost": 309, "cc_pending": 0, "repetitions": 1718,
          "repetitions_beyond_first": 1118, "frames_gcs_to_vehicle": 491, "frames_vehicle_to_gcs": 600,
          "bytes_gcs_to_vehicle": 27715, "order_held": {"gcs": 431, "vehicle": 0},
          "frames_channel_lost": {"gcs": 0, "vehicle": 0}, "duplicates_dropped": {"gcs": 0, "vehicle": 0}},
         ("trace_b547c12_paper.jsonl.xz", "968103497697664d2c4652b9149e19f1d954c255")),
    ("emulation.frames=all",): (
        {"cc_received": 600, "cc_delivered": 291, "cc_lost": 309, "cc_pending": 0, "repetitions": 1718,
         "repetitions_beyond_first": 1118, "frames_gcs_to_vehicle": 361, "frames_vehicle_to_gcs": 198,
         "bytes_gcs_to_vehicle": 21995, "order_held": {"gcs": 301, "vehicle": 100},
         "frames_channel_lost": {"gcs": 130, "vehicle": 402}, "duplicates_dropped": {"gcs": 0, "vehicle": 0}},
        ("trace_b547c12_paper.jsonl.xz", "968103497697664d2c4652b9149e19f1d954c255")),
    # On a real radio's time: at time_scale 100 no SiK air packet would go out within the run.
    ("radio.preset=sik", "emulation.time_scale=1"): (
        {"cc_received": 600, "cc_delivered": 23, "cc_lost": 295, "cc_pending": 5, "repetitions": 1719,
         "repetitions_beyond_first": 1119, "frames_gcs_to_vehicle": 31, "frames_vehicle_to_gcs": 140,
         "bytes_gcs_to_vehicle": 1847, "order_held": {"gcs": 180, "vehicle": 0},
         "frames_channel_lost": {"gcs": 0, "vehicle": 0}, "duplicates_dropped": {"gcs": 0, "vehicle": 0}},
        ("trace_b547c12_sik.jsonl.xz", "fed9777102351ecddad6e0dfa3c829d9da9bd312")),
}
# Floats agree to 1e-12 relative (AVX-512 against AVX2 moves them by < 1e-14) or 1e-12 absolute near zero (a dB of a
# ratio near 1); wall clock readings, ~1e9 s, to 1 µs (8 ulps there). Everything else (ints, flags, ids, null) exactly.
REL, ABS, WALL_ABS = 1e-12, 1e-12, 1e-6


def differences(got, want, path="") -> list[str]:
    """Where ``got`` and ``want`` (read-back records) differ beyond the tolerances above, as 'path: got != want'."""
    if isinstance(want, dict) and isinstance(got, dict) and got.keys() == want.keys():
        return [d for k in want for d in differences(got[k], want[k], f"{path}.{k}")]
    if isinstance(want, list) and isinstance(got, list) and len(got) == len(want):
        return [d for k, (g, w) in enumerate(zip(got, want)) for d in differences(g, w, f"{path}[{k}]")]
    if type(got) is float and type(want) is float:
        wall = path.rsplit(".", 1)[-1].startswith("wall")
        if math.isclose(got, want, rel_tol=0.0 if wall else REL, abs_tol=WALL_ABS if wall else ABS):
            return []
    elif type(got) is type(want) and got == want:
        return []
    return [f"{path}: {got!r} != {want!r}"]


def test_differences_tells_ulps_from_a_changed_value():
    a = {"wall_release": 1e9 + 0.0123718, "repetitions": [{"snr_db": 9.933581308490202, "k": 1}]}
    ulps = {"wall_release": math.nextafter(a["wall_release"], 2e9), "repetitions": [
        {"snr_db": math.nextafter(math.nextafter(9.933581308490202, 99), 99), "k": 1}]}
    assert differences(ulps, a) == []
    assert differences({**a, "wall_release": a["wall_release"] + 2e-6}, a) == [
        f".wall_release: {a['wall_release'] + 2e-6!r} != {a['wall_release']!r}"]
    assert differences({**a, "repetitions": [{"snr_db": 9.93358131, "k": 1}]}, a) == [
        ".repetitions[0].snr_db: 9.93358131 != 9.933581308490202"]
    assert differences({**a, "repetitions": [{"snr_db": 9.933581308490202, "k": 1.0}]}, a) != []   # an int stays one
    assert differences({**a, "repetitions": []}, a) != [] and differences({"wall_release": 1.0}, a) != []


@pytest.mark.parametrize("overrides", list(PINNED))
def test_a_fixed_seed_run_gives_the_counts_and_the_trace_it_gave_before(overrides):
    p, cmds = drive(overrides)
    s = p.summary()
    clock = p.clock
    ref = "".join(dump_json(c.record(clock)) + "\n" for c in cmds)
    counts, (name, sha1) = PINNED[overrides]
    assert {k: s[k] for k in COUNTS} == counts
    text = lzma.decompress((DATA / name).read_bytes()).decode()
    assert hashlib.sha1(text.encode()).hexdigest() == sha1            # the file is the text pinned from b547c12
    want = [json.loads(line) for line in text.splitlines()]
    got = [json.loads(line) for line in ref.splitlines()]
    assert len(got) == len(want)
    diffs = [f"command {n}{d}" for n, (g, w) in enumerate(zip(got, want)) for d in differences(g, w)]
    assert not diffs, f"{len(diffs)} fields differ: " + "; ".join(diffs[:5])


@pytest.mark.parametrize("overrides", list(PINNED))
def test_each_line_is_the_reference_text_and_reads_back_the_same(overrides, tmp_path):
    p, cmds = drive(overrides, trace=tmp_path / "trace.jsonl")
    clock = p.clock
    pending = p.link.cc.pending()
    p.trace.close(pending)
    # What the proxy's writer wrote: every final command's line, then those still in flight.
    assert read_jsonl(tmp_path / "trace.jsonl") == [c.record(clock) for c in cmds + pending]
    delivered = [c for c in cmds if c.delivered]
    assert delivered and len(delivered) < len(cmds)          # both kinds of line are compared
    if overrides:     # frames held behind a frame of their side, and (radio) commands the radio lost
        assert any(c.wall_due != c.wall_scheduled for c in delivered) or any(c.send_error for c in cmds)
    new = [trace_line(c, clock) for c in cmds]
    old = [dump_json(c.record(clock)) for c in cmds]
    assert new == old
    (tmp_path / "old.jsonl").write_text("".join(x + "\n" for x in old))
    (tmp_path / "new.jsonl").write_text("".join(x + "\n" for x in new))
    assert read_jsonl(tmp_path / "new.jsonl") == read_jsonl(tmp_path / "old.jsonl") == [c.record(clock) for c in cmds]


def test_what_the_fast_path_does_not_cover_takes_the_reference_path():
    p, cmds = drive(n=200)
    clock = p.clock
    delivered = next(c for c in cmds if c.delivered)
    lost = next(c for c in cmds if not c.delivered)
    delivered.wall_received = math.inf          # non-finite: JSON null
    lost.wall_received = 1_000_000_000          # an int (a test's clock): written as an int
    lost.send_error = 'refused: "port" \u00e9\n'   # escaped as the encoder escapes it
    for c in (delivered, lost):
        assert trace_line(c, clock) == dump_json(c.record(clock))
    assert '"wall_received": null' in trace_line(delivered, clock)
    assert '"wall_received": 1000000000,' in trace_line(lost, clock)
