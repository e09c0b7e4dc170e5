"""The links' next times in one place (docs/design.md §4, "The links' times in one place"), so that the proxy's cost
per datagram does not grow with the number of vehicles.

The loop asks, on every datagram, for the earliest time any link needs it (its next deadline, to sleep to; its next
release, to spin for) and fires the links whose events have come. Asking every link each time is O(N) a datagram.
Here each link's times are kept in heaps and recomputed only for the links a datagram, an event or a report
touched (:meth:`Deadlines.touch`), so a datagram costs O(log N). A link's times change only through its own
calls (``submit_cc``, ``offer``, ``fire``, a position report of its vehicle) or the shared clock being set, never
by time passing alone, which is what makes recomputing only the touched ones exact.

The unit is a *group*: one link, or the links whose events are one process (a fleet's ``AirLink``s on one radio
network, :attr:`~emulator.links.Link.medium`): a group is touched, timed and fired as a whole, its links in order,
as the proxy fired every link before. Groups never act on one another.

Each group has four times: ``wake`` (its ``next_deadline()``, what the loop sleeps to), ``act`` (the earliest
time its ``fire`` does anything: the deadline without a draw's wait for its position report, so a draw that waits
is still seen, and counted, as the proxy saw it when it fired every link), ``release`` (its ``next_release()``,
what the loop spins for) and ``status`` (its proxy-made RADIO_STATUS). One link is its own shortcut: no heap.
"""

from __future__ import annotations

import heapq
import math

INF = math.inf
_STALE = -INF     # a time popped from the heap, to be pushed again at the next refresh whatever it then is


class Earliest:
    """The least of ``n`` values that change one at a time: a heap of (value, index); an entry whose value is no
    longer its index's is stale and dropped when it comes to the top. Rebuilt when stale entries outnumber the
    values four to one, so its size stays bounded whatever the traffic."""

    __slots__ = ("value", "heap", "_limit")

    def __init__(self, n: int):
        self.value = [INF] * n
        self.heap: list[tuple[float, int]] = []
        self._limit = 4 * n + 16

    def set(self, i: int, v: float | None) -> None:
        if v is None:
            v = INF
        if v == self.value[i]:
            return
        self.value[i] = v
        if v < INF:
            heap = self.heap
            heapq.heappush(heap, (v, i))
            if len(heap) > self._limit:
                self.heap = [(x, k) for k, x in enumerate(self.value) if x < INF]
                heapq.heapify(self.heap)

    def first(self) -> float:
        """The least value (inf when none)."""
        heap, value = self.heap, self.value
        while heap:
            v, i = heap[0]
            if value[i] == v:
                return v
            heapq.heappop(heap)
        return INF

    def pop_due(self, t: float) -> list[int]:
        """The indices whose value is at or before ``t``, taken out (their value stale until set again)."""
        heap, value = self.heap, self.value
        out = []
        while heap and heap[0][0] <= t:
            v, i = heapq.heappop(heap)
            if value[i] == v:
                value[i] = _STALE
                out.append(i)
        return out


class Deadlines:
    """The earliest ``next_deadline()`` and ``next_release()`` over ``links``, the links due to fire by a time,
    and each link's RADIO_STATUS time, kept up to date by :meth:`touch` (every caller that changes a link says so)."""

    def __init__(self, links):
        self.links = list(links)
        self.one = self.links[0] if len(self.links) == 1 else None
        groups: dict[int, list[int]] = {}
        for k, link in enumerate(self.links):
            key = id(link.medium) if link.medium is not None else id(link)
            groups.setdefault(key, []).append(k)
        self.groups = [tuple(self.links[k] for k in ks) for ks in groups.values()]
        self._group_of = [0] * len(self.links)
        for g, ks in enumerate(groups.values()):
            for k in ks:
                self._group_of[k] = g
        self._index = {id(link): k for k, link in enumerate(self.links)}
        n = len(self.groups)
        self.wake, self.act, self.release = Earliest(n), Earliest(n), Earliest(n)
        self.status = Earliest(len(self.links))
        self._dirty: set[int] = set(range(n))

    def touch(self, link) -> None:
        """``link`` changed (a frame in, an event fired, a report of its vehicle): its group's times are read again
        before the next answer."""
        self._dirty.add(self._group_of[self._index[id(link)]])

    def touch_all(self) -> None:
        """Every link changed (the shared clock was set)."""
        self._dirty.update(range(len(self.groups)))

    def _refresh(self) -> None:
        dirty = self._dirty
        wake, act, release, groups = self.wake, self.act, self.release, self.groups
        while dirty:
            g = dirty.pop()
            w = a = r = INF
            for link in groups[g]:
                x = link.next_deadline()
                if x is not None and x < w:
                    w = x
                x = link.next_action()
                if x is not None and x < a:
                    a = x
                x = link.next_release()
                if x is not None and x < r:
                    r = x
            wake.set(g, w)
            act.set(g, a)
            release.set(g, r)

    def next_deadline(self) -> float | None:
        """Wall time of the links' earliest event (a draw, an arrival, a frame's turn, a radio event)."""
        if self.one is not None:            # asked on every datagram: one vehicle, one call
            return self.one.next_deadline()
        if self._dirty:
            self._refresh()
        t = self.wake.first()
        return None if t == INF else t

    def next_release(self) -> float | None:
        """The earliest moment a frame leaves a link, not a draw."""
        if self.one is not None:
            return self.one.next_release()
        if self._dirty:
            self._refresh()
        t = self.release.first()
        return None if t == INF else t

    def fire(self, t: float) -> None:
        """Every group with an event due by ``t`` fires, its links in order, each event at its own time; the others
        are not asked (firing them would do nothing)."""
        if self.one is not None:
            self.one.fire(t)
            return
        if self._dirty:
            self._refresh()
        due = self.act.pop_due(t)
        if not due:
            return
        due.sort()          # in the links' order, as when every link was fired in turn
        dirty = self._dirty
        for g in due:
            for link in self.groups[g]:
                link.fire(t)
            dirty.add(g)

    # ---- RADIO_STATUS, the proxy's own (clean links) ----------------------------------------------------
    def set_status(self, link) -> None:
        """``link``'s RADIO_STATUS time (``link.status.next``) was set or moved on."""
        self.status.set(self._index[id(link)], link.status.next)

    def next_status(self) -> float:
        """The earliest RADIO_STATUS time (inf when none)."""
        if self.one is not None:
            return self.one.status.next
        return self.status.first()

    def status_due(self, t: float) -> list:
        """The links whose RADIO_STATUS time has come by ``t``, in order; each must be set again (:meth:`set_status`)
        whether it was sent or deferred."""
        if self.one is not None:
            return [self.one] if t >= self.one.status.next else []
        due = self.status.pop_due(t)
        due.sort()
        return [self.links[k] for k in due]
