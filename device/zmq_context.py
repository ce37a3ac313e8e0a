"""A ZeroMQ context that closes its own sockets before it terminates, on every pyzmq the board may run.

`Context.term()` waits until every socket of the context is closed: a context that the garbage collector
finalises while one of its sockets is still open (a socket in a reference cycle, an exception before the
owner's `close()`) blocks in `term()` for ever. pyzmq 17 (Debian 10's) adds a worse trap: its `destroy()`
closes the sockets' libzmq handles but leaves their Python objects holding them, and each of those closes
its (freed, often reused) handle again when it is collected: that closes some other, live socket, which
then reports ENOTSUP. `ClosingContext.close()` closes every socket made from it that is still open through
its Python object (LINGER 0, so nothing waits), then terminates the context; the garbage collector does the
same. Owners still close their sockets themselves first, with the linger they chose.
"""
import threading

import zmq


class ClosingContext(zmq.Context):
    """A `zmq.Context` that holds the sockets made from it until they are closed; `close()` closes the open
    ones, then terms. The hold is strong on purpose: the garbage collector clears weak references before it
    runs finalisers, so only a strong one lets `__del__` close the sockets before `term()`."""

    # pyzmq's Context takes unknown attribute names for socket options: attributes must be declared here.
    _open = None
    _open_lock = None

    def __init__(self, io_threads: int = 1):
        super().__init__(io_threads=io_threads)
        self._open = set()
        self._open_lock = threading.Lock()

    def socket(self, socket_type: int, **kwargs) -> zmq.Socket:
        sock = super().socket(socket_type, **kwargs)
        with self._open_lock:
            self._open = {held for held in self._open if not held.closed}
            self._open.add(sock)
        return sock

    def close(self) -> None:
        """Close the sockets still open (LINGER 0), then terminate the context; a second call does nothing."""
        if self.closed:
            return
        with self._open_lock:
            still_open, self._open = [sock for sock in self._open if not sock.closed], set()
        for sock in still_open:
            sock.close(0)
        self.term()

    def __del__(self) -> None:
        # Collected with sockets still open (they reference the context, so they are garbage too): close
        # them first instead of blocking in term().
        if self._open is not None and not self.closed:
            self.close()
