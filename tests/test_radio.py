"""The radio model (gsrc_mav/model/radio/, docs/radio.md) against hand computations.

Times are emulated seconds of the radio's clock; the numbers come from SiK's formulas (tdm.c tdm_init) worked by
hand, from netem's Gilbert-Elliott reading, and from the byte arithmetic of a buffer and a packet.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.radio import RadioLink
from gsrc_mav.model.radio.air import AirQueue, Packetiser, RadioFrame, SerialLine, serial_time
from gsrc_mav.model.radio.loss import ByteLoss, GilbertElliott, Outages
from gsrc_mav.model.radio.stats import RadioStats, sik_rssi
from gsrc_mav.model.radio.timing import ideal_timing, sik_air_rate_kbps, sik_tdm
from gsrc_mav.model.scenario import ScenarioError, load_scenario
from gsrc_mav.scheduling import Scheduler

P0 = (80.0, 80.0, 20.0)
QUIET = ["radio.gcs.channel=false", "radio.vehicle.channel=false", "radio.serial_baud=0"]


def settled(a: dict) -> int:
    """Frames of one direction with an outcome: delivered, dropped at either buffer, or lost on the air."""
    return a["delivered"] + a["dropped_full"] + a["dropped_out"] + sum(a["lost"].values())


def make_link(preset="sik", extra=(), seed=0, where=None):
    sc = load_scenario("paper", [f"radio.preset={preset}", *extra])
    out = {"delivered": [], "lost": [], "status": []}
    link = RadioLink(sc.radio, A2GChannel(sc.channel),
                     (np.random.default_rng([seed, 0]), np.random.default_rng([seed, 1])),
                     where or (lambda t: (t, P0)),
                     lambda side, token, t: out["delivered"].append((side, token, t)),
                     lambda side, token, cause, t: out["lost"].append((side, token, cause, t)),
                     lambda side, fields, t: out["status"].append((side, fields, t)))
    return link, out


def run(link, until):
    sch = Scheduler([link])
    sch.run_until(until)
    return sch


# ---- air time, serial time -------------------------------------------------------------------------------

def test_sik_timing_at_64_kbps_from_tdm_init():
    tdm = sik_tdm(64000, 252, 0.131)
    # ticks per byte = (8 + 8e6 / 64000) // 16 + 1 = (8 + 125) // 16 + 1 = 9 ticks of 16 us = 144 us
    assert tdm.air.byte_time == pytest.approx(144e-6)
    # packet latency = (8 + 10 // 2) * 9 + 13 = 130 ticks = 2.08 ms
    assert tdm.air.overhead == pytest.approx(2.08e-3)
    # window = 3 * (130 + 250 * 9) = 7140 ticks = 114.24 ms (under MAX_WINDOW 131 * 62 = 8122 ticks)
    assert tdm.window == pytest.approx(0.11424)
    assert tdm.silence == pytest.approx(4.16e-3)            # 2 * 130 ticks
    assert tdm.round == pytest.approx(0.2368)               # 2 * (114.24 + 4.16) ms
    # 250 data bytes + the 2-byte trailer: 2.08 ms + 252 * 144 us = 38.368 ms
    assert tdm.air.airtime(250) == pytest.approx(0.038368)
    assert tdm.yield_time == pytest.approx(2.08e-3 + 2 * 144e-6)


def test_sik_uses_the_first_air_rate_at_or_above_the_one_asked():
    assert sik_air_rate_kbps(64000) == 64
    assert sik_air_rate_kbps(50000) == 64
    assert sik_air_rate_kbps(20000) == 24
    assert sik_air_rate_kbps(1e6) == 250
    # MAX_WINDOW caps the window: at 2 kbps 3 packets would take seconds; 131 ms * 62 ticks/ms = 8122 ticks
    assert sik_tdm(2000, 252, 0.131).window == pytest.approx(8122 * 16e-6)


def test_air_time_of_n_bytes_at_a_rate():
    assert ideal_timing(4000).airtime(100) == pytest.approx(0.2)     # 500 B/s: 100 B in 0.2 s
    assert ideal_timing(64000).airtime(1000) == pytest.approx(0.125)
    assert serial_time(100, 57600) == pytest.approx(1000 / 57600)    # 10 bits a byte: 17.36 ms
    line = SerialLine(57600)
    assert line.send(0.0, 100) == pytest.approx(1000 / 57600)
    assert line.send(0.0, 100) == pytest.approx(2000 / 57600)        # behind the first
    assert line.send(1.0, 50) == pytest.approx(1.0 + 500 / 57600)    # the line was free again
    assert SerialLine(0).send(3.0, 100) == 3.0                       # no serial limit


# ---- the buffer -----------------------------------------------------------------------------------------

def test_a_full_air_queue_drops_exactly_the_frames_that_do_not_fit():
    q = AirQueue(1850)
    frames = [RadioFrame(0, 100, 0.0, 0.0, token=j) for j in range(20)]
    taken = [q.offer(f) for f in frames]
    # 18 frames of 100 B fill 1800 of 1850 B; the 19th (1900 > 1850) and 20th are dropped
    assert taken == [True] * 18 + [False] * 2
    assert (q.used, q.dropped, q.dropped_bytes) == (1800, 2, 200)
    assert q.txbuf() == 50 * 100 // 1850 == 2                        # 50 B of 1850 free: 2 %
    assert q.offer(RadioFrame(0, 50, 0.0, 0.0))                        # exactly fills it
    assert q.txbuf() == 0 and not q.offer(RadioFrame(0, 1, 0.0, 0.0))


def test_the_radio_delivers_the_frames_its_buffer_took_and_counts_the_rest():
    link, out = make_link("sik", QUIET)
    for j in range(20):
        link.offer(0, 100, 0.0, token=j)
    run(link, 10.0)
    assert [tok for _, tok, _ in out["delivered"]] == list(range(18))
    a = link.accounts()["gcs"]
    assert (a["offered"], a["delivered"], a["dropped_full"], a["pending"]) == (20, 18, 2, 0)


def test_serial_out_backlog_and_a_full_serial_out_buffer():
    line = SerialLine(9600)                  # 960 B/s
    line.send(0.0, 100)                      # through at 104.17 ms
    assert (line.backlog(0.0), line.backlog(100 / 960 / 2), line.backlog(0.2)) == (100, 50, 0)
    # the far radio's serial-out buffer holds 50 B: a 100 B frame that got through the air is dropped there
    link, out = make_link("sik", [*QUIET, "radio.vehicle.serial_out_bytes=50"])
    link.offer(0, 100, 0.0, token="big")
    link.offer(0, 40, 0.0, token="small")
    run(link, 1.0)
    a = link.accounts()["gcs"]
    assert (a["delivered"], a["dropped_out"], a["pending"]) == (1, 1, 0)
    assert [tok for _, tok, _ in out["delivered"]] == ["small"]
    assert [(tok, cause) for _, tok, cause, _ in out["lost"]] == [("big", "dropped_out")]


# ---- packing ----------------------------------------------------------------------------------------------

def test_the_packetiser_packs_whole_frames_up_to_the_payload():
    q = AirQueue(10_000)
    for n in (100, 100, 60, 200, 40):
        q.offer(RadioFrame(0, n, 0.0, 0.0, token=n))
    pk = Packetiser(250)
    assert [f.n for f in pk.fill(q, 0.0, 250).frames] == [100, 100]          # + 60 would be 260 > 250
    assert [f.n for f in pk.fill(q, 0.0, 250).frames] == [60]                # + 200 would be 260
    assert [f.n for f in pk.fill(q, 0.0, 250).frames] == [200, 40]
    assert pk.fill(q, 0.0, 250) is None and q.used == 0


def test_a_frame_longer_than_a_packet_goes_in_pieces_and_is_lost_with_any_piece():
    q = AirQueue(10_000)
    q.offer(RadioFrame(0, 280, 0.0, 0.0))              # a signed MAVLink 2 frame at its longest
    pk = Packetiser(250)
    first, second = pk.fill(q, 0.0, 250), pk.fill(q, 0.0, 250)
    assert (first.n_bytes, second.n_bytes) == (250, 30) and not q.q
    # On the air (no serial limit), the 280 B frame and a 20 B frame behind it: packet 1 is the first piece,
    # 2.08 ms + 252 * 144 us = 38.368 ms; packet 2 the second, + 2.08 ms + 32 * 144 us = 45.056 ms; packet 3 the
    # 20 B frame, + 2.08 ms + 22 * 144 us = 50.304 ms. An outage at a packet's start loses that packet.
    for outage, lost_piece in [("[]", None), ("[[0.0, 0.010]]", 1), ("[[0.038, 0.005]]", 2)]:
        link, out = make_link("sik", [*QUIET, f"radio.gcs.outages={outage}"])
        link.offer(0, 280, 0.0, token="long")
        link.offer(0, 20, 0.0, token="short")
        run(link, 1.0)
        t = {tok: when for _, tok, when in out["delivered"]}
        assert t.pop("short") == pytest.approx(0.050304), lost_piece
        if lost_piece is None:
            assert t == {"long": pytest.approx(0.045056)} and not out["lost"]
        else:         # either piece lost: the frame is lost, when its last piece would have arrived
            assert t == {} and [(tok, cause) for _, tok, cause, _ in out["lost"]] == [("long", "outage")]
            assert out["lost"][0][3] == pytest.approx(0.045056)
        a = link.accounts()["gcs"]
        assert (a["packets"], a["packets_lost"], a["delivered_bytes"]) == (3, 0 if lost_piece is None else 1,
                                                                           300 if lost_piece is None else 20)


def test_one_lost_air_packet_loses_exactly_the_frames_in_it():
    # Six 100 B frames at t = 0 (no serial limit): packets (0, 1), (2, 3), (4, 5). Packet 1 starts at 0, packet 2
    # at 2.08 ms + 202 * 144 us = 31.168 ms, packet 3 at 62.336 ms. An outage over [30, 40) ms takes packet 2 alone.
    link, out = make_link("sik", [*QUIET, "radio.gcs.outages=[[0.030, 0.010]]"])
    for j in range(6):
        link.offer(0, 100, 0.0, token=j)
    run(link, 1.0)
    assert sorted(tok for _, tok, _ in out["delivered"]) == [0, 1, 4, 5]
    assert [(tok, cause) for _, tok, cause, _ in out["lost"]] == [(2, "outage"), (3, "outage")]
    t = {tok: when for _, tok, when in out["delivered"]}
    assert t[0] == t[1] == pytest.approx(0.031168)
    assert t[4] == t[5] == pytest.approx(3 * 0.031168)
    assert link.accounts()["gcs"]["packets"] == 3 and link.accounts()["gcs"]["packets_lost"] == 1


def test_at_2_kbps_a_frame_longer_than_a_window_goes_in_pieces():
    # 2 kbps: 251 ticks a byte (4.016 ms), latency 3276 ticks, window = MAX_WINDOW 8122 ticks, which carries
    # (8122 - 3276) // 251 - 2 = 17 bytes: a 20 B frame goes as 17 B (3276 + 19 * 251 = 8045 ticks), then, after
    # the window's end, a silence (6552), side 1's empty packet (3276 + 2 * 251 = 3778) and a silence, as 3 B
    # (3276 + 5 * 251 = 4531): delivered at 8122 + 6552 + 3778 + 6552 + 4531 = 29535 ticks = 472.56 ms.
    link, out = make_link("sik", [*QUIET, "radio.air_rate_bps=2000"])
    assert link.packetiser.whole == 17
    link.offer(0, 20, 0.0, token="g")
    run(link, 2.0)
    assert out["delivered"] == [(0, "g", pytest.approx(29535 * 16e-6))]
    assert link.accounts()["gcs"]["packets"] == 2


# ---- TDM --------------------------------------------------------------------------------------------------

def test_tdm_windows_when_both_sides_are_busy():
    # 50 B frames on both sides at t = 0. Side 0 holds the first window [0, 114.24 ms): packets of 5 frames
    # (250 B, 38.368 ms), twice, then what fits in the 37.504 ms left: (37.504 - 2.08) / 0.144 - 2 = 244 B, so
    # 4 frames (200 B, 31.168 ms), ending at 107.904 ms; the next frame does not fit in the 6.336 ms left, so side
    # 1 waits for the window's end and the silence: its first packet starts at 114.24 + 4.16 = 118.4 ms.
    link, out = make_link("sik", QUIET)
    for j in range(20):
        link.offer(0, 50, 0.0, token=("g", j))
        link.offer(1, 50, 0.0, token=("v", j))
    run(link, 0.4)
    when = {tok: t for _, tok, t in out["delivered"]}
    assert when[("g", 0)] == when[("g", 4)] == pytest.approx(0.038368)
    assert when[("g", 9)] == pytest.approx(2 * 0.038368)
    assert when[("g", 10)] == when[("g", 13)] == pytest.approx(2 * 0.038368 + 0.031168)
    assert when[("v", 0)] == pytest.approx(0.1184 + 0.038368)
    # side 0's next window: after side 1's window (118.4 + 114.24 ms) and a silence
    assert when[("g", 14)] == pytest.approx(0.1184 + 0.11424 + 0.00416 + 0.038368)


def test_an_idle_side_yields_its_window():
    # Side 1 offers one 50 B frame at t = 0 while side 0 holds the air with nothing to send: side 0 sends its empty
    # packet (2.08 ms + 2 * 144 us = 2.368 ms) and yields; after the silence (4.16 ms) side 1 starts at 6.528 ms
    # and its packet takes 2.08 ms + 52 * 144 us = 9.568 ms: delivered at 16.096 ms, not after a 114 ms window.
    link, out = make_link("sik", QUIET)
    link.offer(1, 50, 0.0, token="v")
    run(link, 1.0)
    assert out["delivered"] == [(1, "v", pytest.approx(0.016096))]


def test_idle_turns_are_caught_up_without_events():
    # Nothing to send for 10 s: no events. A frame from side 0 at t = 10 s meets the turns where the 13.056 ms
    # rhythm (2 x (2.368 + 4.16) ms) has them: the side-0 turn that began at k = floor(10 / 6.528 ms) = 1531 turns is
    # odd, so side 1 holds it and side 0's next window starts at 1532 * 6.528 ms.
    link, out = make_link("sik", QUIET)
    assert link.next_deadline() is None
    link.offer(0, 50, 10.0, token="g")
    sch = run(link, 12.0)
    assert sch.fired < 20
    start = 1532 * 0.006528
    assert out["delivered"] == [(0, "g", pytest.approx(start + 0.009568))]


def test_full_duplex_sides_transmit_on_their_own():
    # elrs: 500 B/s each way, no TDM, packets up to 280 B: two 100 B frames of side 0 share a 200 B packet (0.4 s),
    # side 1's one frame goes at the same time (0.2 s).
    link, out = make_link("elrs", ["radio.status_hz=0"])
    link.offer(0, 100, 0.0, token="g1")
    link.offer(0, 100, 0.0, token="g2")
    link.offer(1, 100, 0.0, token="v")
    run(link, 1.0)
    assert sorted(out["delivered"], key=lambda d: d[2]) == [
        (1, "v", pytest.approx(0.2)), (0, "g1", pytest.approx(0.4)), (0, "g2", pytest.approx(0.4))]


# ---- loss -------------------------------------------------------------------------------------------------

def ci_tolerance(m: float, n: int, rho: float = 0.0) -> float:
    """4 sigma of a binomial mean over n draws, widened by (1 + rho) / (1 - rho) for a Markov chain whose states
    are correlated with coefficient rho (the Gilbert-Elliott chain: rho = 1 - p - r)."""
    return 4.0 * math.sqrt(m * (1 - m) / n * (1 + rho) / (1 - rho))


def test_gilbert_elliott_mean_loss_matches_the_closed_form():
    p, r, loss_bad, loss_good = 0.05, 0.25, 0.8, 0.01
    mean = GilbertElliott.mean_loss(p, r, loss_bad, loss_good)
    assert mean == pytest.approx((0.05 * 0.8 + 0.25 * 0.01) / 0.3)     # 0.14167
    ge = GilbertElliott(p, r, loss_bad, loss_good, np.random.default_rng(3))
    n = 200_000
    lost = sum(ge.lost() for _ in range(n))
    assert abs(lost / n - mean) < ci_tolerance(mean, n, 1 - p - r)


def test_gilbert_elliott_mean_burst_is_one_over_r():
    p, r = 0.02, 0.25          # lost in bad only: a burst is a stay in bad, geometric with mean 1 / r = 4
    ge = GilbertElliott(p, r, 1.0, 0.0, np.random.default_rng(4))
    bursts, run_len = [], 0
    for _ in range(200_000):
        if ge.lost():
            run_len += 1
        elif run_len:
            bursts.append(run_len)
            run_len = 0
    mean, var = np.mean(bursts), (1 - r) / r**2          # geometric: variance (1 - r) / r^2
    assert abs(mean - 1 / r) < 4 * math.sqrt(var / len(bursts))


def test_gilbert_elliott_off_draws_nothing_and_loses_nothing():
    rng = np.random.default_rng(5)
    ge = GilbertElliott(0.0, 1.0, 0.0, 0.0, rng)
    assert not any(ge.lost() for _ in range(100))
    assert rng.random() == np.random.default_rng(5).random()


def test_outage_windows_are_half_open_on_scenario_time():
    o = Outages([(1.0, 2.0), (5.0, 0.5)])
    assert [o.active(t) for t in (0.999, 1.0, 2.999, 3.0, 5.25, 5.5)] == [False, True, True, False, True, False]
    assert not o.active(None)               # before t = 0 is known


def test_byte_loss_reads_like_sim_uart_loss():
    b = ByteLoss(5.0, np.random.default_rng(6))
    assert b.survives(20) == pytest.approx(0.95 ** 20)      # 0.3585: a 20 B frame is lost with 0.6415
    n = 20_000
    lost = sum(b.frame_lost(20) for _ in range(n)) / n
    assert abs(lost - (1 - 0.95 ** 20)) < ci_tolerance(1 - 0.95 ** 20, n)


def test_the_channel_decides_each_packet_at_the_uavs_position():
    # At p_0 one transmission fails with 0.1097 (docs/design.md §3); far away (5 km up) every packet is lost.
    link, out = make_link("sik", ["radio.serial_baud=0", "radio.gcs.channel=true"])
    for j in range(2000):
        link.offer(0, 200, j * 0.05, token=j)     # one packet each (200 + 200 > 250)
        run(link, j * 0.05)
    run(link, 200.0)
    a = link.accounts()["gcs"]
    assert a["packets"] == 2000
    assert abs(a["lost"]["channel"] / 2000 - 0.1097) < ci_tolerance(0.1097, 2000)
    far, out_far = make_link("sik", ["radio.serial_baud=0", "radio.gcs.channel=true"],
                             where=lambda t: (t, (0.0, 0.0, 5e5)))
    for j in range(8):
        far.offer(0, 200, 0.0, token=j)          # 1600 of 1850 B
    run(far, 10.0)
    assert far.accounts()["gcs"]["lost"]["channel"] == 8 and not out_far["delivered"]


# ---- accounting, determinism, RADIO_STATUS ----------------------------------------------------------------

def test_every_frame_offered_is_accounted_for():
    link, out = make_link("sik-lossy", ["radio.gcs.byte_loss_pct=0.5", "radio.vehicle.outages=[[2.0, 1.0]]",
                                        "radio.gcs.buffer_bytes=600"], seed=9)
    rng = np.random.default_rng(10)
    t = 0.0
    offered: list[list[int]] = [[], []]
    refused = [0, 0]                # offer() says False: the buffer was full (dropped_full), no callback

    def held_to_callbacks():
        """The radio's counters against what offer() and the callbacks said, token by token: each frame offered has
        at most one outcome, each side's delivered and lost counts are the callbacks', its dropped_full the refused
        offers, and the frames with no outcome yet are its pending."""
        outcomes = [(side, tok) for side, tok, _ in out["delivered"]] + [(side, tok) for side, tok, _, _ in out["lost"]]
        assert len(set(outcomes)) == len(outcomes)
        for side, name in enumerate(("gcs", "vehicle")):
            a = link.accounts()[name]
            causes = {}
            for s, _, cause, _ in out["lost"]:
                if s == side:
                    causes[cause] = causes.get(cause, 0) + 1
            counted = {"dropped_out": a["dropped_out"], **a["lost"]}
            assert {c: n for c, n in counted.items() if n} == causes
            assert a["delivered"] == sum(s == side for s, _, _ in out["delivered"])
            assert (a["offered"], a["dropped_full"]) == (len(offered[side]), refused[side])
            assert a["pending"] == len(offered[side]) - refused[side] - sum(s == side for s, _ in outcomes)

    for n in range(3000):
        t += rng.exponential(0.004)
        side = int(rng.integers(2))
        if not link.offer(side, int(rng.integers(12, 281)), t, heartbeat=bool(rng.random() < 0.01), token=n):
            refused[side] += 1
        offered[side].append(n)
        run(link, t)
        if n % 50 == 0:
            held_to_callbacks()
    run(link, t + 60.0)
    held_to_callbacks()
    acc = link.accounts()
    for a in acc.values():
        assert a["pending"] == 0
        assert a["offered"] == settled(a)
    assert acc["gcs"]["dropped_full"] > 0 and acc["gcs"]["lost"]["bytes"] > 0
    assert acc["vehicle"]["lost"]["outage"] > 0 and acc["gcs"]["lost"]["burst"] > 0


def test_the_same_seed_gives_the_same_outcomes():
    def outcome(seed):
        link, out = make_link("sik-lossy", seed=seed)
        for j in range(300):
            link.offer(j % 2, 60, j * 0.01, token=j)
        run(link, 30.0)
        return [tok for _, tok, _ in out["delivered"]], [tok for _, tok, _, _ in out["lost"]]
    assert outcome(1) == outcome(1)
    assert outcome(1) != outcome(2)


def test_sik_reports_radio_status_on_each_heartbeat_with_its_queue_room():
    link, out = make_link("sik", QUIET)
    for _ in range(9):
        link.offer(1, 100, 0.0)               # 900 of 1850 B queued on the vehicle's radio
    link.offer(1, 9, 0.0, heartbeat=True)     # the status is taken as the heartbeat enters, before it queues
    assert [(side, f.txbuf) for side, f, _ in out["status"]] == [(1, 950 * 100 // 1850)]    # 51 % free
    assert out["status"][0][1].rssi == 255    # nothing received yet: unknown


def test_elrs_reports_radio_status_at_100_hz_to_each_side():
    link, out = make_link("elrs")
    run(link, 1.0)                    # t = 0, 0.01, ..., 0.99 (run_until stops before 1.0)
    assert sum(1 for side, _, _ in out["status"] if side == 0) == 100
    assert sum(1 for side, _, _ in out["status"] if side == 1) == 100


def test_rssi_is_sik_scale_and_averaged_over_eight_packets():
    assert sik_rssi(33.0, -104.0) == 106                 # (33 - 104 + 127) * 1.9 = 106.4
    assert sik_rssi(None, -104.0) == 255
    s = RadioStats(-104.0)
    s.packet(33.0, False)                               # the first packet sets it
    s.packet(-27.0 + 104.0 - 127.0 + 0.0, False)        # rssi 0: (0 + 7 * 106) // 8 = 92
    assert s.rssi == 92 and s.rxerrors == 0
    s.packet(33.0, True)                                # (106 + 7 * 92) // 8 = 93; an error counted
    assert (s.rssi, s.rxerrors) == (93, 1)


# ---- configuration ----------------------------------------------------------------------------------------

def test_presets_fill_only_what_is_unset():
    r = load_scenario("paper", ["radio.preset=sik", "radio.vehicle.buffer_bytes=4096"]).radio
    assert (r.serial_baud, r.air_rate_bps, r.packet_bytes, r.tdm) == (57600, 64000.0, 252, True)
    assert (r.gcs.buffer_bytes, r.vehicle.buffer_bytes) == (1850, 4096)
    lossy = load_scenario("paper", ["radio.preset=sik-lossy"]).radio
    assert lossy.gcs.gemodel == (0.01, 0.25, 1.0, 0.0)
    elrs = load_scenario("paper", ["radio.preset=elrs"]).radio
    assert (elrs.air_rate_bps / 8, elrs.gcs.buffer_bytes, elrs.status_hz, elrs.tdm) == (500.0, 2048, 100.0, False)


def test_clean_is_no_radio_and_leaves_the_scenario_digest_alone():
    paper = load_scenario("paper")
    assert not paper.radio.enabled
    assert load_scenario("paper", ["radio.preset=sik"]).digest() == paper.digest()
    with pytest.raises(ScenarioError, match="radio.tdm"):
        load_scenario("paper", ["radio.tdm=false"])
    with pytest.raises(ScenarioError, match=r"radio.gcs.gemodel.1-h"):
        load_scenario("paper", ["radio.preset=sik", "radio.gcs.gemodel=[0.1, 0.2, 1.5, 0]"])
    with pytest.raises(ScenarioError, match=r"radio.vehicle.outages\[0\]"):
        load_scenario("paper", ["radio.preset=sik", "radio.vehicle.outages=[[1, 0]]"])
    with pytest.raises(ScenarioError, match="radio.preset"):
        load_scenario("paper", ["radio.preset=wifi"])


# ---- the vehicle's flow control on RADIO_STATUS (vehicle_sim/flow.py) ----------------------------------------

def test_stream_slowdown_follows_ardupilots_steps():
    from vehicle_sim.flow import StreamSlowdown

    f = StreamSlowdown()
    steps = [(10, 60), (10, 120), (30, 140), (60, 140), (92, 120), (99, 100), (99, 80), (99, 60)]
    for k, (txbuf, ms) in enumerate(steps):
        f.report(float(k), txbuf)
        assert round(f.slowdown * 1000) == ms, (k, txbuf)
    # > 95 takes 40 ms only above 200 ms; > 90 takes 20 ms down to 0
    for k in range(10):
        f.report(10.0 + k, 99)
    assert f.slowdown == 0.0
    for k in range(40):                      # txbuf < 20: +60 ms while under 2 s: 34 steps reach 2040 ms
        f.report(20.0 + k, 5)
    assert round(f.slowdown * 1000) == 2040
    assert f.at(59.0) == pytest.approx(2.04)
    assert f.at(59.0 + 5.0 + 1e-6) == 0.0    # the last report (t = 59) is older than 5 s


def test_the_vehicle_slows_its_streams_on_its_radios_status():
    from types import SimpleNamespace

    from vehicle_sim import flow
    from vehicle_sim.dispatch import Dispatch

    vehicle = SimpleNamespace(flow=flow.StreamSlowdown())
    d = Dispatch(1, 1)
    flow.register(d, vehicle)
    from emulator.frames import dialect

    mav = dialect.MAVLink(None, srcSystem=51, srcComponent=68)
    msg = mav.radio_status_encode(100, 100, 15, 44, 44, 0, 0)
    d(1.0, msg)
    assert vehicle.flow.at(1.0) == pytest.approx(0.06)


def test_after_a_stall_the_periodic_radio_status_is_sent_once_not_once_per_missed_period():
    # elrs reports every 10 ms. A runner that could not run the link for 0.5 s catches up: of the 50 periods due
    # by then one report goes (the latest, at 0.49 s), then the next at 0.50 s, as the clean path skips its own.
    link, out = make_link("elrs")
    run(link, 0.005)
    assert [t for side, _, t in out["status"] if side == 0] == [0.0]
    link.skip_missed_status(0.495)
    while (d := link.next_deadline()) is not None and d <= 0.5:
        link.fire(d)
    times = [t for side, _, t in out["status"] if side == 0]
    assert times == pytest.approx([0.0, 0.49, 0.5])


def test_the_next_delivery_is_the_far_serial_line_s_hand_over():
    # A 21 B frame offered to an idle full-duplex elrs radio (no serial line): on air at once for 21 * 8 / 4000 s,
    # then handed to the far device; next_delivery says when, and is part of next_deadline.
    link, out = make_link("elrs", ["radio.status_hz=0"])
    assert link.next_delivery() is None
    link.offer(0, 21, 0.0, "hb")
    while link.next_delivery() is None:
        link.fire(link.next_deadline())
    assert link.next_delivery() == pytest.approx(21 * 8 / 4000)
    link.fire(link.next_deadline())
    assert out["delivered"] == [(0, "hb", pytest.approx(21 * 8 / 4000))]


def test_what_a_radio_carries_each_way_and_the_time_scale_that_carries_a_run():
    from gsrc_mav.model.radio.timing import carried_bytes_per_s, carry_error

    sik = load_scenario("paper", ["radio.preset=sik"]).radio
    # 250 + 250 + 244 B a 114.24 ms window, a round 2 (114.24 + 4.16) ms: docs/radio.md's table
    assert carried_bytes_per_s(sik) == pytest.approx(744 / 0.2368)
    assert carried_bytes_per_s(load_scenario("paper", ["radio.preset=elrs"]).radio) == 500.0
    # The paper's 1 ms TTI at time_scale 100: 65 B every 10 ms of wall time and a 21 B HEARTBEAT a second against
    # 31.4 B/s; a full 1850 B queue holds a frame 1850 * 100 / 3142 = 58.9 s > 15 s. The queue's wait is 15 s at
    # time_scale 15 * 3142 / 1850 = 25.47.
    msg = carry_error(sik, 100.0, 1e-3, 65, 21, 15.0)
    assert msg.startswith("radio sik carries 31.4 B/s of wall time at time_scale 100") and " 671 B/s " in msg
    assert msg.endswith("use --scenario realistic, or --set emulation.time_scale=25.4 or less")
    assert carry_error(sik, 25.4, 1e-3, 65, 21, 15.0) is None
    assert carry_error(sik, 1.0, 0.1, 65, 21, 15.0) is None        # realistic: 671 B/s against 3142 B/s


def test_every_frame_through_the_channel_and_a_radio_together_is_refused():
    with pytest.raises(ScenarioError, match="emulation.frames.*radio carries every frame"):
        load_scenario("paper", ["radio.preset=sik", "emulation.frames=all"])
