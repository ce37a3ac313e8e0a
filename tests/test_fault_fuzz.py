"""A short fuzz suite on the real sockets (sim/chaos.py; `edgepose bench chaos --minutes N` runs it at scale):
a few hundred random and mutated messages, fixed seeds, into the real backend's frame socket, a real sensor
feedback socket and the real fleet's sensor and operator sockets. Nothing may crash or hang, every message
must be counted, and each part must still do its job with valid input afterwards."""
from edgepose.sim import chaos

COUNT = 300


def test_backend_counts_every_fuzzed_frame_and_still_fuses():
    counts = chaos.fuzz_backend(COUNT, seed=1)
    assert counts["alive"] == 1 and counts["received"] == COUNT
    assert 0 < counts["malformed"] <= COUNT  # mutations that still decode go on to sync (or are mistimed)
    assert counts["skeletons"] > 0


def test_sensor_feedback_socket_counts_every_fuzzed_message():
    counts = chaos.fuzz_feedback(COUNT, seed=2)
    assert counts["counted"] == COUNT
    assert counts["malformed"] > 0 and counts["received"] > 0


def test_fleet_counts_every_fuzzed_message_and_answers_every_request():
    counts = chaos.fuzz_fleet(COUNT, seed=3)
    assert counts["alive"] == 1
    assert counts["handled"] + counts["dropped"] == COUNT and counts["dropped"] > 0
    assert counts["admin_answered"] == COUNT
    assert counts["state_files"] <= 1  # only cam1, which an operator request named


def test_mutator_is_deterministic_for_a_seed():
    seeds = [b"\x0a\x04cam1\x10\x01", b"\x12\x00"]

    def run(seed):
        mutate = chaos.Mutator(seeds, seed)
        return [mutate() for _ in range(50)]

    assert run(5) == run(5) and run(5) != run(6)
