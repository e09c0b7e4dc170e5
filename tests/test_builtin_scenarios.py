"""The built-in scenarios load, validate, and mean what their comments say."""

import math

import numpy as np
import pytest

from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.scenario import builtin_names, load_scenario


def test_builtins_are_listed():
    assert {"paper", "realistic"} <= set(builtin_names())


@pytest.mark.parametrize("name", ["paper", "realistic"])
def test_builtin_loads_and_respects_alg3_bound(name):
    sc = load_scenario(name)
    assert (sc.link.k_max - 1) * sc.link.t_rep <= sc.timing.tti


def test_paper_scenario_holds_the_papers_values():
    sc = load_scenario("paper")
    assert (sc.timing.tti, sc.timing.n_tti, sc.timing.n_m) == (1e-3, 99, 9)
    c = sc.channel
    assert (c.carrier_hz, c.gamma_th_db, c.noise_dbm, c.power_dbm, c.n_cc_bytes) == (5e9, 5.5, -104, 18, 104)
    assert sc.queue.q_max == 10 and sc.trajectory.p0 == (80, 80, 20)
    assert sc.actions.vx == tuple(float(v) for v in range(-5000, 5001, 1000)) and sc.actions.vz == (0.0,)


def test_realistic_delays_are_a_few_milliseconds_in_real_time():
    sc = load_scenario("realistic")
    assert sc.emulation.time_scale == 1.0 and sc.timing.tti == 0.1
    assert max(map(abs, sc.actions.vx)) == 10
    ch = A2GChannel(sc.channel)
    p0 = sc.trajectory.p0
    # Eq. 4 at the mean LoS SNR and at the decoding threshold bound the delay of a decoded command.
    fast = ch.transmission_time(ch.mean_snr(p0, True))
    slow = ch.transmission_time(ch.decoder.gamma_th)
    assert 1e-3 < fast < slow < 10e-3
    assert math.isclose(slow, 832 / (5e4 * np.log2(1 + 10 ** 0.55)))
