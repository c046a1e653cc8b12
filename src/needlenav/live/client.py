"""The tracking client of ``needlenav track --connect`` (CONTRACTS §7): rows in, poses out.

``TrackingClient(estimator, devices, n_segments, host, port, …).run() -> summary dict``
connects to the tracker side (a PLUS-like OpenIGTLink server, or ``--serve-log``), reads
every message in order (:class:`~.protocol.MessageDecoder`), assembles rows
(:class:`~.rows.RowAssembler`), and for each row:

1. takes the row's values as the record will store them (:meth:`.Recorder.canonical`);
2. steps the on-line estimator (``estimation.online.make_online``): the same filter, sample
   for sample, as ``needlenav estimate``'s batch run;
3. sends back, in one ``sendall``, per segment i the TRANSFORM ``NeedleTip{i}ToTracker`` and
   the STRING ``NeedleTip{i}Status`` (roll, position SD, gap flag; :mod:`.protocol`);
4. measures the latency: from the arrival of the row's closing ``Encoders`` (the moment
   ``recv`` returned its bytes) to the return of that ``sendall`` — decoding, assembling,
   the filter step, packing and sending; ``time.perf_counter`` on this process's clock.

The connection dropping (the server closing, a reset, a send failing) is not an error: the
client reconnects with exponential back-off (``backoff_s[0]`` doubling up to
``backoff_s[1]``, reset after each successful connection) until it is stopped, the stream
ends, or ``give_up_s`` passes without a connection (None: never give up — the command
line's setting, ended by Ctrl-C). The estimator keeps its state across the outage, and the
first row after a reconnect is flagged (``gap`` = 1 in est.csv and in the status STRING;
``gaps`` in the summary, with the times before and after). A row still open when the
connection dropped is discarded (``incomplete_rows``).

Stopping: ``EndOfLog`` (``end = "EndOfLog"``), ``stop`` (a :class:`threading.Event`, set by
another thread) or ``KeyboardInterrupt`` in the thread running :meth:`run` (``end =
"interrupted"``) — in every case :meth:`run` returns the summary normally, so the caller
writes a complete record. A row the estimator refuses (BadInputError from its row checks)
is skipped and counted (``rejected_rows``), never raised: a live stream goes on.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from ..errors import BadInputError
from . import protocol
from .recorder import Recorder
from .rows import END, Row, RowAssembler

RECV_TIMEOUT_S = 0.2  # how often a blocked read looks at the stop flag


def latency_summary(latency_s: list[float]) -> dict:
    """``{"n", "median", "p99", "max"}`` of latencies in ms (None without samples)."""
    if not latency_s:
        return {"n": 0, "median": None, "p99": None, "max": None}
    a = np.asarray(latency_s) * 1e3
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def warm_up(params, name: str, seed: int) -> None:
    """Step a throwaway estimator of the same filter on two synthetic rows (the sensors at
    their offsets, the needle 1 mm in), so that the first real row does not pay for loading
    the compiled kernels (≈0.5 s measured on the first step of the four-segment EKF). The
    estimator that tracks is a fresh one: warming changes no result."""
    from ..estimation.online import make_online

    n = params.n_segments
    est = make_online(params, name, seed)
    M = np.linalg.inv(np.asarray(params.insertion_frame, dtype=float))
    for t, depth in ((0.0, 0.0), (0.1, 1.0)):
        p_ins = np.asarray(params.sensor_offsets_mm, dtype=float) + [depth, 0.0, 0.0]
        sensors = p_ins @ M[:3, :3].T + M[:3, 3]
        try:
            est.step(t, np.full(n, depth), sensors)
        except BadInputError:  # a filter that refuses this made-up row: no warm-up, no harm
            return


class TrackingClient:
    """See the module docstring. ``devices``: the N sensor device names (segment order);
    ``recorder``: a :class:`Recorder` (always kept: it is also what the summary counts);
    ``say``: a callable for one-line status messages (default: silent)."""

    def __init__(self, estimator, devices: list[str], n_segments: int, host: str, port: int, *,
                 recorder: Recorder | None = None, backoff_s: tuple[float, float] = (0.05, 2.0),
                 give_up_s: float | None = None, connect_timeout_s: float = 2.0,
                 stop: threading.Event | None = None, say=None):
        self.est = estimator
        self.n = n_segments
        self.host, self.port = host, int(port)
        self.recorder = recorder if recorder is not None else Recorder(n_segments)
        self.assembler = RowAssembler(devices, n_segments)
        self.backoff_s = backoff_s
        self.give_up_s = give_up_s
        self.connect_timeout_s = connect_timeout_s
        self.stop = stop if stop is not None else threading.Event()
        self.say = say or (lambda text: None)
        self.tip_devices = [protocol.tip_device(i + 1) for i in range(n_segments)]
        self.status_devices = [protocol.tip_status_device(i + 1) for i in range(n_segments)]
        self.latency_s: list[float] = []  # per answered row: arrival -> departure
        self.departure_s: list[float] = []  # per answered row: perf_counter at departure
        self.connections = 0
        self.gaps: list[dict] = []
        self.rejected = 0
        self._gap_pending = False
        self._warned: set[str] = set()
        self.end = None

    # ------------------------------------------------------------------ connection
    def _connect(self) -> socket.socket | None:
        delay, start = self.backoff_s[0], time.monotonic()
        while not self.stop.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
            except OSError:
                if self.give_up_s is not None and time.monotonic() - start > self.give_up_s:
                    self.end = "gave up"
                    return None
                self.stop.wait(delay)
                delay = min(2 * delay, self.backoff_s[1])
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small replies, at once
            sock.settimeout(RECV_TIMEOUT_S)
            return sock
        return None

    def run(self) -> dict:
        """Track until the stream ends, ``stop`` is set or Ctrl-C; the summary dict."""
        try:
            while not self.stop.is_set():
                sock = self._connect()
                if sock is None:
                    break
                if self.connections:
                    self._gap_pending = True
                    self.gaps[-1]["reconnected_after_s"] = time.monotonic() - self.gaps[-1].pop("_lost")
                    self.say(f"reconnected to {self.host}:{self.port}")
                else:
                    self.say(f"connected to {self.host}:{self.port}")
                self.connections += 1
                try:
                    ended = self._read(sock)
                finally:
                    sock.close()
                if ended:
                    self.end = protocol.END_OF_LOG
                    break
                if self.stop.is_set():
                    break
                self.assembler.disconnected()
                t_before = self.recorder.rows[-1][0] if len(self.recorder) else None
                self.gaps.append({"last_t_before": t_before, "first_t_after": None, "_lost": time.monotonic()})
                self.say(f"connection to {self.host}:{self.port} lost; reconnecting")
        except KeyboardInterrupt:
            self.end = "interrupted"
        if self.end is None:
            self.end = "stopped"
        for g in self.gaps:
            g.pop("_lost", None)
        return self.summary()

    def _read(self, sock: socket.socket) -> bool:
        """Read one connection until it drops (False) or ``EndOfLog`` arrives (True)."""
        decoder = protocol.MessageDecoder()
        while not self.stop.is_set():
            try:
                data = sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                return False
            arrival = time.perf_counter()
            if not data:
                return False
            try:
                messages = decoder.feed(data)
            except protocol.MalformedMessage as exc:  # the stream is out of step: start again
                self.say(f"dropping the connection: {exc}")
                return False
            for device, mtype, msg, ts in messages:
                res = self.assembler.message(device, mtype, msg, ts, arrival)
                if res is END:
                    return True
                if isinstance(res, Row):
                    if not self._row(res, sock):
                        return False
                elif device not in self._warned and self.assembler.counters.unknown.get(device):
                    self._warned.add(device)
                    self.say(f"ignoring messages from unknown device {device!r} (counted in track.json)")
        return False

    # ------------------------------------------------------------------ one row
    def _row(self, row: Row, sock: socket.socket) -> bool:
        """Estimate and answer one row; False when the answer could not be sent."""
        rec = self.recorder
        t, L, S, D = rec.canonical(row.t, row.lengths, row.sensors, row.directions)
        if rec.with_axes is None:
            use_axes = bool(np.isfinite(D).all(axis=1).any())
        else:
            use_axes = rec.with_axes
        try:
            step = self.est.step(t, L, S, D if use_axes else None)
        except BadInputError as exc:
            self.rejected += 1
            if self.rejected == 1:
                self.say(f"a row was refused by the filter and skipped ({exc})")
            return True
        gap = self._gap_pending
        self._gap_pending = False
        if gap and self.gaps:
            self.gaps[-1]["first_t_after"] = t
        payload = bytearray()
        stamp = protocol.timestamp_fields(time.time())
        for i in range(self.n):
            payload += protocol.pack_tip(self.tip_devices[i], step.position[i], step.quaternion[i], stamp)
            payload += protocol.pack_string(
                self.status_devices[i],
                protocol.format_status(t, float(step.roll_deg[i]), float(step.pos_std_mm[i]), gap), stamp)
        rec.add(t, L, S, D, step, gap)
        try:
            sock.sendall(payload)
        except OSError:
            return False
        done = time.perf_counter()
        self.latency_s.append(done - row.arrival)
        self.departure_s.append(done)
        return True

    def summary(self) -> dict:
        c = self.assembler.counters.as_dict()
        return {"end": self.end, "rows": len(self.recorder), "connections": self.connections,
                "reconnects": max(self.connections - 1, 0), "gaps": self.gaps,
                "rejected_rows": self.rejected, "dropped": c,
                "latency_ms": latency_summary(self.latency_s)}
