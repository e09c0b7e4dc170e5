"""MAVLink 2 signing (issue 5 item 5, issue 6 item 5): the key file, signed frames crossing the proxy unchanged and
once, and a vehicle that requires signed commands: unsigned and wrongly signed ones are rejected and counted, a third
process on loopback cannot fly it, and the key never lands in its output."""

from __future__ import annotations

import hashlib
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emulator import frames as fr
from gsrc_mav.mavlink.frames import cc_message
from gsrc_mav.mavlink.signing import Signing, SigningKeyError, load_key

from .conftest import PERFECT
from .test_proxy_sockets import running_proxy

KEY = bytes.fromhex("6773726d61762d746573742d6b65792d2d2d2d2d2d2d2d2d2d2d2d2d2d2d2d01")
OTHER = bytes(32)
ROOT = Path(__file__).resolve().parent.parent


def test_key_file_takes_raw_bytes_hex_or_a_mavproxy_passphrase(tmp_path):
    raw, hexf, phrase, empty = (tmp_path / n for n in ("raw", "hex", "phrase", "empty"))
    raw.write_bytes(KEY)
    hexf.write_text(KEY.hex() + "\n")
    phrase.write_text("correct horse\n")
    empty.write_text("\n")
    assert load_key(raw) == KEY and load_key(hexf) == KEY
    # MAVProxy's "signing setup PASSPHRASE" keys with SHA-256 of the passphrase.
    assert load_key(phrase) == hashlib.sha256(b"correct horse").digest()
    with pytest.raises(SigningKeyError) as e:
        load_key(empty)
    assert "passphrase" in str(e.value)
    with pytest.raises(SigningKeyError) as e:
        load_key(tmp_path / "missing")
    assert "cannot read" in str(e.value)
    assert KEY.hex() not in repr(Signing(KEY))


def _signed_mav(key: bytes, link_id: int = 0):
    mav = fr.dialect.MAVLink(None, srcSystem=255, srcComponent=190)
    Signing(key, link_id).attach(mav)
    return mav


def test_signed_command_crosses_the_proxy_byte_for_byte_once_though_repeated_and_a_replay_fails(tmp_path):
    # B = 100 kHz: t_CC ~ 450 µs > 2 T_rep, so all K_max = 3 repetitions go out and are decoded; one is released.
    with running_proxy(tmp_path, ["channel.bandwidth_hz=1.0e5", "channel.power_dbm=40"], scheme="gsrc",
                       radio_status_hz=0) as h:
        mav = _signed_mav(KEY)
        sent = cc_message((3.0, 2.0, 0.0), h.clock.boot_ms(h.clock.now())).pack(mav)
        h.to_proxy(sent)
        first = h.vehicle_recv()
        second = h.vehicle_recv(timeout=0.3)
        lines = h.trace_lines()
    assert sent[2] & 0x01 and len(sent) == 10 + 53 + 2 + 13       # IFLAG_SIGNED, a 13-byte signature
    assert first is not None and first[0] == sent and second is None
    assert len(lines) == 1 and lines[0]["transmissions"] == 3
    assert sum(r["decoded"] for r in lines[0]["repetitions"]) == 3
    vehicle = fr.dialect.MAVLink(None)
    Signing(KEY).attach(vehicle)
    vehicle.robust_parsing = True
    assert vehicle.parse_buffer(first[0])[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    replay = vehicle.parse_buffer(first[0])[0]        # the same timestamp again: what a second copy would meet
    assert replay.get_type() == "BAD_DATA" and replay.reason == "Invalid signature"
    assert vehicle.signing.goodsig_count == 1 and vehicle.signing.badsig_count == 1


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(60)
def test_vehicle_requiring_signatures_obeys_the_signed_gcs_through_the_proxy_and_ignores_everyone_else(tmp_path):
    from importlib.util import module_from_spec, spec_from_file_location

    spec = spec_from_file_location("fly_with_mavsdk", ROOT / "examples" / "fly_with_mavsdk.py")
    ex = module_from_spec(spec)
    spec.loader.exec_module(ex)
    key_file = tmp_path / "key.txt"
    key_file.write_text("gsrc-mav signing test passphrase\n")
    key = load_key(key_file)
    out = tmp_path / "run"
    with ex.stack(out, autopilot="ardupilot", scenario="realistic", vehicle_args=("--signing-key", str(key_file)),
                  proxy_args=tuple(f"--set={o}" for o in PERFECT)) as (gcs, veh, _proxy):
        veh_port = int(veh.args[veh.args.index("--listen") + 1].rsplit(":", 1)[1])
        host, port = gcs.split(":")
        good = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # a third process, straight to the vehicle
        good.settimeout(0.2)
        try:
            mav = _signed_mav(key)
            bad = _signed_mav(OTHER, link_id=3)
            plain = fr.dialect.MAVLink(None, srcSystem=255, srcComponent=190)

            def send(sock, msg_mav, msg, dest):
                sock.sendto(msg.pack(msg_mav), dest)

            d = fr.dialect
            hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
            send(good, mav, hb, (host, int(port)))
            heartbeat = None
            rx = d.MAVLink(None)
            Signing(key).attach(rx)
            end = time.time() + 10
            while heartbeat is None and time.time() < end:
                try:
                    data = good.recv(65535)
                except TimeoutError:
                    send(good, mav, hb, (host, int(port)))
                    continue
                heartbeat = next((m for m in rx.parse_buffer(data) or [] if m.get_type() == "HEARTBEAT"), None)
            assert heartbeat is not None and rx.signing.goodsig_count >= 1    # the vehicle signs its telemetry
            for cmd in (d.MAVLink_command_long_message(1, 1, d.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0),
                        d.MAVLink_command_long_message(1, 1, d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0,
                                                       0)):
                send(good, mav, cmd, (host, int(port)))
                time.sleep(0.1)
            t0 = time.time()
            for _ in range(10):
                boot = int((time.time() - t0) * 1000) + 1
                send(good, mav, cc_message((2.0, 0.0, 0.0), boot), (host, int(port)))
                # Unsigned and wrongly signed setpoints and a disarm, straight at the vehicle's port.
                send(intruder, plain, cc_message((0.0, -9.0, 0.0), boot), ("127.0.0.1", veh_port))
                send(intruder, bad, cc_message((0.0, 9.0, 0.0), boot), ("127.0.0.1", veh_port))
                time.sleep(0.05)
            send(intruder, plain, d.MAVLink_command_long_message(1, 1, d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0,
                                                                 0, 0, 0, 0, 0), ("127.0.0.1", veh_port))
            time.sleep(0.3)
        finally:
            good.close()
            intruder.close()
    vehicle = json.loads((out / "vehicle.json").read_text())
    proxy = json.loads((out / "proxy.json").read_text())
    assert proxy["cc_received"] == proxy["cc_delivered"] == 10
    assert vehicle["armed"] is True and vehicle["mode"] == "GUIDED"     # the unsigned disarm did nothing
    assert vehicle["setpoints_received"] == vehicle["setpoints_accepted"] == 10     # only the signed ones
    assert vehicle["cc_rejected_unsigned"] == 10 and vehicle["cc_rejected_bad_signature"] == 10
    assert vehicle["rejected_unsigned"] == 11 and vehicle["signed_accepted"] >= 13
    track = [json.loads(line) for line in (out / "track.jsonl").read_text().splitlines()]
    assert all(r["v"][1] == 0.0 for r in track if "v" in r)          # never flew east or west
    assert max(r["p"][0] for r in track if "p" in r) > 80.0             # flew north on the signed setpoints
    # The key is nowhere in the run directory (raw, hex, or the passphrase).
    for f in out.iterdir():
        blob = f.read_bytes()
        assert key not in blob and key.hex().encode() not in blob and b"passphrase" not in blob, f.name


def test_vehicle_signing_key_errors_are_one_line_exit_2(tmp_path):
    empty = tmp_path / "empty"
    empty.write_text("")
    res = subprocess.run([sys.executable, "-m", "gsrc_mav", "vehicle", "--signing-key", str(empty)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "--signing-key" in res.stderr
    res = subprocess.run([sys.executable, "-m", "gsrc_mav", "proxy", "--scheme", "tucf", "--signing-key",
                          str(empty)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "--egress-queue" in res.stderr
