"""The radio in the proxy over loopback sockets (docs/radio.md): every frame offered to it is accounted for.

Count-based, no wall-clock assertion: a fake GCS and a fake vehicle each send a burst through ``sik-lossy`` (real
time, time_scale 1), more than its 1850 B air queue holds, and the test waits until the radio has nothing pending.
"""

from __future__ import annotations

from emulator import frames as fr
from tests.test_proxy_sockets import running_proxy, wait_until

RADIO_STATUS = fr.MSG_ID["RADIO_STATUS"]
N_GCS, N_VEHICLE = 60, 40


def settled(a: dict) -> int:
    """Frames of one direction with an outcome: delivered, dropped at either buffer, or lost on the air."""
    return a["delivered"] + a["dropped_full"] + a["dropped_out"] + sum(a["lost"].values())


def drain(sock, n_expected_max: int) -> list[bytes]:
    got = []
    sock.settimeout(0.5)
    try:
        while len(got) < 10 * n_expected_max:
            got.append(sock.recvfrom(65535)[0])
    except TimeoutError:
        pass
    return got


def test_sik_lossy_counts_add_up_through_the_proxy(tmp_path):
    overrides = ["emulation.time_scale=1", "radio.preset=sik-lossy", "radio.gcs.gemodel=[0.05, 0.3, 1.0, 0.0]"]
    with running_proxy(tmp_path, overrides, radio_status_hz=0) as h:
        gcs_mav, veh_mav = h.gcs_mav, h.veh_mav
        for j in range(N_GCS):
            msg = gcs_mav.heartbeat_encode(6, 8, 0, j, 4) if j % 10 == 0 else gcs_mav.statustext_encode(6, b"x" * 40)
            h.to_proxy(msg.pack(gcs_mav))
            gcs_mav.seq = (gcs_mav.seq + 1) % 256
        veh_addr = h.proxy.vehicle.local_address
        for j in range(N_VEHICLE):
            msg = veh_mav.attitude_encode(j, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
            h.vehicle.sendto(msg.pack(veh_mav), veh_addr)
            veh_mav.seq = (veh_mav.seq + 1) % 256
        air = h.proxy.link.air.link
        assert wait_until(lambda: all(a["offered"] for a in air.accounts().values())
                          and air.accounts()["gcs"]["offered"] == N_GCS
                          and air.accounts()["vehicle"]["offered"] == N_VEHICLE
                          and all(a["pending"] == 0 for a in air.accounts().values()))
        at_vehicle = [d for d in drain(h.vehicle, N_GCS) if fr.single(d) != RADIO_STATUS]
        at_gcs = drain(h.gcs, N_VEHICLE)
        summary = h.proxy.summary()
    radio = summary["radio"]
    for side, n in (("gcs", N_GCS), ("vehicle", N_VEHICLE)):
        a = radio[side]
        assert a["offered"] == n
        assert a["offered"] == settled(a) + a["pending"]
        assert a["malformed"] == 0
    assert radio["gcs"]["dropped_full"] > 0                 # 60 frames of ~52 B > 1850 B at once
    assert len(at_vehicle) == radio["gcs"]["delivered"] == summary["frames_gcs_to_vehicle"]
    status = [d for d in at_gcs if fr.single(d) == RADIO_STATUS]
    assert len(at_gcs) - len(status) == radio["vehicle"]["delivered"] == summary["frames_vehicle_to_gcs"]
    # SiK's RADIO_STATUS as each HEARTBEAT from the GCS enters its radio: to the GCS, from system 51, component 68
    assert len(status) == radio["gcs"]["radio_status_sent"] == N_GCS // 10
    assert {(d[5], d[6]) for d in status} == {(51, 68)}


def test_the_link_kind_is_chosen_when_the_proxy_is_built_and_the_clean_one_runs_no_radio_code():
    from emulator.airlink import AirLink
    from emulator.links import CleanLink
    from emulator.proxy import Proxy, ProxyConfig
    from gsrc_mav.model.scenario import load_scenario

    proxy = Proxy(ProxyConfig(scenario=load_scenario("paper"), scheme="tucf"))
    assert type(proxy.link) is CleanLink and not hasattr(proxy.link, "air")
    # no method replaced on an instance: what runs is what the class says
    for obj in (proxy, proxy.link):
        assert not {k for k, v in vars(obj).items() if callable(v) and k in dir(type(obj))}
    summary = proxy.summary()
    assert summary["radio"] is None and summary["link"] == "clean"
    radio = Proxy(ProxyConfig(scenario=load_scenario("paper", ["radio.preset=sik"]), scheme="tucf"))
    assert type(radio.link) is AirLink and radio.summary()["link"] == "radio"
    for obj in (radio, radio.link):
        assert not {k for k, v in vars(obj).items() if callable(v) and k in dir(type(obj))}
