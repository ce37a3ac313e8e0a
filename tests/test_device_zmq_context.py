"""ClosingContext on the real pyzmq (17.1.2 in the board job): closing it closes its open sockets through their
Python objects, so a socket object collected later cannot close someone else's socket, and a context the
garbage collector finds in a cycle with an open socket terminates instead of blocking."""
import gc
import threading

import zmq
from edgepose.device.zmq_context import ClosingContext


def test_close_closes_the_open_sockets_and_a_late_collected_one_closes_nothing_else():
    for _ in range(20):  # freed socket memory is reused often, not always: many rounds
        old = ClosingContext()
        left_open = old.socket(zmq.ROUTER)
        old.close()
        assert left_open.closed and old.closed
        fresh = ClosingContext()
        live = [fresh.socket(zmq.DEALER) for _ in range(4)]
        del left_open
        gc.collect()
        assert not any(sock.closed for sock in live)
        fresh.close()
        assert all(sock.closed for sock in live)


def test_close_twice_and_after_the_owner_closed_its_sockets():
    context = ClosingContext()
    sock = context.socket(zmq.PAIR)
    sock.close(0)
    context.close()
    context.close()
    assert context.closed


class _Owner:
    """A socket owner in a reference cycle (as a HealingSocket and its owner's `make` closure are)."""

    def __init__(self):
        self.me = self
        self.context = ClosingContext()
        self.sock = self.context.socket(zmq.PUSH)
        self.sock.connect("tcp://127.0.0.1:1")


def test_a_context_collected_with_an_open_socket_terminates():
    _Owner()  # now garbage, kept only by its own cycle
    collector = threading.Thread(target=gc.collect, daemon=True)
    collector.start()
    collector.join(60)  # zmq.Context would block in term() for ever here
    assert not collector.is_alive(), "the garbage collector is stuck terminating a context with an open socket"
