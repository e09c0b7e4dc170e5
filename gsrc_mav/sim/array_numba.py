"""The array engine's TTI compiled with Numba: each run's events of one TTI in order, over all runs of a batch.

Numba is a dependency; :class:`~gsrc_mav.sim.array.ArrayEpisodes` uses this where it imports, else its numpy
lockstep passes (a platform without Numba's wheel); both hold the same state arrays and give the same numbers (the
tests run both).
Why it earns its place, measured by ``gsrc-mav bench sim``: a numpy pass costs tens of microseconds per array
operation whatever the batch, and a TTI of VA-QOM takes dozens of passes; compiled, a run's TTI is a few
microseconds of scalar code.

The arithmetic is the event engine's, operation for operation, and the transcendental functions (pow, log2, exp,
asin) are the C library's, as Python's ``math`` calls them, so the UAV's state is the event engine's bit for bit.
VoI's norm is the one place the event engine calls BLAS (np.linalg.norm); where two ranked neighbours lie within
its rounding, the row is ranked by the event engine's own scalar functions (``numba.objmode``).
"""

from __future__ import annotations

import contextlib
import math
import os

import numba
import numpy as np
from filelock import FileLock
from numba import njit

from ..model.channel import SPEED_OF_LIGHT
from ..model.queues import TIME_EPS, semantic_information, voi

_GEN, _REM, _STARTED, _VEL, _PGEN = 0, 1, 2, 3, 6
EPS = TIME_EPS


def rank_reference(aoi: np.ndarray, p_hat: np.ndarray, g_hat: np.ndarray, tti: float) -> np.ndarray:
    """VaqomQueue.rerank's order of n entries, computed with its own scalar functions."""
    keys = [(-semantic_information(float(aoi[l]), voi(p_hat[l], g_hat), tti), float(aoi[l]))
            for l in range(len(aoi))]
    return np.array(sorted(range(len(aoi)), key=keys.__getitem__), dtype=np.int64)


@njit(cache=True, inline="always")
def _score(r, ta, tb, px, py, pz, vx, vy, vz, t0, h, gx, gy, gz, ux, uy, uz, sq_sum, n_samples, errs):
    ja = math.floor((ta - t0) / h + 1e-7)
    n = math.floor((tb - t0) / h + 1e-7) - ja
    if n <= 0:
        return
    c = t0 + ja * h - ta
    m1 = n * (n + 1) / 2
    s1 = n * c + h * m1
    s2 = n * c * c + 2 * c * h * m1 + h * h * n * (n + 1) * (2 * n + 1) / 6
    dt = ta - t0
    ex = px - (gx + ux * dt)
    ey = py - (gy + uy * dt)
    ez = pz - (gz + uz * dt)
    wx = vx - ux
    wy = vy - uy
    wz = vz - uz
    sq_sum[r] += (n * (ex * ex + ey * ey + ez * ez) + 2 * s1 * (ex * wx + ey * wy + ez * wz)
                  + s2 * (wx * wx + wy * wy + wz * wz))
    n_samples[r] += n
    if errs.shape[1] > 0:
        # Recording: sample ja + k (time t_a + c + k h) is sample_times' index round(t0 / h) + ja + k - 1. Numba
        # checks no bounds, so the range keeps every store inside the buffer.
        base = int(round(t0 / h)) + int(ja) - 1
        for k in range(max(1, -base), min(int(n) + 1, errs.shape[1] - base)):
            s = c + k * h
            dx = ex + wx * s
            dy = ey + wy * s
            dz = ez + wz * s
            errs[r, base + k] = dx * dx + dy * dy + dz * dz


@njit(cache=True, inline="always")
def _note_head(r, t, q, q_n, aoi_buf, aoi_n):
    if q_n[r] > 0 and q[r, 0, _STARTED] == 0.0:
        q[r, 0, _STARTED] = 1.0
        aoi_buf[r, aoi_n[r]] = t[r] - q[r, 0, _GEN]
        aoi_n[r] += 1


@njit(cache=True)
def _rerank(r, tnow, tti, q_max, p, q, q_n):
    n = q_n[r]
    if n < 2:
        return
    aoi = np.empty(n)
    for l in range(n):
        aoi[l] = tnow - q[r, l, _GEN]
    f = 0
    for l in range(1, n):
        if aoi[l] < aoi[f]:
            f = l
    g_hat = np.empty(3)
    for c in range(3):
        g_hat[c] = q[r, f, _PGEN + c] + tti * q[r, f, _VEL + c]
    horizon = (math.floor(tnow / tti + 1e-9) + 1.0) * tti - tnow
    p_hat = np.empty((n, 3))
    d = np.empty((n, 3))
    si = np.empty(n)
    vmax = 0.0
    for l in range(n):
        for c in range(3):
            p_hat[l, c] = p[r, c] + q[r, l, _VEL + c] * horizon
            d[l, c] = p_hat[l, c] - g_hat[c]
        v = -math.sqrt(d[l, 0] * d[l, 0] + d[l, 1] * d[l, 1] + d[l, 2] * d[l, 2])
        vmax = max(vmax, -v)
        si[l] = 1.0 if aoi[l] < tti - EPS else math.exp(v)
    # Stable insertion sort by (-si, aoi): the event engine's list.sort key.
    order = np.arange(n)
    for a in range(1, n):
        x = order[a]
        b = a - 1
        while b >= 0 and (si[order[b]] < si[x] or (si[order[b]] == si[x] and aoi[order[b]] > aoi[x])):
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = x
    tol = 4e-15 * (1.0 + vmax)
    close = False
    for a in range(n - 1):
        x, y = order[a], order[a + 1]
        if si[x] - si[y] <= tol * max(si[x], 1e-300):
            if d[x, 0] != d[y, 0] or d[x, 1] != d[y, 1] or d[x, 2] != d[y, 2]:
                close = True
    if close:
        with numba.objmode(order="int64[:]"):
            order = rank_reference(aoi, p_hat, g_hat, tti)
    moved = False
    for a in range(n):
        if order[a] != a:
            moved = True
    if moved:
        tmp = q[r, :n].copy()
        for a in range(n):
            q[r, a] = tmp[order[a]]
    if n > q_max:
        q_n[r] = q_max


@njit(cache=True, inline="always")
def _advance(r, target, vaqom, tti, q_max, t, p, q, q_n, bp_t, pending, pend_t, pend_p, pend_slot, c_gen, c_pgen,
             t0, h, gx, gy, gz, ux, uy, uz, sq_sum, n_samples, errs, aoi_buf, aoi_n):
    while t[r] < target - EPS:
        if q_n[r] == 0:
            _score(r, t[r], target, p[r, 0], p[r, 1], p[r, 2], 0.0, 0.0, 0.0, t0, h, gx, gy, gz, ux, uy, uz,
                   sq_sum, n_samples, errs)
            t_stop = target
            spent = False
        else:
            rem = q[r, 0, _REM]
            t_stop = min(target, t[r] + rem)
            dt = t_stop - t[r]
            if dt > 0:
                vx, vy, vz = q[r, 0, _VEL], q[r, 0, _VEL + 1], q[r, 0, _VEL + 2]
                _score(r, t[r], t_stop, p[r, 0], p[r, 1], p[r, 2], vx, vy, vz, t0, h, gx, gy, gz, ux, uy, uz,
                       sq_sum, n_samples, errs)
                p[r, 0] = p[r, 0] + vx * dt
                p[r, 1] = p[r, 1] + vy * dt
                p[r, 2] = p[r, 2] + vz * dt
                if math.isfinite(rem):
                    q[r, 0, _REM] = rem - dt
            left = q[r, 0, _REM]
            spent = left <= EPS or t_stop + left <= t_stop    # Uav._spent: below the clock's resolution too
        t[r] = t_stop
        bp_t[r] = t_stop
        if pending[r]:
            w = (c_gen[pend_slot] - pend_t[r]) / (t_stop - pend_t[r])
            for c in range(3):
                c_pgen[r, pend_slot, c] = pend_p[r, c] + w * (p[r, c] - pend_p[r, c])
            pending[r] = False
        if q_n[r] == 0 and not spent:
            break
        if spent:
            n = q_n[r]
            for a in range(n - 1):
                q[r, a] = q[r, a + 1]
            q_n[r] = n - 1
            if vaqom:
                _rerank(r, t[r], tti, q_max, p, q, q_n)
            _note_head(r, t, q, q_n, aoi_buf, aoi_n)
    if target > t[r]:
        _score(r, t[r], target, p[r, 0], p[r, 1], p[r, 2], 0.0, 0.0, 0.0, t0, h, gx, gy, gz, ux, uy, uz,
               sq_sum, n_samples, errs)
        t[r] = target


@njit(cache=True)
def _run_block(i_first, vel, g0, u, vaqom, tti, q_max, budget, k_max, t_rep, newest,
              t, p, q, q_n, bp_t, pending, pend_t, pend_p,
              c_i, c_gen, c_vel, c_pgen, c_sent, c_arrival, c_next, c_is_send,
              u_los, fading, transmissions, lost,
              h, sq_sum, n_samples, errs, aoi_buf, aoi_n,
              bs, los_a, los_b, carrier, alpha, p_over_n, ex_los, ex_nlos, gamma_th, n_cc8, bandwidth):
    """TTIs i_first .. i_first + len(vel) - 1 of every run, one run after the other (state arrays updated in
    place): vel (TTIs, R or 1, 3) the commands m_i; g0, u (TTIs, R or 1, 3) the target pieces g_{i-1}, (g_i -
    g_{i-1}) / T. One TTI at a time for a closed-loop generator; a whole episode at once for an open-loop one, so
    a run's state stays in cache for its episode. errs: (R, N_TTI N_M), each Eq. 9 sample's squared error, or
    (0, 0) when not recorded (one signature either way). newest (N_TTI + 1,): the latest TTI <= i that carries a
    command, i itself where TTI i does (a fleet's round-robin leaves TTIs without one; vel is then not read)."""
    W = c_gen.shape[0]
    n_blk = vel.shape[0]
    for r in range(t.shape[0]):
        vr = r if vel.shape[1] > 1 else 0
        gr = r if g0.shape[1] > 1 else 0
        for ii in range(n_blk):
            i = i_first + ii
            t0 = (i - 1) * tti
            t1 = i * tti
            s_new = i % W
            sends = newest[i] == i
            s_pend = newest[i] % W      # the newest command, whose p(t_gen) may wait for the next breakpoint
            if sends:
                c_i[s_new] = i
                c_gen[s_new] = t0
            recycle = i > W and newest[i - W] == i - W
            gx, gy, gz = g0[ii, gr, 0], g0[ii, gr, 1], g0[ii, gr, 2]
            ux, uy, uz = u[ii, gr, 0], u[ii, gr, 1], u[ii, gr, 2]
            if t[r] < t0:       # (a call flies nowhere when the run is there: skip its bookkeeping)
                _advance(r, t0, vaqom, tti, q_max, t, p, q, q_n, bp_t, pending, pend_t, pend_p, s_pend, c_gen,
                         c_pgen, t0, h, gx, gy, gz, ux, uy, uz, sq_sum, n_samples, errs, aoi_buf, aoi_n)
            if vaqom:
                _rerank(r, t[r], tti, q_max, p, q, q_n)
                _note_head(r, t, q, q_n, aoi_buf, aoi_n)
            # Command i: its slot's previous command (i - W) is long settled.
            if recycle and math.isinf(c_arrival[r, s_new]):
                lost[r] += 1
            if sends:
                for c in range(3):
                    c_vel[r, s_new, c] = vel[ii, vr, c]
                    c_pgen[r, s_new, c] = p[r, c]
                    pend_p[r, c] = p[r, c]
                pending[r] = bp_t[r] < t0
                pend_t[r] = bp_t[r]
                c_sent[r, s_new] = 0
                c_arrival[r, s_new] = math.inf
                c_next[r, s_new] = t0
                c_is_send[r, s_new] = True
            else:
                c_next[r, s_new] = math.inf
                c_is_send[r, s_new] = False
            while True:
                best = math.inf
                bslot = -1
                for j in range(W):
                    s = (i - W + 1 + j) % W
                    if c_next[r, s] < best:
                        best = c_next[r, s]
                        bslot = s
                if not best < t1:
                    break
                if t[r] < best:
                    _advance(r, best, vaqom, tti, q_max, t, p, q, q_n, bp_t, pending, pend_t, pend_p, s_pend,
                             c_gen, c_pgen, t0, h, gx, gy, gz, ux, uy, uz, sq_sum, n_samples, errs, aoi_buf, aoi_n)
                if c_is_send[r, bslot]:
                    # Alg. 3's next repetition, through the channel of Eqs. 1-5 at the UAV's position now.
                    k = c_sent[r, bslot]
                    ic = c_i[bslot]
                    dx = p[r, 0] - bs[0]
                    dy = p[r, 1] - bs[1]
                    dz = p[r, 2] - bs[2]
                    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                    theta = 90.0 if dist <= 0.0 else math.degrees(math.asin(max(-1.0, min(1.0, dz / dist))))
                    los = u_los[r, ic - 1, k] < 1.0 / (1.0 + los_a * math.exp(-los_b * (theta - los_a)))
                    path_loss = (4.0 * math.pi * max(dist, 1e-3) * carrier / SPEED_OF_LIGHT) ** alpha
                    snr = p_over_n * fading[r, ic - 1, k] / (path_loss * (ex_los if los else ex_nlos))
                    if snr > gamma_th:
                        t_arr = best + n_cc8 / (bandwidth * math.log2(1.0 + snr))
                        if t_arr < c_arrival[r, bslot]:
                            c_arrival[r, bslot] = t_arr
                    k += 1
                    c_sent[r, bslot] = k
                    transmissions[r] += 1
                    t_next = c_gen[bslot] + k * t_rep
                    if k < k_max and t_next < c_arrival[r, bslot]:
                        c_next[r, bslot] = t_next
                    else:
                        c_next[r, bslot] = c_arrival[r, bslot]
                        c_is_send[r, bslot] = False
                else:
                    # The earliest decoded copy enters the receiver queue.
                    c_next[r, bslot] = math.inf
                    if vaqom:
                        col = q_n[r]
                        q_n[r] = col + 1
                    else:
                        col = 0
                        q_n[r] = 1
                    q[r, col, _GEN] = c_gen[bslot]
                    q[r, col, _REM] = budget
                    q[r, col, _STARTED] = 0.0
                    for c in range(3):
                        q[r, col, _VEL + c] = c_vel[r, bslot, c]
                        q[r, col, _PGEN + c] = c_pgen[r, bslot, c]
                    if vaqom:
                        _rerank(r, best, tti, q_max, p, q, q_n)
                    _note_head(r, t, q, q_n, aoi_buf, aoi_n)
            if t[r] < t1:
                _advance(r, t1, vaqom, tti, q_max, t, p, q, q_n, bp_t, pending, pend_t, pend_p, s_pend, c_gen,
                         c_pgen, t0, h, gx, gy, gz, ux, uy, uz, sq_sum, n_samples, errs, aoi_buf, aoi_n)


# The kernel is compiled on its first call and cached on disk (cache=True: the __pycache__ beside this file, or
# NUMBA_CACHE_DIR). Numba writes each cache file to a unique temporary name and renames it into place, so no reader
# sees a torn file; but two processes starting at once (a fresh clone's `reproduce --workers 2`) would both miss
# the cache, both spend the compile (tens of seconds on a loaded core), and each rewrite the index from what it
# read, the last writer's copy winning. A lock in the cache directory around the first call of each process
# serialises them: the first compiles and saves, the next loads what it saved.
_loaded = False


@contextlib.contextmanager
def _first_call_lock():
    path = os.path.join(_run_block.stats.cache_path, "gsrc-mav-compile.lock")
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        lock = FileLock(path)
        lock.acquire()
    except OSError:          # a cache directory we cannot write: Numba then compiles without caching anyway
        yield
        return
    try:
        yield
    finally:
        lock.release()


def run_block(*args):
    """:func:`_run_block`, its first call in a process (compile, or load the cache) under the cache's lock."""
    global _loaded
    if _loaded:
        return _run_block(*args)
    with _first_call_lock():
        out = _run_block(*args)
    _loaded = True
    return out
