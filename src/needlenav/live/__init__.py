"""Live tracking over OpenIGTLink (CONTRACTS §7): ``needlenav track``.

One concept per module: :mod:`.protocol` (device names, building and reading the messages,
the byte-stream decoder), :mod:`.rows` (assembling the messages of one log row, counting what
is dropped), :mod:`.recorder` (what arrived, as §4's log.csv and est.csv), :mod:`.client`
(the tracking client with reconnect: rows in, estimates out) and :mod:`.replay` (the
``--serve-log`` server that plays a recorded log as a tracker would).

The wire format is pyigtl's (the Slicer community's implementation, optional extra
``live``): its message classes, and on the per-row path packers and readers that give the
same bytes (:mod:`.protocol`, checked against pyigtl by the tests). Its ``OpenIGTLinkClient`` /
``OpenIGTLinkServer`` socket loops are *not* used, for two measured reasons: they keep only
the latest message of each device (a row's ``Encoders`` string overwritten by the next
row's when two rows arrive between polls, and the order of the messages lost), and the
client does not notice a server that closed the connection (``recv`` returning ``b""`` is
taken as "no message yet", so it never reconnects). The socket loops here are small and
read every message in order.
"""

from __future__ import annotations

from ..errors import BadInputError

INSTALL_HINT = "pip install 'needlenav[live]' (or: pip install 'pyigtl>=0.3')"


def require_pyigtl():
    """The ``pyigtl`` module, or a one-line BadInputError saying which package to install."""
    try:
        import pyigtl
    except ImportError:
        raise BadInputError("needlenav track needs the optional package pyigtl (OpenIGTLink): "
                            f"{INSTALL_HINT}") from None
    return pyigtl
