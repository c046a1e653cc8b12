"""Live-tracking latency: from a row's arrival to its estimate's departure, over real TCP.

    python benchmarks/bench_track_latency.py [--filter ekf] [--rates 10,20,40] [--seconds 15] [--out FILE]

Setup: a simulated four-segment insertion (``needlenav simulate --model pbn4``, 10 Hz, in a
temporary folder) is replayed by ``needlenav track --serve-log`` in a subprocess pinned to
CPU 1, at ``--rate-x`` = rate / 10 for each rate; the tracking client
(:class:`needlenav.live.client.TrackingClient`, the code ``needlenav track --connect`` runs,
warmed up as the command warms it) runs in this process pinned to CPU 0, one thread for
NumPy/numba. Latency per row, as the client measures it: from the moment ``recv`` returned
the bytes holding the row's closing ``Encoders`` to the return of the ``sendall`` of its
eight answers (decode, assemble, the filter step, pack, send).

Then the sustainable rate: the whole log sent as fast as the socket takes it (``--rate-x``
1e4), rows per second of the client from the first arrival to the last departure; and the
bare costs per row (median, µs, rows back to back): the filter step alone and the packing of
the answers; and the filter step alone paced at 40 Hz (sleeping between rows, so it starts
with cold caches, as every row of a live stream does).
Target (issue): median ≤ 1 ms, p99 ≤ 5 ms for the four-segment EKF at 10–40 Hz.
The machine is shared: the numbers are those of one run, printed as JSON.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

for var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import numpy as np  # noqa: E402

from needlenav.cli import main as cli_main  # noqa: E402
from needlenav.estimation.data import InsertionLog  # noqa: E402
from needlenav.estimation.online import make_online  # noqa: E402
from needlenav.io.insertion_log import read_insertion_log, write_insertion_log  # noqa: E402
from needlenav.io.params import read_params  # noqa: E402
from needlenav.live import protocol  # noqa: E402
from needlenav.live.client import TrackingClient, warm_up  # noqa: E402


def _pin(pid: int, cpu: int) -> None:
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(pid, {cpus[cpu % len(cpus)]})
    except (AttributeError, OSError):
        pass


def serve(log_path: Path, rate_x: float) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-m", "needlenav.cli", "track", "--serve-log", str(log_path),
                             "--port", "0", "--rate-x", repr(rate_x)],
                            stderr=subprocess.PIPE, text=True)
    _pin(proc.pid, 1)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        m = re.search(r"on 127\.0\.0\.1:(\d+)", line)
        if m:
            return proc, int(m.group(1))
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError("the replay server did not start")


def track(params, name: str, log_path: Path, rate_x: float) -> tuple[dict, TrackingClient]:
    proc, port = serve(log_path, rate_x)
    try:
        warm_up(params, name, 0)
        client = TrackingClient(make_online(params, name, 0), protocol.default_sensor_devices(params.n_segments),
                                params.n_segments, "127.0.0.1", port, give_up_s=30.0)
        summary = client.run()
    finally:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    return summary, client


def bare_costs(params, name: str, log: InsertionLog) -> dict:
    """Median µs per row of the filter step alone and of packing the 2N answers."""
    est = make_online(params, name, 0)
    step_s, pack_s = [], []
    for r in range(len(log)):
        a = time.perf_counter()
        s = est.step(float(log.t[r]), log.lengths[r], log.sensors[r])
        b = time.perf_counter()
        stamp = protocol.timestamp_fields(time.time())
        for i in range(log.n_segments):  # as TrackingClient._row packs its answers
            protocol.pack_tip(protocol.tip_device(i + 1), s.position[i], s.quaternion[i], stamp)
            protocol.pack_string(protocol.tip_status_device(i + 1),
                                 protocol.format_status(s.t, float(s.roll_deg[i]), float(s.pos_std_mm[i]), False),
                                 stamp)
        c = time.perf_counter()
        if r:  # row 0 is the filter's initialisation
            step_s.append(b - a)
            pack_s.append(c - b)
    return {"rows": len(step_s), "filter_step_us_median": float(np.median(step_s) * 1e6),
            "filter_step_us_p99": float(np.percentile(step_s, 99) * 1e6),
            "pack_us_median": float(np.median(pack_s) * 1e6)}


def paced_costs(params, name: str, log: InsertionLog, hz: float, rows: int) -> dict:
    """Median / p99 ms of the filter step alone when rows come ``hz`` times a second (the process
    sleeps in between, as the client does): the cost of a step started with cold caches."""
    est = make_online(params, name, 0)
    step_s = []
    for r in range(min(rows, len(log))):
        time.sleep(1.0 / hz)
        a = time.perf_counter()
        est.step(float(log.t[r]), log.lengths[r], log.sensors[r])
        if r:
            step_s.append(time.perf_counter() - a)
    a = np.asarray(step_s) * 1e3
    return {"hz": hz, "rows": int(a.size), "filter_step_ms_median": float(np.median(a)),
            "filter_step_ms_p99": float(np.percentile(a, 99))}


def run(args) -> dict:
    _pin(0, 0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        assert cli_main(["simulate", "--model", "pbn4", "--out", str(tmp / "sim")]) == 0
        params = read_params(tmp / "sim" / "params.toml")
        log = read_insertion_log(tmp / "sim" / "log.csv", params.n_segments)
        out = {"filter": args.filter, "model": params.model, "log_hz": 10.0, "rates": {}}
        for hz in [float(h) for h in args.rates.split(",")]:
            rows = min(len(log), int(args.seconds * hz))
            cut = InsertionLog(log.t[:rows], log.lengths[:rows], log.sensors[:rows], log.valid[:rows])
            path = tmp / f"log_{rows}.csv"
            write_insertion_log(path, cut)
            summary, _ = track(params, args.filter, path, hz / 10.0)
            out["rates"][f"{hz:g}Hz"] = {"rows": summary["rows"], "latency_ms": summary["latency_ms"]}
        summary, client = track(params, args.filter, tmp / "sim" / "log.csv", 1e4)
        out["flood"] = {"rows": summary["rows"], "latency_ms": summary["latency_ms"]}
        # sustainable rate: when every row is already queued (flood), the client answers them
        # back to back, so rows per second between the first and the last departure is the
        # rate it can keep up with (decode, filter, pack, send)
        d = client.departure_s
        out["sustainable_hz"] = float((len(d) - 1) / (d[-1] - d[0])) if len(d) > 1 else None
        out["bare"] = bare_costs(params, args.filter, log)
        out["paced_step"] = paced_costs(params, args.filter, log, 40.0, int(args.seconds * 40))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--filter", default="ekf")
    ap.add_argument("--rates", default="10,20,40")
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--out")
    args = ap.parse_args()
    res = run(args)
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
