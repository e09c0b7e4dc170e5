"""A logged link as a trace (``gsrc-mav linktrace``) and the trace as a loss process (docs/linktrace.md).

The logs are written here with pymavlink (examples/flight_logs.py, examples/link_logs.py), dropping frames by a
Gilbert-Elliott chain of our own seed, so every lost frame is known: the extraction's counts are checked exactly,
the fitted rates and the replayed process's statistics within sampling errors computed by hand below.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from gsrc_mav.cli.main import main
from gsrc_mav.model.linktrace import Bin, LinkTrace, TraceLoss, extract, fit, read_trace, write_trace
from gsrc_mav.model.scenario import ScenarioError, load_scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))
import flight_logs as fl  # noqa: E402
import link_logs as ll  # noqa: E402

T0 = fl.LOG_EPOCH_S


def _pieces(lost: np.ndarray, k: np.ndarray, j: int) -> tuple[list[int], bool]:
    """The run lengths of the lost frames in bin j (frames in order, k their bins), and whether the last goes on."""
    runs, cont = [], False
    idx = np.flatnonzero(k == j)
    for n, i in enumerate(idx):
        if lost[i]:
            if n > 0 and lost[i - 1]:
                runs[-1] += 1
            else:
                runs.append(1)
    if len(idx) and lost[idx[-1]] and idx[-1] + 1 < len(lost) and lost[idx[-1] + 1]:
        cont = True
    return runs, cont


# ---- the round trip: a known loss pattern in, its counts out ------------------------------------------------------

PHASES = ((0.02, 0.5), (0.05, 0.25), (0.02, 0.1))     # (p, r) per 10 s bin


@pytest.fixture(scope="module")
def round_trip(tmp_path_factory):
    path = tmp_path_factory.mktemp("rt") / "lossy.tlog"
    t, lost = ll.lossy_log(path, rate_hz=100.0, duration_s=30.0, phases=PHASES, seed=11)
    trace, counts = extract(path, 10.0)
    return t, lost, trace, counts


def test_the_counts_per_bin_are_the_frames_dropped(round_trip):
    t, lost, trace, counts = round_trip
    assert counts == {"corrupt": 0, "junk": 0, "stamps back": 0}
    bins = trace.sources[(1, 1)]
    k = (t // 10.0).astype(int)        # the log's first record (the GCS's HEARTBEAT) is at t = 0
    assert [b.t_s for b in bins] == [0.0, 10.0, 20.0]
    for j, b in enumerate(bins):
        runs, cont = _pieces(lost, k, j)
        assert (b.expected, b.lost, b.runs, b.cont) == (int(np.sum(k == j)), int(lost[k == j].sum()), runs, cont)
        assert (b.duplicates, b.late, b.restarts, b.silence_s) == (0, 0, 0, 0.0)
    # 3000 frames: the 8-bit sequence wrapped 11 times, and no wrap was read as 255 losses.
    assert sum(b.expected for b in bins) == 3000
    assert [(b.expected, b.lost) for b in trace.sources[(255, 190)]] == [(10, 0)] * 3


def test_the_fitted_rates_are_the_dropping_chains_within_sampling_error(round_trip):
    # p-hat = runs begun / frames received is a binomial proportion of the good frames, r-hat = runs ended / frames
    # lost one of the bad: their standard errors are sqrt(p (1 - p) / received) and sqrt(r (1 - r) / lost). Four of
    # them: a chance failure once in 16 000.
    _, _, trace, _ = round_trip
    bins = trace.sources[(1, 1)]
    f = fit(bins, 10.0)
    for j, (p, r) in enumerate(PHASES):
        received, lost = bins[j].expected - bins[j].lost, bins[j].lost
        assert abs(f.p[j] - p) <= 4 * math.sqrt(p * (1 - p) / received), (j, f.p[j], p)
        assert abs(f.r[j] - r) <= 4 * math.sqrt(r * (1 - r) / lost), (j, f.r[j], r)


def test_the_shipped_trace_is_what_the_command_writes(tmp_path, capsys):
    ll.lossy_log(tmp_path / "lossy.tlog")
    assert main(["linktrace", str(tmp_path / "lossy.tlog"), "--out", str(tmp_path / "lossy.trace"), "--summary"]) == 0
    assert (tmp_path / "lossy.trace").read_text() == (EXAMPLES / "lossy.trace").read_text()
    out = capsys.readouterr().out
    assert "lost 257 of 3000 (8.57%)" in out and "█" in out and "lost 0 of 60" in out


# ---- the sequence's quirks ---------------------------------------------------------------------------------------

def _records(times, system=1, component=1):
    return [(T0 + t, system, component, fl.heartbeat()) for t in times]


def _concat(tmp_path, parts) -> Path:
    """Logs written apart and joined: each part's sequence starts at 0 (a sender that began again)."""
    out = tmp_path / "joined.tlog"
    data = b""
    for n, (records, dropped) in enumerate(parts):
        fl.write_tlog(tmp_path / f"part{n}.tlog", records, dropped)
        data += (tmp_path / f"part{n}.tlog").read_bytes()
    out.write_bytes(data)
    return out


def test_a_wrap_is_not_a_loss_and_a_gap_across_it_is_counted(tmp_path):
    # 300 frames at 10 Hz, frames 254..257 dropped: seq 253 then 2 (mod 256), 4 lost, one run.
    path = _concat(tmp_path, [(_records(0.05 + 0.1 * np.arange(300)), range(254, 258))])
    bins = extract(path, 10.0)[0].sources[(1, 1)]
    assert [(b.expected, b.lost, b.runs) for b in bins] == [(100, 0, []), (100, 0, []), (100, 4, [4])]


def test_restarts_duplicates_late_and_corrupt_frames_are_counted_not_read_as_losses(tmp_path):
    ten_hz = 0.05 + 0.1 * np.arange(50)
    # Part 1: 50 frames, seq 0..49. Part 2, 0.1 s later: the sender began again at seq 0 (a jump back). Part 3,
    # 5 s later: again at 0 after a silence longer than --silence 2.
    path = _concat(tmp_path, [(_records(ten_hz), ()), (_records(5.05 + ten_hz), ()),
                              (_records(15.05 + ten_hz), ())])
    data = path.read_bytes()
    size = len(data) // 150                  # 150 HEARTBEATs of one size, each after its 8-byte stamp
    rec = [data[i * size:(i + 1) * size] for i in range(150)]
    # Frame 10 twice (a copy), frames 20 and 21 swapped (21 comes first, its stamp kept: 20 is late), frame 30's CRC
    # broken.
    broken = bytearray(rec[30])
    broken[-1] ^= 0xFF
    body = (rec[:11] + [rec[10]] + rec[11:20] + [rec[20][:8] + rec[21][8:], rec[21][:8] + rec[20][8:]] + rec[22:30]
            + [bytes(broken)] + rec[31:])
    path.write_bytes(b"".join(body))
    trace, counts = extract(path, 10.0, silence=2.0)
    bins = trace.sources[(1, 1)]
    assert counts["corrupt"] == 1
    assert sum(b.duplicates for b in bins) == 1
    assert sum(b.late for b in bins) == 1
    assert sum(b.restarts for b in bins) == 2
    # Expected: 150 frames, none counted twice; lost: the corrupt one alone (the late one arrived after all).
    assert sum(b.expected for b in bins) == 150 and sum(b.lost for b in bins) == 1
    # The silence (9.95 .. 15.05 s of the part-2 frames' stamps) is marked; it ends at the restart.
    assert sum(b.silence_s for b in bins) == pytest.approx(15.05 - 9.95)


def test_radio_status_fields_are_kept_per_bin(tmp_path):
    msgs = [fl.mavlink2.MAVLink_radio_status_message(rssi, 150, 80, 40, 35, rxerr, 5) for rssi, rxerr in
            ((100, 65534), (110, 1), (120, 3))]
    path = tmp_path / "radio.tlog"
    fl.write_tlog(path, [(T0 + t, 51, 68, m) for t, m in zip((0.2, 0.7, 1.2), msgs)])
    b0, b1 = extract(path, 1.0)[0].sources[(51, 68)]
    assert b0.radio["rssi"] == 105.0 and b0.radio["txbuf"] == 80.0 and b0.radio["rxerrors"] == 3   # 65534 -> 1: +3
    assert b1.radio["rssi"] == 120.0 and b1.radio["rxerrors"] == 2 and b1.radio["fixed"] == 0


@pytest.mark.parametrize("content,message", [
    (b"", "is empty"),
    (bytes(np.random.default_rng(3).integers(0, 256, 3000, dtype=np.uint8)), "is not a tlog"),
])
def test_a_log_that_is_no_tlog_is_refused_in_one_line(tmp_path, capsys, content, message):
    path = tmp_path / "x.tlog"
    path.write_bytes(content)
    assert main(["linktrace", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and err.startswith("gsrc-mav linktrace: error: ")


def test_a_log_of_corrupt_frames_only_is_refused_in_one_line(tmp_path, capsys):
    path = tmp_path / "bad.tlog"
    fl.write_tlog(path, _records([0.1, 0.2]))
    data = bytearray(path.read_bytes())
    half = len(data) // 2
    data[half - 1] ^= 0xFF
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    assert main(["linktrace", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a tlog: no intact MAVLink frame" in err and "(2 corrupt)" in err


# ---- the file ----------------------------------------------------------------------------------------------------

def _trace(tmp_path, rows: str, meta: str = "# bin_s: 1\n") -> Path:
    path = tmp_path / "t.trace"
    path.write_text("# gsrc-mav linktrace 1\n" + meta + rows)
    return path


def test_a_trace_written_reads_back_the_same(round_trip, tmp_path):
    trace = round_trip[2]
    write_trace(tmp_path / "t.trace", trace)
    back = read_trace(tmp_path / "t.trace")
    assert back.bin_s == trace.bin_s and back.sources.keys() == trace.sources.keys()
    for key, bins in trace.sources.items():
        assert back.sources[key] == bins


def test_a_hand_written_trace_with_only_the_required_columns_is_read(tmp_path):
    path = _trace(tmp_path, "system,component,t_s,expected,lost\n1,1,0,10,2\n1,1,1,10,0\n")
    bins = read_trace(path).sources[(1, 1)]
    assert bins[0].runs == [1, 1] and bins[1].expected == 10


@pytest.mark.parametrize("rows,meta,message", [
    ("system,component,t_s,expected,lost\n", "", "'# bin_s: S' with S > 0 seconds is missing"),
    ("system,component,t_s,expected,lost,colour\n1,1,0,1,0,red\n", "# bin_s: 1\n", "unknown column 'colour'"),
    ("system,component,t_s,expected\n", "# bin_s: 1\n", "no column 'lost'"),
    ("system,component,t_s,expected,lost\n1,1,0,3,4\n", "# bin_s: 1\n", "lost 4 exceeds expected 3"),
    ("system,component,t_s,expected,lost,runs\n1,1,0,9,4,2 1\n", "# bin_s: 1\n", "runs sum to 3, not to lost (4)"),
    ("system,component,t_s,expected,lost\n1,1,0,9,4\n1,1,2,9,4\n", "# bin_s: 1\n", "does not follow 0 by one bin"),
    ("system,component,t_s,expected,lost\n1,1,0.5,9,4\n", "# bin_s: 1\n", "t_s: expected a multiple of bin_s"),
    ("system,component,t_s,expected,lost\n1,1,0,-9,4\n", "# bin_s: 1\n", "expected: expected a count, got '-9'"),
    ("system,component,t_s,expected,lost\n1,1,0\n", "# bin_s: 1\n", "3 values for 5 columns"),
])
def test_a_bad_trace_is_refused_in_one_line_naming_its_line(tmp_path, rows, meta, message):
    with pytest.raises(ScenarioError) as e:
        read_trace(_trace(tmp_path, rows, meta))
    assert message in str(e.value) and "\n" not in str(e.value) and str(e.value).startswith("link.trace: ")


def test_a_file_that_is_no_trace_is_refused(tmp_path):
    (tmp_path / "x.trace").write_text("system,component\n")
    with pytest.raises(ScenarioError, match="is not a trace"):
        read_trace(tmp_path / "x.trace")


# ---- the loss process --------------------------------------------------------------------------------------------

def _bins(spec, bin_s: float = 1.0) -> list[Bin]:
    """Bins of (expected, lost, runs) with no run crossing an edge."""
    return [Bin(t_s=j * bin_s, expected=e, lost=sum(runs), runs=list(runs)) for j, (e, runs) in enumerate(spec)]


def _draw(loss: TraceLoss, n_per_bin: int, bins: int, seed: int, t_end: float | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = (np.arange(n_per_bin * bins) + 0.5) / n_per_bin if t_end is None else np.linspace(0, t_end, n_per_bin)
    return np.array([loss.lost(float(x), rng) for x in t])


def test_long_draws_reproduce_each_bins_loss_rate_and_mean_burst_within_sampling_error():
    # Three bins of 1 s, each fitted from counts with runs begun = runs ended, so the chain's stationary loss
    # p/(p+r) is the bin's lost/expected and its mean run 1/r the bin's. Drawn 50 000 frames per bin.
    spec = [(50_000, [4] * 1250), (50_000, [1] * 500), (50_000, [20] * 1000)]
    gefit = fit(_bins(spec), 1.0)
    n = 50_000
    lost = _draw(TraceLoss(gefit), n, 3, seed=5)
    for j, (expected, runs) in enumerate(spec):
        x = lost[j * n:(j + 1) * n]
        pi, b = sum(runs) / expected, sum(runs) / len(runs)
        p, r = gefit.p[j], gefit.r[j]
        assert pi == pytest.approx(p / (p + r)) and b == pytest.approx(1 / r)
        # The loss rate of n frames of a two-state chain: variance pi (1 - pi) / n (1 + lam) / (1 - lam), lam =
        # 1 - p - r its second eigenvalue (the frames' correlation decays as lam^k). Runs are geometric, mean 1/r,
        # variance (1 - r) / r^2, about n pi r of them. Four standard errors each.
        lam = 1 - p - r
        assert abs(x.mean() - pi) <= 4 * math.sqrt(pi * (1 - pi) / n * (1 + lam) / (1 - lam)), (j, x.mean(), pi)
        starts = np.flatnonzero(x & ~np.concatenate([[False], x[:-1]]))
        ends = np.flatnonzero(x & ~np.concatenate([x[1:], [False]]))
        mean_run = float(np.mean(ends - starts + 1))
        assert abs(mean_run - b) <= 4 * math.sqrt((1 - r) / r ** 2 / len(starts)), (j, mean_run, b)


def test_the_same_seed_gives_the_same_losses():
    gefit = fit(_bins([(100, [3, 3]), (100, [10])]), 1.0)
    assert np.array_equal(_draw(TraceLoss(gefit), 500, 2, 9), _draw(TraceLoss(gefit), 500, 2, 9))


def test_past_the_end_the_trace_loops_or_is_clean_or_lost():
    gefit = fit(_bins([(10, []), (10, [10])]), 1.0)        # a clean second, then a lost one
    rng = np.random.default_rng(0)
    t = np.array([0.5, 1.5, 2.5, 3.5, 4.5])
    assert [TraceLoss(gefit, "loop").lost(x, rng) for x in t] == [False, True, False, True, False]
    assert [TraceLoss(gefit, "clean").lost(x, rng) for x in t] == [False, True, False, False, False]
    assert [TraceLoss(gefit, "lost").lost(x, rng) for x in t] == [False, True, True, True, True]


def test_a_silent_bin_is_an_outage_and_an_empty_one_holds_the_bin_before():
    bins = _bins([(10, [2]), (0, []), (0, []), (10, [])])
    bins[2].silence_s = 1.0
    f = fit(bins, 1.0)
    assert (f.p[1], f.r[1]) == (f.p[0], f.r[0])             # no frames and no silence: the bin before's
    assert (f.p[2], f.r[2], f.pi[2]) == (1.0, 0.0, 1.0)     # inside a silence: everything lost
    assert (f.p[3], f.r[3]) == (0.0, 1.0)


# ---- the scenario and the simulator ------------------------------------------------------------------------------

def _write(tmp_path, name: str, spec) -> Path:
    path = tmp_path / name
    write_trace(path, LinkTrace(1.0, {(1, 1): _bins(spec)}))
    return path


def _simulate(capsys, *extra) -> dict:
    import json

    assert main(["simulate", "--scheme", "tucf", "--runs", "20", "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)["results"]["tucf"]


def test_a_clean_trace_changes_no_number_and_a_lost_one_loses_every_command(tmp_path, capsys):
    clean, lost = _write(tmp_path, "clean.trace", [(100, [])]), tmp_path / "lost.trace"
    write_trace(lost, LinkTrace(1.0, {(1, 1): [Bin(t_s=0.0, silence_s=1.0)]}))     # an outage: nothing gets through
    base = _simulate(capsys, "--engine", "event")
    assert _simulate(capsys, "--set", f"link.trace={clean}") == base         # auto falls back to the event engine
    gone = _simulate(capsys, "--set", f"link.trace={lost}")
    assert gone["loss_rate"] == 1.0 and gone["mse_mean"] > base["mse_mean"]


def test_the_trace_laid_end_to_end_over_the_runs(tmp_path):
    # Run r starts at trace time r N_TTI T: 0.099 s apart; a trace lost from 0.5 s on loses runs 6 on whole.
    from gsrc_mav.sim.simulator import run_scheme

    path = tmp_path / "half.trace"
    lost = Bin(t_s=0.5, expected=100, lost=100, runs=[100], cont=True)        # the run goes on: r = 0
    write_trace(path, LinkTrace(0.5, {(1, 1): [Bin(t_s=0.0, expected=100), lost]}))
    sc = load_scenario("paper", [f"link.trace={path}", "link.trace_end=clean"])
    runs = run_scheme(sc, "tucf", 12, 0)
    lost = [r.lost for r in runs]
    assert all(x < 99 for x in lost[:5]) and all(x == 99 for x in lost[6:10]) and lost[11] < 99


def test_the_array_engine_refuses_a_trace_in_one_line(tmp_path, capsys):
    path = _write(tmp_path, "c.trace", [(100, [])])
    assert main(["simulate", "--scheme", "tucf", "--runs", "2", "--engine", "array", "--set",
                 f"link.trace={path}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "link.trace is replayed by the event engine only" in err


@pytest.mark.parametrize("over,message", [
    (["link.trace=/nonexistent.trace"], "link.trace: cannot read /nonexistent.trace"),
    (["link.trace_end=loop"], "link.trace_end: needs link.trace"),
    (["link.trace_source=[1, 1]"], "link.trace_source: needs link.trace"),
    (["link.trace_source=[1]"], "link.trace_source: expected 2 values, got 1"),
    (["link.trace_end=forever"], "link.trace_end: 'forever' is not one of loop, clean, lost"),
])
def test_bad_trace_fields_are_refused_naming_the_field(over, message):
    with pytest.raises(ScenarioError) as e:
        load_scenario("paper", over)
    assert str(e.value).startswith(message)


def test_the_source_is_picked_or_refused(tmp_path):
    path = tmp_path / "two.trace"
    write_trace(path, LinkTrace(1.0, {(1, 1): _bins([(100, [])]), (255, 190): _bins([(10, [])])}))
    sc = load_scenario("paper", [f"link.trace={path}", "link.trace_source=[255, 190]"])
    assert sc.link.trace_source == (255, 190)
    with pytest.raises(ScenarioError, match=r"link.trace_source: the trace holds no source \[2, 1\] \(it holds "
                                            r"\[1, 1\], \[255, 190\]\)"):
        load_scenario("paper", [f"link.trace={path}", "link.trace_source=[2, 1]"])
