"""The ``--serve-log`` replay server (CONTRACTS §7): a recorded log sent as a tracker would.

``ReplayServer(log, devices, port=P, rate_x=N).serve() -> summary`` listens on
``host:port`` (port 0: the OS chooses; :attr:`ReplayServer.port` is the one bound), waits
for one client, and for each row r of the log, at the log's time ``(t_r − t_0) / rate_x``
after the first row went out: one TRANSFORM per sensor with a sample (translation = the
sensor position; z column = its 5-DoF axis, or an all-zero 3×3 block when the log has
none, see :mod:`.protocol`), then the STRING ``Encoders`` ``t,l1,…,lN``; every message of
row r carries the OpenIGTLink timestamp t_r (shifted by −t_0 when t_0 < 0: the header's
timestamp is unsigned). After the last row: the STRING ``EndOfLog``, then it hangs up in
order (FIN, then reading what the client sends back until it closes, at most ``linger_s``),
so a client still working through its backlog reads every row.

Like a tracker, the server keeps its clock when the client drops: it waits for a client
again (at most ``accept_timeout_s``, None = until stopped) and then goes on with the row
whose time has come; the rows whose time passed meanwhile are lost, as a tracker's samples
are. ``outages`` = ``{r: n}`` (testing and demos of the reconnect): before row r the server
closes the connection itself, drops rows r … r+n−1 and waits for the client to reconnect;
the clock is then re-based so the row r+n goes out at once — an outage whose length in rows
does not depend on the machine's speed.

Messages the client sends back (``NeedleTip…``) are read and counted per device
(``received``); they are not needed by the replay.
"""

from __future__ import annotations

import socket
import threading
import time
from collections import Counter

import numpy as np

from ..estimation.data import InsertionLog
from . import protocol


class ReplayServer:
    def __init__(self, log: InsertionLog, devices: list[str], *, host: str = "127.0.0.1", port: int = 0,
                 rate_x: float = 1.0, outages: dict | None = None, accept_timeout_s: float | None = None,
                 linger_s: float = 10.0, stop: threading.Event | None = None, say=None):
        self.log = log
        self.devices = list(devices)
        self.rate_x = float(rate_x)
        self.outages = dict(outages or {})
        self.accept_timeout_s = accept_timeout_s
        self.linger_s = linger_s
        self.stop = stop if stop is not None else threading.Event()
        self.say = say or (lambda text: None)
        self.listener = socket.create_server((host, int(port)))
        self.listener.settimeout(0.2)
        self.host, self.port = self.listener.getsockname()[:2]
        self.received: Counter = Counter()
        self.rows_sent = 0
        self.connections = 0
        self._decoder = None
        self.ts_shift = -min(float(log.t[0]), 0.0)
        self.payloads = [self._row_bytes(r) for r in range(len(log))]

    def _row_bytes(self, r: int) -> bytes:
        log, ts = self.log, float(self.log.t[r]) + self.ts_shift
        out = bytearray()
        for i, dev in enumerate(self.devices):
            if not log.valid[r, i]:
                continue
            axis = None if log.directions is None else log.directions[r, i]
            out += protocol.transform_message(dev, protocol.sensor_matrix(log.sensors[r, i], axis), ts).pack()
        out += protocol.string_message(protocol.ENCODERS,
                                       protocol.format_encoders(log.t[r], log.lengths[r]), ts).pack()
        return bytes(out)

    # ------------------------------------------------------------------ sockets
    def _accept(self) -> socket.socket | None:
        start = time.monotonic()
        while not self.stop.is_set():
            if self.accept_timeout_s is not None and time.monotonic() - start > self.accept_timeout_s:
                return None
            try:
                conn, addr = self.listener.accept()
            except socket.timeout:
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(0.0)
            self.connections += 1
            self._decoder = protocol.MessageDecoder()
            self.say(f"client {addr[0]}:{addr[1]} connected")
            return conn
        return None

    def _drain(self, conn: socket.socket) -> bool:
        """Read what the client sent (non-blocking); False when it closed the connection."""
        while True:
            try:
                data = conn.recv(65536)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                return False
            if not data:
                return False
            try:
                for device, _t, _m, _ts in self._decoder.feed(data):
                    self.received[device] += 1
            except protocol.MalformedMessage:
                return False

    def _hang_up(self, conn: socket.socket) -> None:
        """Close orderly: FIN after the data already sent, then read until the client closes
        (at most ``linger_s``). A plain ``close`` with the client's replies unread would send
        a reset, and the client's kernel would discard rows it had not read yet."""
        try:
            conn.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        deadline = time.monotonic() + self.linger_s
        while time.monotonic() < deadline and self._drain(conn):
            time.sleep(0.005)
        conn.close()

    def _send(self, conn: socket.socket, data: bytes) -> bool:
        try:
            conn.settimeout(5.0)
            conn.sendall(data)
            conn.settimeout(0.0)
            return True
        except OSError:
            return False

    # ------------------------------------------------------------------ the replay
    def serve(self) -> dict:
        """Replay the log to the clients; the summary (``rows_sent``, ``rows_lost``,
        ``connections``, ``received``, ``end``)."""
        t = np.asarray(self.log.t, dtype=float)
        T = len(t)
        lost = 0
        end = "stopped"
        conn = self._accept()
        try:
            if conn is None:
                return self._summary(lost, "no client" if not self.stop.is_set() else end)
            t_origin = time.monotonic()
            r = 0
            while r < T and not self.stop.is_set():
                if r in self.outages:
                    n = int(self.outages.pop(r))
                    self._hang_up(conn)
                    lost += min(n, T - r)
                    r += n
                    conn = self._accept()
                    if conn is None or r >= T:
                        break
                    t_origin = time.monotonic() - (t[r] - t[0]) / self.rate_x
                    continue
                due = t_origin + (t[r] - t[0]) / self.rate_x
                wait = due - time.monotonic()
                if wait > 0 and self.stop.wait(wait):
                    break
                alive = self._drain(conn) and self._send(conn, self.payloads[r])
                if not alive:  # the client went away: the tracker's clock runs on
                    conn.close()
                    self.say("client disconnected; waiting for it to come back")
                    conn = self._accept()
                    if conn is None:
                        break
                    now = time.monotonic()
                    while r < T and t_origin + (t[r] - t[0]) / self.rate_x < now:
                        r += 1
                        lost += 1
                    continue
                self.rows_sent += 1
                r += 1
            if conn is not None and r >= T and not self.stop.is_set():
                if self._send(conn, protocol.string_message(protocol.END_OF_LOG, "end", float(t[-1]) +
                                                            self.ts_shift).pack()):
                    end = protocol.END_OF_LOG
                    self._hang_up(conn)
                    conn = None
            return self._summary(lost, end)
        finally:
            if conn is not None:
                conn.close()
            self.listener.close()

    def _summary(self, lost: int, end: str) -> dict:
        return {"end": end, "rows": len(self.log), "rows_sent": self.rows_sent, "rows_lost": lost,
                "connections": self.connections, "received": dict(self.received)}
