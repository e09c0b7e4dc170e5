"""The vehicle's offboard receiver: the earliest copy of a frame wins, and its memory of frames stays bounded."""

from gsrc_mav.model.receiver import SEEN_WINDOW, Receiver
from gsrc_mav.model.scenario import load_scenario


def _offboard():
    sc = load_scenario("paper")
    return Receiver(sc, sc.scheme("tucf"), (80.0, 80.0, 20.0))


def test_a_repeated_copy_of_a_frame_is_dropped_and_counted():
    ob = _offboard()
    key = (255, 190, 7, 0, (1.0, 0.0, 0.0))
    assert ob.setpoint((1.0, 0.0, 0.0), 0.0, 1e-4, key=key)
    assert not ob.setpoint((1.0, 0.0, 0.0), 0.0, 2e-4, key=key)
    assert (ob.accepted, ob.duplicates) == (1, 1)


def test_frame_memory_is_bounded_and_an_identity_may_recur_after_the_sequence_number_wraps():
    ob = _offboard()
    # MAVProxy stamps every setpoint time_boot_ms = 0: the same velocity from the same source differs only by the
    # 8-bit sequence number, which wraps after 256 frames.
    for n in range(3 * 256):
        assert ob.setpoint((1.0, 0.0, 0.0), 0.0, 1e-6 * n, key=(255, 190, n % 256, 0, (1.0, 0.0, 0.0)))
    assert len(ob._seen) == SEEN_WINDOW
    assert (ob.accepted, ob.duplicates) == (3 * 256, 0)
