"""The flags every process shares (``--seed``, ``--epoch``, ``--signing-key``) are refused alike by each: exit code 2
and one line on stderr that differs only in the command's name. Nothing is started."""

from __future__ import annotations

import pytest

from gsrc_mav.cli.main import main

# command -> the least argv it parses with
SEEDED = {"bs": ["bs"], "proxy": ["proxy", "--scheme", "tucf"], "up": ["up"], "train": ["train", "--out", "x.pt"],
          "simulate": ["simulate"], "channel": ["channel"], "reproduce": ["reproduce", "--out", "x"]}
EPOCHED = {"bs": ["bs"], "vehicle": ["vehicle"], "proxy": ["proxy", "--scheme", "tucf"]}
SIGNED = {"bs": ["bs"], "vehicle": ["vehicle"], "proxy": ["proxy", "--scheme", "tucf", "--egress-queue", "latest"]}


def _refusal(argv, capsys) -> str:
    """The one line ``main(argv)`` refuses ``argv`` with, less the ``gsrc-mav COMMAND`` in front."""
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    out, err = capsys.readouterr()
    assert rc == 2 and out == "", (rc, out)
    assert len(err.splitlines()) == 1, err
    prefix = f"gsrc-mav {argv[0]}: error: "
    assert err.startswith(prefix), err
    return err[len(prefix):]


@pytest.mark.parametrize("value", ["-1", "1.5", "x", ""])
def test_a_bad_seed_is_refused_alike_by_every_command(value, capsys):
    lines = {cmd: _refusal(argv + ["--seed", value], capsys) for cmd, argv in SEEDED.items()}
    assert set(lines.values()) == {f"argument --seed: expected a non-negative integer seed, got {value!r} "
                                   f"(see --help)\n"}, lines


@pytest.mark.parametrize("value", ["1e7", "1.7e12", "-5", "nan", "inf"])
def test_an_epoch_not_in_unix_seconds_is_refused_alike(value, capsys):
    lines = {cmd: _refusal(argv + ["--epoch", value], capsys) for cmd, argv in EPOCHED.items()}
    assert len(set(lines.values())) == 1 and "argument --epoch: expected " in lines["bs"], lines


def test_an_empty_signing_key_is_refused_not_ignored(capsys):
    # An empty path read as "no key" would leave a vehicle accepting unsigned commands.
    lines = {cmd: _refusal(argv + ["--signing-key", ""], capsys) for cmd, argv in SIGNED.items()}
    assert set(lines.values()) == {"--signing-key: expected a file name, got ''\n"}, lines


def test_an_unreadable_signing_key_is_one_line_naming_the_flag(tmp_path, capsys):
    missing = str(tmp_path / "nosuch.key")
    lines = {cmd: _refusal(argv + ["--signing-key", missing], capsys) for cmd, argv in SIGNED.items()}
    assert set(lines.values()) == {f"--signing-key: cannot read signing key {missing}: No such file or directory\n"}


@pytest.mark.parametrize("argv,flag,what", [
    (["proxy", "--scheme", "tucf"], "--max-inflight", "a positive integer"),
    (["proxy", "--scheme", "tucf"], "--stop-after", "a positive integer"),
    (["train", "--out", "x.pt"], "--eval-runs", "a non-negative integer"),
])
@pytest.mark.parametrize("value", ["-1", "2.5", "x"])
def test_a_count_flag_out_of_range_is_refused_by_its_parser(argv, flag, what, value, capsys):
    assert _refusal(argv + [flag, value], capsys) == f"argument {flag}: expected {what}, got {value!r} (see --help)\n"


def test_zero_is_a_count_only_where_the_flag_says_so(capsys):
    assert _refusal(["proxy", "--scheme", "tucf", "--max-inflight", "0"], capsys).startswith("argument --max-inflight")


def test_the_vehicles_queue_choices_are_the_registered_queues(monkeypatch, capsys):
    # --queue offers every receiver queue a scenario may name, a registered one too; others are refused.
    from gsrc_mav.cli.main import build_parser
    from gsrc_mav.model import queues

    monkeypatch.setitem(queues.QUEUES, "test-hold", queues.QUEUES["hold"])
    assert build_parser("vehicle").parse_args(["vehicle", "--queue", "test-hold"]).queue == "test-hold"
    refusal = _refusal(["vehicle", "--queue", "fifo"], capsys)
    assert refusal.startswith("argument --queue: invalid choice: 'fifo'") and "test-hold" in refusal
