"""Assembling log rows from OpenIGTLink messages (CONTRACTS §7), and counting what is dropped.

A row is opened by the first sensor TRANSFORM after the previous row and closed by the
``Encoders`` STRING (``t,l1,…,lN``): the sensors that arrived since the previous
``Encoders`` are the row's samples, a sensor with no message is a missing sample.

What is dropped (never an error — a live stream goes on), each counted in :class:`Counters`:

* a message from a device that is neither a sensor, ``Encoders`` nor ``EndOfLog``
  (``unknown``: per device name; the client reports each name once);
* a late sensor message: its OpenIGTLink timestamp is earlier than the timestamp of the
  ``Encoders`` that closed the previous row, so it belongs to a row already closed
  (``late_sensor``). Both timestamps come from the same sender's clock, whatever that
  clock is (the replay server stamps with the log's time, PLUS with its own);
* an out-of-order row: an ``Encoders`` whose ``t`` is not after the last accepted row's
  (``out_of_order``), dropped with its sensors — the filter needs increasing time;
* a malformed ``Encoders`` string (not ``N + 1`` finite numbers): that sample is skipped
  with its sensors (``malformed_encoders``); a sensor TRANSFORM with a non-finite
  translation, or one of a type other than TRANSFORM: that sensor is missing in the row
  (``malformed_sensor``);
* a second message from the same sensor within one row replaces the first (the newest
  sample is the one the encoders were read with; ``duplicate_sensor``);
* the sensors of a row the connection dropped before its ``Encoders`` (``incomplete``).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from . import protocol


@dataclass
class Counters:
    """What the assembler dropped (see the module docstring)."""

    unknown: Counter = field(default_factory=Counter)
    late_sensor: int = 0
    out_of_order: int = 0
    malformed_encoders: int = 0
    malformed_sensor: int = 0
    duplicate_sensor: int = 0
    incomplete: int = 0

    def as_dict(self) -> dict:
        return {"unknown_devices": dict(self.unknown), "late_sensor": self.late_sensor,
                "out_of_order_rows": self.out_of_order, "malformed_encoders": self.malformed_encoders,
                "malformed_sensor": self.malformed_sensor, "duplicate_sensor": self.duplicate_sensor,
                "incomplete_rows": self.incomplete}


@dataclass(frozen=True)
class Row:
    """One assembled row: t (s); lengths ndarray(N) mm; sensors ndarray(N, 3) mm (NaN rows
    missing); directions ndarray(N, 3) (NaN rows: no axis); arrival (``time.perf_counter()``
    when the closing ``Encoders`` arrived)."""

    t: float
    lengths: np.ndarray
    sensors: np.ndarray
    directions: np.ndarray
    arrival: float


END = "end"


class RowAssembler:
    """Feeds on decoded messages, returns a :class:`Row` when one closes, :data:`END` on
    ``EndOfLog``, else None. ``devices``: the N sensor device names, segment order."""

    def __init__(self, devices: list[str], n_segments: int):
        self.n = n_segments
        self.index = {d: i for i, d in enumerate(devices)}
        self.counters = Counters()
        self.t_last = -math.inf
        self.ts_closed = -math.inf
        self._clear()

    def _clear(self) -> None:
        self.sensors = np.full((self.n, 3), np.nan)
        self.directions = np.full((self.n, 3), np.nan)
        self.seen = np.zeros(self.n, dtype=bool)

    def disconnected(self) -> None:
        """The connection dropped: a row still open is incomplete and discarded."""
        if self.seen.any():
            self.counters.incomplete += 1
        self._clear()

    def message(self, device: str, mtype: str, msg, timestamp: float, arrival: float):
        if device in self.index:
            return self._sensor(self.index[device], mtype, msg, timestamp)
        if device == protocol.ENCODERS and mtype == "STRING" and msg is not None:
            return self._encoders(msg.string, timestamp, arrival)
        if device == protocol.END_OF_LOG:
            return END
        if device == protocol.ENCODERS:  # an Encoders of another type, or a corrupt STRING body
            self.counters.malformed_encoders += 1
            self._clear()
            return None
        self.counters.unknown[device] += 1
        return None

    def _sensor(self, i: int, mtype: str, msg, timestamp: float):
        if timestamp < self.ts_closed:
            self.counters.late_sensor += 1
            return None
        if mtype != "TRANSFORM" or msg is None:
            self.counters.malformed_sensor += 1
            return None
        try:
            p, u = protocol.parse_sensor(msg.matrix)
        except protocol.MalformedMessage:
            self.counters.malformed_sensor += 1
            return None
        if self.seen[i]:
            self.counters.duplicate_sensor += 1
        self.sensors[i], self.directions[i], self.seen[i] = p, u, True
        return None

    def _encoders(self, text: str, timestamp: float, arrival: float):
        sensors, directions = self.sensors, self.directions
        self._clear()
        try:
            t, lengths = protocol.parse_encoders(text, self.n)
        except protocol.MalformedMessage:
            self.counters.malformed_encoders += 1
            return None
        if not t > self.t_last:
            self.counters.out_of_order += 1
            return None
        self.t_last = t
        self.ts_closed = max(self.ts_closed, timestamp)
        return Row(t, lengths, sensors, directions, arrival)
