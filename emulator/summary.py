"""The proxy's summary (``proxy.json``, :class:`gsrc_mav.records.ProxySummary`): its sides' tallies, its links'
accounts added over the vehicles (with one vehicle, that vehicle's) and each vehicle's own (``vehicles``), the
router's counts, and what ran (``link``: the links' kind; ``frames``: which frames crossed the link's channel besides
the C&C)."""

from __future__ import annotations

import resource
import time

import numpy as np

from gsrc_mav.records import ProxySummary, percentiles

from . import frames as fr
from .links import DIRECTIONS


def _added(dicts) -> dict:
    """Per-direction counts added over the links."""
    out = {n: 0 for n in DIRECTIONS}
    for d in dicts:
        for n in DIRECTIONS:
            out[n] += d[n]
    return out


def _release_errors(links) -> list | np.ndarray:
    if len(links) == 1:
        return links[0].cc.release_errors_wall
    return np.concatenate([link.cc.release_errors_wall.values() for link in links])


def _radio(proxy, accounts) -> dict | None:
    """The radio's accounts, per direction: every frame offered is delivered, dropped at a full air queue, lost on
    the air (by cause) or still pending; malformed frames never reach it (counted beside). One vehicle's radio;
    a fleet's network: its totals, with each vehicle's accounts in ``vehicles``."""
    radio = accounts[0]["radio"]
    if radio is None:
        return None
    if len(accounts) > 1:
        # One network shared by the vehicles (docs/radio.md, "A fleet on one radio network"): its totals per
        # direction, each vehicle's accounts beside them (``vehicles``), the slots.
        net = proxy.links[0].air.link.net.accounts()
        radio = {k: radio[k] for k in ("preset", "tdm", "air_rate_bps", "serial_baud", "packet_bytes", "network")}
        radio.update({k: v for k, v in net.items() if k != "total"}, **net["total"])
        radio["cc_lost_on_radio"] = sum(a["radio"]["cc_lost_on_radio"] for a in accounts)
        radio["gcs"]["malformed"] = proxy.side_gcs.malformed if proxy.side_gcs is not None else 0
        radio["vehicle"]["malformed"] = sum(s.malformed for s in proxy.vehicle_sides)
        return radio
    for name, side in (("gcs", proxy.side_gcs), ("vehicle", proxy.side_vehicle)):
        radio[name]["malformed"] = side.malformed if side is not None else 0
    return radio


def vehicle_summary(link) -> dict:
    """One vehicle's part of the run, its link's and its side's (``vehicles`` in proxy.json): the run's counts are
    these added over the vehicles."""
    cc, side = link.cc, link.sides[1]
    final = cc.delivered + cc.lost
    return {"sysid": link.sysid, "side": side.name if side is not None else None,
            "cc_received": cc.received, "cc_delivered": cc.delivered, "cc_lost": cc.lost,
            "cc_pending": len(cc.inflight), "repetitions": cc.transmissions,
            "loss_rate": cc.lost / final if final else None, "queue_drops": cc.queue_drops,
            "cc_send_failed": cc.send_failed, "cc_order_drops": link.cc_order_drops,
            "frames_gcs_to_vehicle": side.frames_sent if side is not None else 0,
            "frames_vehicle_to_gcs": side.frames_forwarded if side is not None else 0,
            "malformed_dropped": side.malformed if side is not None else 0,
            "position_reports_stamped": link.positions.stamped, "draws_waited_for_position": link.draws_waited,
            "radio_status_sent": link.status.sent, "vehicle_gaps_total": link.gaps.total,
            "release_error_wall_us": percentiles(cc.release_errors_wall, 1e6)}


def _gaps(links) -> dict:
    """The vehicle sides' gaps (emulator/gaps.py), in the order they opened."""
    if len(links) == 1:
        return links[0].gaps.summary()
    gaps = sorted((g for link in links for g in link.gaps.gaps), key=lambda g: g["wall_from"])
    return {"vehicle_gaps": gaps, "vehicle_gaps_total": sum(link.gaps.total for link in links)}


def proxy_summary(proxy) -> ProxySummary:
    cfg, links, reports = proxy.cfg, proxy.links, proxy.reports
    ccs = [link.cc for link in links]
    accounts = [link.accounts() for link in links]
    gcs, veh = proxy.side_gcs, proxy.side_vehicle
    sides = [s for s in (gcs, *proxy.vehicle_sides) if s is not None]
    scale = cfg.scenario.emulation.time_scale
    received, delivered, lost = (sum(getattr(c, a) for c in ccs) for a in ("received", "delivered", "lost"))
    transmissions = sum(c.transmissions for c in ccs)
    final = delivered + lost
    errors = _release_errors(links)
    clock = proxy.clock

    def side_count(side, attr):
        return getattr(side, attr) if side is not None else 0

    def ep_count(side, attr):
        return getattr(side.ep, attr) if side is not None else 0

    return ProxySummary(
        partial=bool(proxy.partial),
        stopped_by=proxy.stop_reason,
        scheme=cfg.scheme,
        k_max=proxy.k_max,
        t_rep=proxy.t_rep,
        time_scale=scale,
        link=links[0].kind,
        frames=cfg.scenario.emulation.frames,
        epoch=clock.epoch if clock is not None else None,
        epoch_source=proxy.epoch_source,
        seed=cfg.seed,
        gcs=cfg.gcs,
        vehicle=cfg.vehicle if isinstance(cfg.vehicle, str) else list(cfg.vehicle),
        vehicles=[vehicle_summary(link) for link in links],
        cc_types=list(cfg.cc_types),
        wall_duration_s=(proxy.now() - proxy._wall_start) if proxy._wall_start else 0.0,
        # The process's CPU seconds in its loop and its peak resident memory (bench fleet divides them).
        cpu_s=(time.process_time() - proxy._cpu_start) if proxy._cpu_start is not None else 0.0,
        max_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        frames_gcs_to_vehicle=side_count(gcs, "frames_forwarded"),
        frames_vehicle_to_gcs=sum(s.frames_forwarded for s in proxy.vehicle_sides),
        bytes_gcs_to_vehicle=side_count(gcs, "bytes_forwarded"),
        bytes_vehicle_to_gcs=sum(s.bytes_forwarded for s in proxy.vehicle_sides),
        cc_received=received,
        cc_delivered=delivered,
        cc_lost=lost,
        cc_pending=sum(len(c.inflight) for c in ccs),
        repetitions=transmissions,
        repetitions_beyond_first=sum(c.repetitions_beyond_first for c in ccs),
        avg_transmissions=transmissions / received if received else None,
        loss_rate=lost / final if final else None,
        malformed_dropped_gcs=side_count(gcs, "malformed"),
        malformed_dropped_vehicle=sum(s.malformed for s in proxy.vehicle_sides),
        frames_dropped_malformed={s.name: {r: s.reasons.get(r, 0) for r in fr.REASONS} for s in sides},
        duplicates_dropped={s.name: s.copies.copies for s in sides},
        # Each direction keeps its order: frames that waited behind an earlier one, and frames refused with the
        # direction's FIFO full (C&C counted apart).
        order_held=_added(a["order_held"] for a in accounts),
        order_drops=_added(a["order_drops"] for a in accounts),
        cc_order_drops=sum(link.cc_order_drops for link in links),
        frames_channel_lost=_added(a["channel_lost"] for a in accounts),
        frames_trace_lost=_added(a["trace_lost"] for a in accounts),
        cc_decode_errors=proxy.ingress.cc_decode_errors,
        queue_drops=sum(c.queue_drops for c in ccs),
        cc_send_failed=sum(c.send_failed for c in ccs),
        **_gaps(links),
        vehicle_refused=sum(s.ep.refused for s in proxy.vehicle_sides),
        gcs_clients_evicted=ep_count(gcs, "clients_evicted"),
        # Datagrams the kernel dropped before the proxy read them (a receive buffer full under a flood).
        kernel_drops={name: s.ep.kernel_drops() if s is not None else None
                      for name, s in (("gcs", gcs), ("vehicle", veh))},
        send_errors=sum(s.ep.send_errors for s in sides),
        streams={s.name: s.ep.stream_counts() for s in sides},
        router=proxy.router.summary(),
        position_reports=reports.position_reports,
        position_decode_errors=reports.position_decode_errors,
        position_reports_stamped=sum(link.positions.stamped for link in links),
        position_stamps_refused=reports.position_stamps_refused,
        draws_waited_for_position=sum(link.draws_waited for link in links),
        draws_before_position_report=sum(c.draws_before_report for c in ccs),
        radio_status_sent=sum(link.status.sent for link in links),
        release_error_wall_us=percentiles(errors, 1e6),
        release_error_us=percentiles(errors, 1e6 / scale),
        trace=proxy.trace.summary() if proxy.trace is not None else None,
        egress=proxy.egress.summary() if proxy.egress is not None else None,
        radio=_radio(proxy, accounts),
        held=_held(proxy),
    )


def _held(proxy) -> dict:
    """Every structure that grows with the traffic, its size now and its bound (tests/test_soak.py); a fleet's
    links' under ``v<sysid>_``."""
    links = proxy.links
    out = {}
    for link in links:
        prefix = f"v{link.sysid}_" if len(links) > 1 else ""
        out.update({prefix + k: v for k, v in link.held().items()})
    for side in proxy.sides:
        out.update(side.held())
    if proxy.trace is not None:
        out["trace_backlog"] = {"size": len(proxy.trace.backlog), "bound": proxy.trace.backlog_max}
    if proxy.egress is not None:
        out.update(proxy.egress.held())
    return out
