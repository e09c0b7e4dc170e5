"""gsrc-mav bench link's parts that decide what it reports: the frames it offers and what counts as handled. How
fast anything goes is the benchmark's to measure, not a test's."""

from __future__ import annotations

import argparse

import pytest

from emulator import frames as fr
from emulator.forward import DUPLICATE_WINDOW
from gsrc_mav.benchmarks import link


def test_the_telemetry_mix_is_valid_frames_in_turn_none_a_copy_of_a_recent_one():
    s = link._Sender(epoch=1e9, time_scale=100.0, mix=link.MIX)
    sent = [s.frame(1e9 + 0.0005) for _ in range(4 * len(link.MIX) * 64)]     # all within one wall ms
    cc = fr.MSG_ID["SET_POSITION_TARGET_LOCAL_NED"]
    want = [cc if name == "cc" else fr.MSG_ID[name] for name in link.MIX]
    assert [fr.single(d) for d in sent] == want * (len(sent) // len(want))       # each one valid frame, CRC too
    # None is a copy the proxy would drop: no two alike within its duplicate window.
    assert all(len(set(sent[k:k + DUPLICATE_WINDOW])) == DUPLICATE_WINDOW for k in range(len(sent) - DUPLICATE_WINDOW))
    assert link.MIX.count("cc") / len(link.MIX) == 0.25


def test_cc_only_by_default():
    s = link._Sender(epoch=1e9, time_scale=100.0)
    assert {fr.single(s.frame(1e9 + k * 1e-4)) for k in range(50)} == {fr.MSG_ID["SET_POSITION_TARGET_LOCAL_NED"]}


def test_what_the_proxy_decided_not_to_deliver_counts_as_handled():
    assert link._decided_lost(None) == 0
    assert link._decided_lost({"cc_lost": 3, "frames_channel_lost": {"gcs": 5, "vehicle": 7}, "radio": None}) == 8
    radio = {"dropped_full": 11, "dropped_out": 2, "lost": {"outage": 1, "channel": 0, "burst": 4, "bytes": 0},
             "pending": 6}
    # C&C lost on the radio are among the radio's counts (every frame offered to it), not cc_lost's.
    assert link._decided_lost({"cc_lost": 3, "frames_channel_lost": {"gcs": 0}, "radio": {"gcs": radio}}) == 27


def _args(*argv):
    p = argparse.ArgumentParser()
    link.add_args(p)
    return p.parse_args(list(argv))


def test_frames_and_radio_are_scenario_settings_an_explicit_set_wins():
    a = _args("--frames", "all", "--radio", "sik", "--set", "emulation.frames=cc")
    assert link._overrides(a) == ["emulation.frames=all", "emulation.frames=cc"]
    a.overrides = link._overrides(a)
    sc = link.scenario_from_args(a)
    assert (sc.emulation.frames, sc.radio.preset) == ("cc", "sik")
    # the radio carries every frame: frames all beside it is a scenario error (docs/radio.md)
    a = _args("--frames", "all", "--radio", "sik")
    a.overrides = link._overrides(a)
    with pytest.raises(ValueError, match="emulation.frames"):
        link.scenario_from_args(a)
    assert link._overrides(_args()) == []


@pytest.mark.parametrize("argv", [("--frames", "most"), ("--radio", "wifi")])
def test_a_bad_frames_or_radio_is_refused(argv, capsys):
    with pytest.raises(SystemExit):
        _args(*argv)
    assert "invalid choice" in capsys.readouterr().err
