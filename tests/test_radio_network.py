"""Several vehicles on one radio network (gsrc_mav/model/radio/network.py, docs/radio.md "A fleet on one radio
network"): SiK multipoint's slots against hand computations from its tdm_init, the shared GCS radio, and the
accounts per vehicle and in all. Times are emulated seconds of the radio's clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from emulator.airlink import AirLink, air_links
from emulator.forward import Side
from emulator.links import DOWN, UP
from emulator.proxy import ProxyConfig
from gsrc_mav.mavlink.clock import EpochLatch
from gsrc_mav.mavlink.endpoint import MemoryEndpoint
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.radio import RadioLink
from gsrc_mav.model.radio.network import RadioNetwork
from gsrc_mav.model.radio.timing import multipoint_tdm
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.scheduling import Scheduler
from tests.test_proxy_order import EPOCH
from tests.test_radio import P0, QUIET, make_link, settled

TICK = 16e-6
SLOT = 5114 * TICK           # 2 (248 * 9 + 130) + 260 + 130 ticks = 81.824 ms
SYNC = 1054 * TICK           # 4 (4 * 9 + 130) + 260 + 130 ticks = 16.864 ms
SILENCE = 260 * TICK         # 2 latencies = 4.16 ms


def airtime(n: int) -> float:
    """A multipoint packet of n data bytes: latency + (n + the 4-byte trailer) ticks per byte."""
    return (130 + (n + 4) * 9) * TICK


def make_network(n=3, preset="sik", extra=(), seed=0):
    sc = load_scenario("paper", [f"radio.preset={preset}", *extra])
    net = RadioNetwork(sc.radio, A2GChannel(sc.channel),
                       [(np.random.default_rng([seed, k, 0]), np.random.default_rng([seed, k, 1])) for k in range(n)])
    out = {"delivered": [], "lost": [], "status": []}
    for k in range(n):
        net.port(k, lambda t: (t, P0),
                 lambda side, token, t, k=k: out["delivered"].append((k, side, token, t)),
                 lambda side, token, cause, t, k=k: out["lost"].append((k, side, token, cause, t)),
                 lambda side, fields, t, k=k: out["status"].append((k, side, fields, t)))
    return net, out


# ---- the slots, from tdm_init --------------------------------------------------------------------------------

def test_multipoint_timing_at_64_kbps_from_tdm_init():
    tm = multipoint_tdm(64000, 252, 4)
    assert (tm.tpb, tm.latency, tm.payload) == (9, 130, 248)
    assert tm.window == pytest.approx(SLOT) and tm.sync == pytest.approx(SYNC)
    assert tm.silence == pytest.approx(SILENCE)
    assert tm.round == pytest.approx(4 * SLOT + SYNC)          # 344.16 ms: NODECOUNT slots and the sync slot
    # max_xmit = (left - 2 latencies) / 9 - (4 + 1): after the silence (4854 ticks left) 505, capped at 248; after
    # a 248 B packet (2398 ticks) 2456 left: 244 - 5 = 239; then 58 left: none
    assert tm.whole() == 248 and tm.window_bytes() == 248 + 239
    assert tm.n_max(2456 * TICK) == 239 and tm.n_max(58 * TICK) == 0
    # rounded up, not stock SiK's "+ 1": at 8 kbps (8 + 1000) / 16 = 63 exactly, where stock SiK uses 64
    assert multipoint_tdm(8000, 252, 2).tpb == 63
    with pytest.raises(ValueError, match="at least one node"):
        multipoint_tdm(64000, 252, 1)


def test_each_radio_sends_in_its_own_slot_in_node_order():
    # One 50 B frame from each vehicle and one from the GCS at t = 0: the GCS radio (node 0) sends at the end of
    # its slot's silence, vehicle k (node k + 1) at (k + 1) slots and a silence; nothing overlaps.
    net, out = make_network(3, extra=QUIET)
    net.offer(0, UP, 50, 0.0, token="g")
    for k in range(3):
        net.offer(k, DOWN, 50, 0.0, token=f"v{k}")
    Scheduler([net]).run_until(1.0)
    when = {tok: t for _, _, tok, t in out["delivered"]}
    assert when["g"] == pytest.approx(SILENCE + airtime(50))
    for k in range(3):
        assert when[f"v{k}"] == pytest.approx((k + 1) * SLOT + SILENCE + airtime(50))
    assert net.packets == [1, 1, 1, 1]


# ---- what the vehicles share ------------------------------------------------------------------------------------

def offers_in_time_order(offers, advance, until: float) -> None:
    """Each (t, offer) at its time, the radio run up to it first (as the proxy offers what arrives now)."""
    for t, offer in sorted(offers, key=lambda o: o[0]):
        advance(t)
        offer()
    advance(until)


def telemetry(offer, until: float) -> list:
    """A 100 B telemetry frame every 10 ms, far more than a slot carries: the radio always has one ready."""
    return [(j * 0.01, lambda j=j: offer(100, j * 0.01, ("tm", j))) for j in range(int(until / 0.01))]


def test_with_three_vehicles_streaming_a_command_waits_for_the_gcs_slot_after_theirs():
    # A 40 B command at t = 90 ms while every vehicle streams. One vehicle on a stock SiK pair: the vehicle's
    # window began at 6.528 ms (the idle GCS yielded: 2.368 + 4.16 ms) and holds to its end, 120.768 ms; after the
    # silence the GCS sends at 124.928 ms, 2.08 ms + 42 * 144 us = 8.128 ms: out at 133.056 ms, a 43.056 ms wait.
    link, pair = make_link("sik", QUIET)
    offers = telemetry(lambda n, t, tok: link.offer(1, n, t, tok), 0.5)
    offers.append((0.09, lambda: link.offer(0, 40, 0.09, token="cmd")))
    sch = Scheduler([link])
    offers_in_time_order(offers, sch.run_until, 1.0)
    t_pair = next(t for side, tok, t in pair["delivered"] if tok == "cmd")
    assert t_pair - 0.09 == pytest.approx(0.043056)
    # Three vehicles on a multipoint network: at 90 ms vehicle 0's slot runs (81.824 ms on), then vehicles 1 and
    # 2's, the sync slot, and the GCS's next slot at one round, 344.16 ms; after its silence the command goes,
    # 526 ticks (8.416 ms): out at 356.736 ms, a 266.736 ms wait.
    net, out = make_network(3, extra=QUIET)
    offers = [o for k in range(3) for o in telemetry(lambda n, t, tok, k=k: net.offer(k, DOWN, n, t, tok), 0.5)]
    offers.append((0.09, lambda: net.offer(0, UP, 40, 0.09, token="cmd")))
    sch = Scheduler([net])
    offers_in_time_order(offers, sch.run_until, 1.0)
    t_net = next(t for k, side, tok, t in out["delivered"] if tok == "cmd")
    assert t_net - 0.09 == pytest.approx(4 * SLOT + SYNC + SILENCE + airtime(40) - 0.09)
    assert t_net - 0.09 == pytest.approx(0.266736)
    # every vehicle's slot is full: 4 frames of 100 B a round each (two 200 B packets; a third 100 B frame fits
    # in neither 248 B nor the 68 B the third packet's room leaves)
    per_round = [sum(1 for k2, side, tok, t in out["delivered"] if k2 == k and side == DOWN and t < 4 * SLOT + SYNC)
                 for k in range(3)]
    assert per_round == [4, 4, 4]


def test_the_gcs_radio_s_buffer_holds_every_vehicle_s_frames_and_a_command_waits_behind_them():
    # The GCS writes 8 frames of 100 B for vehicle 1 and 8 for vehicle 2 (1600 B) at t = 0, then a 40 B command
    # for vehicle 0. Alone, the command would go at the GCS slot's silence: out at 4.16 + 8.416 ms. Behind the
    # others' frames, in the one queue: a GCS slot carries 4 of them (two 200 B packets of 1966 ticks; then 922
    # ticks left: 68 B), so rounds 0-2 carry 12, and round 3 the last 4, the command in the second packet with
    # two of them (240 B of 248, 130 + 244 * 9 = 2326 ticks): out at 3 rounds + silence + 1966 + 2326 ticks
    # = 1105.312 ms.
    alone, out_alone = make_network(3, extra=QUIET)
    alone.offer(0, UP, 40, 0.0, token="cmd")
    Scheduler([alone]).run_until(1.0)
    assert out_alone["delivered"] == [(0, UP, "cmd", pytest.approx(SILENCE + airtime(40)))]

    net, out = make_network(3, extra=QUIET)
    for j in range(8):
        assert net.offer(1, UP, 100, 0.0, token=("v1", j)) and net.offer(2, UP, 100, 0.0, token=("v2", j))
    assert net.offer(0, UP, 40, 0.0, token="cmd")
    # the buffer (1850 B) now holds 1640 B of three vehicles' frames: vehicle 0's next 250 B frame does not fit
    assert net.nodes[0].queue.used == 1640 and net.accounts()["gcs_queue_bytes"] == 1640
    assert not net.offer(0, UP, 250, 0.0, token="big")
    acc = net.accounts()
    assert acc["vehicles"][0]["gcs"]["dropped_full"] == 1 and acc["vehicles"][0]["gcs"]["txbuf"] == 11  # 210 B free
    Scheduler([net]).run_until(2.0)
    t_cmd = next(t for _, _, tok, t in out["delivered"] if tok == "cmd")
    assert t_cmd == pytest.approx(3 * (4 * SLOT + SYNC) + SILENCE + (1966 + 2326) * TICK)
    assert t_cmd == pytest.approx(1.105312)


# ---- the accounts -------------------------------------------------------------------------------------------

def test_every_frame_of_every_vehicle_is_accounted_for():
    net, out = make_network(3, "sik-lossy", ["radio.gcs.byte_loss_pct=0.5", "radio.vehicle.outages=[[2.0, 1.0]]",
                                             "radio.gcs.buffer_bytes=600", "radio.gcs.serial_out_bytes=300"], seed=9)
    sch = Scheduler([net])
    rng = np.random.default_rng(10)
    t = 0.0
    offered = {(k, side): 0 for k in range(3) for side in (UP, DOWN)}
    refused = dict.fromkeys(offered, 0)       # offer() said False: dropped_full, no callback

    def held_to_callbacks():
        """Per vehicle and direction: the counters against offer() and the callbacks, token by token (each frame
        at most one outcome); and the totals, the sums of the vehicles'."""
        outcomes = [(k, s, tok) for k, s, tok, _ in out["delivered"]] + [(k, s, tok) for k, s, tok, _, _ in out["lost"]]
        assert len(set(outcomes)) == len(outcomes)
        acc = net.accounts()
        for (k, side), n_offered in offered.items():
            a = acc["vehicles"][k][("gcs", "vehicle")[side]]
            causes = {}
            for k2, s, _, cause, _ in out["lost"]:
                if (k2, s) == (k, side):
                    causes[cause] = causes.get(cause, 0) + 1
            counted = {"dropped_out": a["dropped_out"], **a["lost"]}
            assert {c: n for c, n in counted.items() if n} == causes
            assert a["delivered"] == sum((k2, s) == (k, side) for k2, s, _, _ in out["delivered"])
            assert (a["offered"], a["dropped_full"]) == (n_offered, refused[(k, side)])
            n_out = sum((k2, s) == (k, side) for k2, s, _ in outcomes)
            assert a["pending"] == n_offered - refused[(k, side)] - n_out
            assert a["offered"] == settled(a) + a["pending"]
        for name in ("gcs", "vehicle"):
            tot = acc["total"][name]
            assert tot["offered"] == settled(tot) + tot["pending"]
            assert tot["offered"] == sum(v[name]["offered"] for v in acc["vehicles"])
        assert sum(tot["pending"] for tot in acc["total"].values()) == sum(
            sum(p) for p in net.pending) >= 0

    for n in range(4000):
        t += rng.exponential(0.003)
        k, side = int(rng.integers(3)), int(rng.integers(2))
        if not net.offer(k, side, int(rng.integers(12, 281)), t, token=n, heartbeat=bool(rng.random() < 0.01)):
            refused[(k, side)] += 1
        offered[(k, side)] += 1
        sch.run_until(t)
        if n % 50 == 0:
            held_to_callbacks()
    sch.run_until(t + 120.0)
    held_to_callbacks()
    acc = net.accounts()
    assert all(a["pending"] == 0 for v in acc["vehicles"] for a in v.values())
    tot = acc["total"]
    # every way out was taken: the shared GCS buffer overflowed, its shared serial-out too, bytes and bursts lost
    # uplink, the vehicles' outage downlink
    assert tot["gcs"]["dropped_full"] > 0 and tot["vehicle"]["dropped_out"] > 0
    assert tot["gcs"]["lost"]["bytes"] > 0 and tot["gcs"]["lost"]["burst"] > 0
    assert tot["vehicle"]["lost"]["outage"] > 0
    assert all(v["gcs"]["delivered"] > 0 and v["vehicle"]["delivered"] > 0 for v in acc["vehicles"])
    # RADIO_STATUS per HEARTBEAT: the GCS radio's once per GCS heartbeat (the first vehicle's copy), each vehicle
    # radio's to its own device
    status = [(k, side) for k, side, _, _ in out["status"]]
    assert {s for s in status if s[1] == UP} <= {(0, UP)}
    assert {k for k, side in status if side == DOWN} == {0, 1, 2}


def test_the_same_seed_gives_the_same_outcomes():
    def once():
        net, out = make_network(3, "sik-lossy", seed=4)
        rng = np.random.default_rng(1)
        sch = Scheduler([net])
        for n in range(2000):
            net.offer(int(rng.integers(3)), int(rng.integers(2)), int(rng.integers(12, 281)), n * 0.02, token=n)
            sch.run_until(n * 0.02)
        sch.run_until(100.0)
        return out["delivered"], out["lost"]

    a, b = once(), once()
    assert a == b and len(a[1]) > 0


def test_a_full_duplex_radio_is_one_pair_not_a_network():
    with pytest.raises(ValueError, match="need TDM"):
        make_network(2, "elrs")


# ---- the link kind the proxy builds -------------------------------------------------------------------------------

def fleet_links(n: int, preset="sik"):
    sc = load_scenario("paper", [f"radio.preset={preset}", *QUIET])
    cfg = ProxyConfig(scenario=sc, scheme="tucf", epoch=EPOCH, seed=3, vehicles=tuple(range(1, n + 1)))
    wall = [EPOCH]
    now = lambda: wall[0]     # noqa: E731
    links = air_links(cfg, A2GChannel(sc.channel), EpochLatch(sc.emulation.time_scale, EPOCH), now,
                      lambda link, cmd, due: None, lambda cmd: None)
    return links, wall, now


def test_one_vehicle_keeps_its_own_radio_pair():
    links, _, _ = fleet_links(1)
    assert len(links) == 1 and type(links[0]) is AirLink and type(links[0].air.link) is RadioLink
    assert links[0].air.summary()["network"] == "pair"


def test_the_proxy_s_links_share_one_network_and_each_vehicle_s_frames_come_out_of_its_own_side():
    links, wall, now = fleet_links(3)
    nets = {id(link.air.link.net) for link in links}
    assert len(nets) == 1 and [link.sysid for link in links] == [1, 2, 3]
    gcs = Side("gcs", MemoryEndpoint(now))
    vehicles = [Side(f"vehicle{k + 1}", MemoryEndpoint(now)) for k in range(3)]
    for link, side in zip(links, vehicles):
        link.attach(gcs, side)
    # each vehicle a 50 B frame down, the GCS one up to each; time_scale 100: the radio's seconds are 100 wall s
    # (MAVLink 1 headers of msgid 30, not HEARTBEATs, which would have the radios inject RADIO_STATUS)
    for k, link in enumerate(links):
        link.offer(DOWN, bytes([0xFE, 42, k, 0, 0, 30]) + bytes(44), None, wall[0])
        link.offer(UP, bytes([0xFE, 42, 10 + k, 0, 0, 30]) + bytes(44), None, wall[0])
    scale = links[0].cfg.scenario.emulation.time_scale
    for _ in range(1000):
        dl = min((d for d in (link.next_deadline() for link in links) if d is not None), default=None)
        if dl is None or dl > EPOCH + 2.0 * scale:
            break
        # a deadline wall(t), on the float grid, may fall an ulp short of t: then the next float
        wall[0] = dl if dl > wall[0] else math.nextafter(wall[0], math.inf)
        for link in links:
            link.fire(wall[0])
    # the GCS radio's one packet carries the three frames up (150 B): each out of its own vehicle's side
    for k, side in enumerate(vehicles):
        assert [d[2] for _, d in side.ep.sent] == [10 + k]
    assert links[0].air.link.net.packets == [1, 1, 1, 1]
    # the vehicles' frames come out of the one GCS side, in slot order
    assert [d[2] for _, d in gcs.ep.sent] == [0, 1, 2]
    t_gcs = [(w - EPOCH) / scale for w, _ in gcs.ep.sent]
    assert t_gcs == [pytest.approx((k + 1) * SLOT + SILENCE + airtime(50)) for k in range(3)]
    for link in links:
        radio = link.accounts()["radio"]
        assert radio["network"] == "multipoint"
        assert radio["gcs"]["delivered"] == radio["vehicle"]["delivered"] == 1
