"""``needlenav track``: live pose estimation over OpenIGTLink, and the log replay server (CONTRACTS §7).

``--connect HOST:PORT`` (with ``--params``, optional ``--filter``, ``--seed``, ``--record``)
runs :class:`needlenav.live.client.TrackingClient` until ``EndOfLog`` or Ctrl-C (exit 0,
the record written); ``--serve-log LOG.csv --port P`` (optional ``--rate-x``, and
``--params`` for the ``[live] sensor_devices`` names) runs
:class:`needlenav.live.replay.ReplayServer` on 127.0.0.1 (a replay is a local test and demo
tool; port 0 lets the OS choose and the port is printed). Both need the optional extra
``live`` (pyigtl); without it: one line saying which package to install, exit 2.

Bad input (one line, exit 2, nothing written): both or neither of ``--connect`` /
``--serve-log``; an option of the other mode; ``HOST:PORT`` malformed or a port outside
1-65535 (``--port`` 0-65535); ``--rate-x`` not a number > 0; an unknown ``--filter``;
``--record`` naming an existing file; bad parameters or a bad log (the §4 readers' errors);
a bad ``[live]`` table. An unexpected error while tracking (a defect) still writes the
record of the rows so far, then ends with one line and exit 1.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

from ..errors import BadInputError, NeedlenavError
from ._common import parse_integer, parse_number

ONLINE_EXTRA = ("geometric",)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "track", help="estimate the needle pose live from an OpenIGTLink tracker (or replay a log)",
        description=("Live tracking (CONTRACTS §7). With --connect: receive the sensors' TRANSFORMs "
                     "(Sensor<i>ToTracker, or [live] sensor_devices in PARAMS.toml) and the Encoders "
                     "STRING 't,l1,...,lN' that closes each row, estimate the pose row by row and "
                     "send back NeedleTip<i>ToTracker TRANSFORMs and NeedleTip<i>Status STRINGs; "
                     "reconnects when the server drops; ends on EndOfLog or Ctrl-C. With "
                     "--serve-log: wait for a client on 127.0.0.1:PORT and send LOG.csv as a "
                     "tracker would, then EndOfLog. Needs pyigtl (pip install 'needlenav[live]')."))
    p.add_argument("--params", help="PARAMS.toml (required with --connect)")
    p.add_argument("--connect", metavar="HOST:PORT", help="the tracker's OpenIGTLink server")
    p.add_argument("--filter", default=None, help="filter, as needlenav estimate --filter, or geometric "
                   "(default ekf)")
    p.add_argument("--seed", default=None, help="random seed for sampling filters (default 0)")
    p.add_argument("--record", metavar="DIR", help="write DIR/log.csv, DIR/est.csv, DIR/track.json")
    p.add_argument("--serve-log", metavar="LOG.csv", help="replay this log as a tracker")
    p.add_argument("--port", default=None, help="port of the replay server (0: any free port)")
    p.add_argument("--rate-x", default=None, help="replay N times faster than the log's times (default 1)")
    p.set_defaults(func=run)


def parse_host_port(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` -> (host, port 1-65535), or a one-line BadInputError."""
    host, sep, port = str(text).strip().rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port:
        raise BadInputError(f"--connect: expected HOST:PORT (for example 127.0.0.1:18944), got {text!r}")
    p = parse_integer(port, "--connect port", minimum=1)
    if p > 65535:
        raise BadInputError(f"--connect: port must be 1-65535, got {p}")
    return host, p


def _say(text: str) -> None:
    print(f"needlenav track: {text}", file=sys.stderr, flush=True)


def run(args) -> int:
    # Ctrl-C (SIGINT) is how a live session ends: make it raise KeyboardInterrupt even where the
    # process started with SIGINT ignored (a background job of a non-interactive shell, nohup)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if bool(args.connect) == bool(args.serve_log):
        raise BadInputError("give either --connect HOST:PORT (track) or --serve-log LOG.csv (replay), not "
                            + ("both" if args.connect else "neither"))
    if args.connect:
        return _run_connect(args)
    return _run_serve(args)


def _log_segments(path: str) -> int:
    """The number of segments of a log from its header (``l1 … lN``)."""
    import csv
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            header = {h.strip() for h in next(csv.reader(fh), [])}
    except FileNotFoundError:
        raise BadInputError(f"{path}: log file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"{path}: cannot read log: {exc}") from None
    n = 0
    while f"l{n + 1}" in header:
        n += 1
    if n == 0:
        raise BadInputError(f"{path}: row 1, column 'l1': missing column (not an insertion log)")
    return n


def _run_serve(args) -> int:
    for name, value in (("--record", args.record), ("--filter", args.filter), ("--seed", args.seed)):
        if value is not None:
            raise BadInputError(f"{name} belongs to --connect, not to --serve-log")
    if args.port is None:
        raise BadInputError("--serve-log needs --port PORT (0: any free port)")
    port = parse_integer(args.port, "--port", minimum=0)
    if port > 65535:
        raise BadInputError(f"--port must be 0-65535, got {port}")
    rate = 1.0 if args.rate_x is None else parse_number(args.rate_x, "--rate-x")
    if not rate > 0:
        raise BadInputError(f"--rate-x must be > 0, got {args.rate_x}")
    from ..io.insertion_log import read_insertion_log
    from ..live import require_pyigtl
    from ..live.protocol import default_sensor_devices

    require_pyigtl()
    devices = None
    if args.params:
        from ..io.params import read_live_settings, read_params
        params = read_params(args.params)
        n = params.n_segments
        devices = read_live_settings(args.params, n)
    else:
        n = _log_segments(args.serve_log)
    log = read_insertion_log(args.serve_log, n)
    from ..live.replay import ReplayServer
    try:
        server = ReplayServer(log, devices or default_sensor_devices(n), port=port, rate_x=rate, say=_say)
    except OSError as exc:
        raise BadInputError(f"--port {port}: cannot listen on 127.0.0.1:{port} ({exc.strerror or exc})") from None
    try:  # from here on, Ctrl-C is the way to stop a server: exit 0 (even before serve() runs)
        _say(f"serving {args.serve_log} ({len(log)} rows) on {server.host}:{server.port}; waiting for a client")
        summary = server.serve()
    except KeyboardInterrupt:
        server.listener.close()
        _say("interrupted")
        return 0
    _say(f"{summary['end']}: {summary['rows_sent']} of {summary['rows']} rows sent")
    return 0


def _run_connect(args) -> int:
    for name, value in (("--port", args.port), ("--rate-x", args.rate_x)):
        if value is not None:
            raise BadInputError(f"{name} belongs to --serve-log, not to --connect")
    if not args.params:
        raise BadInputError("--connect needs --params PARAMS.toml")
    host, port = parse_host_port(args.connect)
    seed = parse_integer(args.seed if args.seed is not None else "0", "--seed", minimum=0)
    name = args.filter or "ekf"
    from ..estimation.registry import FILTER_NAMES
    if name not in FILTER_NAMES and name not in ONLINE_EXTRA:
        raise BadInputError(f"--filter: unknown filter {name!r} "
                            f"(known: {', '.join((*FILTER_NAMES, *ONLINE_EXTRA))})")
    if args.record is not None and Path(args.record).exists() and not Path(args.record).is_dir():
        raise BadInputError(f"--record {args.record}: exists and is not a folder")
    from ..io.params import read_live_settings, read_params
    from ..live import require_pyigtl

    params = read_params(args.params)
    devices = read_live_settings(args.params, params.n_segments)
    require_pyigtl()
    from ..estimation.online import make_online
    from ..live.client import TrackingClient, warm_up
    from ..live.protocol import default_sensor_devices
    from ..live.recorder import Recorder

    est = make_online(params, name, seed)
    recorder = Recorder(params.n_segments)
    client = TrackingClient(est, devices or default_sensor_devices(params.n_segments), params.n_segments,
                            host, port, recorder=recorder, say=_say)
    failure = None
    try:
        # a Ctrl-C during the warm-up is an interruption like any other (exit 0, a record
        # of no rows); run() itself turns Ctrl-C into its end, "interrupted"
        warm_up(params, name, seed)
        _say(f"connecting to {host}:{port} (Ctrl-C ends, the record complete)")
        summary = client.run()
    except KeyboardInterrupt:
        client.end = "interrupted"
        summary = client.summary()
    except Exception as exc:  # a defect must not cost the recording: write it, then report
        failure = exc
        summary = client.summary()
        summary["end"] = f"internal error: {type(exc).__name__}: {exc}"
    summary.update({"filter": name, "seed": seed, "params": str(args.params), "connect": f"{host}:{port}"})
    if args.record is not None:
        written = recorder.write(args.record, summary)
        _say(f"recorded {', '.join(written)} in {args.record}")
    if failure is not None:
        raise NeedlenavError(f"tracking stopped by an internal error ({type(failure).__name__}: {failure}) "
                             f"after {summary['rows']} rows" + (f"; they are recorded in {args.record}"
                                                                 if args.record is not None else ""))
    lat = summary["latency_ms"]
    dropped = summary["dropped"]
    n_dropped = sum(v for k, v in dropped.items() if k != "unknown_devices")
    _say(f"{summary['end']}: {summary['rows']} rows, {summary['reconnects']} reconnects, {n_dropped} dropped "
         f"messages/rows" + (f", latency median {lat['median']:.3f} ms, p99 {lat['p99']:.3f} ms" if lat["n"] else ""))
    return 0
