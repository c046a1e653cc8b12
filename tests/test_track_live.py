"""Live tracking over OpenIGTLink (CONTRACTS §7): ``needlenav track`` on 127.0.0.1.

Every socket is on the loopback interface with a port chosen by the OS; every wait has a
timeout; the servers stop by themselves (a bounded log, ``accept_timeout_s``)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")

from needlenav.cli import main  # noqa: E402
from needlenav.estimation.data import InsertionLog  # noqa: E402
from needlenav.estimation.online import make_online  # noqa: E402
from needlenav.io.estimate_csv import read_track  # noqa: E402
from needlenav.io.insertion_log import read_insertion_log, write_insertion_log  # noqa: E402
from needlenav.io.params import read_params  # noqa: E402
from needlenav.live import protocol  # noqa: E402
from needlenav.live.client import TrackingClient  # noqa: E402
from needlenav.live.recorder import Recorder  # noqa: E402
from needlenav.live.replay import ReplayServer  # noqa: E402
from needlenav.live.rows import END, Row, RowAssembler  # noqa: E402

ROWS = 160
JOIN_S = 60.0


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """A four-segment insertion (``needlenav simulate --model pbn4``), cut to ROWS rows, with
    a few missing samples."""
    d = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--model", "pbn4", "--out", str(d / "full")]) == 0
    full = read_insertion_log(d / "full" / "log.csv", 4)
    valid = full.valid[:ROWS].copy()
    valid[[5, 40, 41, 90], [1, 2, 0, 3]] = False
    sensors = np.where(valid[..., None], full.sensors[:ROWS], np.nan)
    log = InsertionLog(full.t[:ROWS], full.lengths[:ROWS], sensors, valid)
    write_insertion_log(d / "log.csv", log)
    return {"dir": d, "log": read_insertion_log(d / "log.csv", 4), "params": d / "full" / "params.toml"}


def _serve(log, **kw):
    kw.setdefault("accept_timeout_s", 20.0)
    server = ReplayServer(log, protocol.default_sensor_devices(log.n_segments), **kw)
    out = {}
    th = threading.Thread(target=lambda: out.update(server.serve()), daemon=True)
    th.start()
    return server, th, out


def _assert_same_estimate(a, b, tol=1e-6):
    assert a.t.shape == b.t.shape
    np.testing.assert_allclose(a.t, b.t, atol=1e-12)
    np.testing.assert_allclose(a.position, b.position, atol=tol)
    dots = np.abs(np.sum(a.quaternion * b.quaternion, axis=-1))  # q and -q are one rotation
    np.testing.assert_allclose(dots, 1.0, atol=tol)
    np.testing.assert_allclose(a.roll_deg, b.roll_deg, atol=tol)
    np.testing.assert_allclose(a.pos_std_mm, b.pos_std_mm, atol=tol)


def _assert_rows_equal(rec, sent, rows):
    """The recorded log equals rows ``rows`` of the sent one: t and lengths exactly (they travel
    as text), sensors within float32 (the TRANSFORM's type), the same missing samples."""
    np.testing.assert_array_equal(rec.t, sent.t[rows])
    np.testing.assert_array_equal(rec.lengths, sent.lengths[rows])
    np.testing.assert_array_equal(rec.valid, sent.valid[rows])
    diff = np.abs(rec.sensors - sent.sensors[rows])[rec.valid]
    assert diff.max() < 2e-5  # float32 at |p| < 200 mm: half an ulp ~ 8e-6
    assert diff.max() > 0  # it did travel as float32


def test_replay_and_track_record_every_sample_and_reproduce_offline(sim, tmp_path):
    server, th, served = _serve(sim["log"], rate_x=200.0)
    rec = tmp_path / "rec"
    rc = main(["track", "--params", str(sim["params"]), "--connect", f"127.0.0.1:{server.port}",
               "--record", str(rec)])
    th.join(JOIN_S)
    assert rc == 0 and served["end"] == "EndOfLog"
    log = read_insertion_log(rec / "log.csv", 4)
    _assert_rows_equal(log, sim["log"], slice(None))
    # the live estimates equal the offline `needlenav estimate` of the recorded log
    assert main(["estimate", "--params", str(sim["params"]), "--log", str(rec / "log.csv"),
                 "--out", str(tmp_path / "offline.csv")]) == 0
    live, offline = read_track(rec / "est.csv"), read_track(tmp_path / "offline.csv")
    _assert_same_estimate(live, offline)
    assert not live.extras["gap"].any()
    # the server got the tip poses back: a TRANSFORM and a STRING per segment and row
    for i in range(1, 5):
        assert served["received"][protocol.tip_device(i)] == ROWS
        assert served["received"][protocol.tip_status_device(i)] == ROWS
    import json
    summary = json.loads((rec / "track.json").read_text())
    assert summary["rows"] == ROWS and summary["reconnects"] == 0 and summary["latency_ms"]["n"] == ROWS


def test_disconnect_in_the_middle_keeps_the_filter_and_flags_the_gap(sim, tmp_path):
    lost = range(60, 75)
    server, th, served = _serve(sim["log"], rate_x=200.0, outages={60: len(lost)})
    rec = tmp_path / "rec"
    rc = main(["track", "--params", str(sim["params"]), "--connect", f"127.0.0.1:{server.port}",
               "--record", str(rec)])
    th.join(JOIN_S)
    assert rc == 0 and served["rows_lost"] == len(lost) and served["connections"] == 2
    kept = np.array([r for r in range(ROWS) if r not in lost])
    log = read_insertion_log(rec / "log.csv", 4)
    _assert_rows_equal(log, sim["log"], kept)  # every sample that arrived
    live = read_track(rec / "est.csv")
    np.testing.assert_array_equal(np.flatnonzero(live.extras["gap"]), [60])  # first row after it
    assert live.t[60] == sim["log"].t[75]
    # the filter kept its state: the offline run of the gapped log (one filter over it) agrees
    assert main(["estimate", "--params", str(sim["params"]), "--log", str(rec / "log.csv"),
                 "--out", str(tmp_path / "offline.csv")]) == 0
    _assert_same_estimate(live, read_track(tmp_path / "offline.csv"))
    # ... and it is not a fresh filter started after the gap
    fresh = make_online(read_params(sim["params"]), "ekf", 0)
    first = fresh.step(log.t[60], log.lengths[60], log.sensors[60])
    assert np.abs(first.position - live.position[60]).max() > 1e-6
    import json
    summary = json.loads((rec / "track.json").read_text())
    assert summary["reconnects"] == 1
    assert summary["gaps"][0]["last_t_before"] == sim["log"].t[59]
    assert summary["gaps"][0]["first_t_after"] == sim["log"].t[75]


def test_a_pyigtl_server_as_tracker_with_unknown_late_malformed_and_out_of_order_messages(sim):
    """The tracker side is pyigtl's own OpenIGTLinkServer: the wire format is the library's."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    server = pyigtl.OpenIGTLinkServer(port=0, local_server=True)
    try:
        port = server.server_address[1]
        params = read_params(sim["params"])
        client = TrackingClient(make_online(params, "ekf", 0), protocol.default_sensor_devices(4), 4,
                                "127.0.0.1", port, give_up_s=10.0)
        out = {}
        th = threading.Thread(target=lambda: out.update(client.run()), daemon=True)
        th.start()
        deadline = time.monotonic() + 10
        while not server.is_connected() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server.is_connected()
        log, n = sim["log"], 12

        def send(msg):
            assert server.send_message(msg, wait=True)

        for r in range(n):
            ts = float(log.t[r])
            if r == 3:
                send(pyigtl.TransformMessage(np.eye(4), timestamp=ts, device_name="ProbeToTracker"))
                send(pyigtl.TransformMessage(np.eye(4), timestamp=ts, device_name="ProbeToTracker"))
            for i in range(4):
                if log.valid[r, i]:
                    M = protocol.sensor_matrix(log.sensors[r, i])
                    send(pyigtl.TransformMessage(M, timestamp=ts, device_name=f"Sensor{i + 1}ToTracker"))
            if r == 5:  # a sensor sample of row 4 arriving late, after row 4 was closed
                send(pyigtl.TransformMessage(np.eye(4), timestamp=float(log.t[3]), device_name="Sensor1ToTracker"))
            text = protocol.format_encoders(log.t[r], log.lengths[r])
            if r == 7:
                text = "7.0,1,2,three,4"  # malformed: row 7 is skipped
            send(pyigtl.StringMessage(text, timestamp=ts, device_name="Encoders"))
            if r == 9:  # a stale repeat of row 8's encoders: out of order
                send(pyigtl.StringMessage(protocol.format_encoders(log.t[8], log.lengths[8]),
                                          timestamp=ts, device_name="Encoders"))
        send(pyigtl.StringMessage("end", device_name="EndOfLog"))
        th.join(JOIN_S)
        assert out["end"] == "EndOfLog"
        kept = [r for r in range(n) if r != 7]
        _assert_rows_equal(client.recorder.log(), log, kept)
        d = out["dropped"]
        assert d["unknown_devices"] == {"ProbeToTracker": 2}
        assert (d["late_sensor"], d["malformed_encoders"], d["out_of_order_rows"]) == (1, 1, 1)
        # the tip came back to pyigtl: the last row's tip frame, as float32
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with server.lock_incoming_messages:
                tip = server.incoming_messages.get("NeedleTip4ToTracker")
                status = server.incoming_messages.get("NeedleTip4Status")
            if tip is not None and status is not None and f"t={log.t[n - 1]:.6f}" in status.string:
                break
            time.sleep(0.02)
        last = client.recorder.steps[-1]
        np.testing.assert_allclose(tip.matrix, protocol.tip_matrix(last.position[3], last.quaternion[3]), atol=1e-4)
        assert f"roll_deg={last.roll_deg[3]:.4f}" in status.string
    finally:
        server.stop()
        for s, h in old.items():
            signal.signal(s, h)


def test_a_pyigtl_client_receives_the_replay(sim):
    """Slicer's side of the wire: pyigtl's OpenIGTLinkClient reads what --serve-log sends."""
    server, th, served = _serve(sim["log"], rate_x=100.0, linger_s=0.2)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=server.port)
    try:
        end = client.wait_for_message(protocol.END_OF_LOG, timeout=20)
        enc = client.wait_for_message(protocol.ENCODERS, timeout=5)
    finally:
        client.stop()
    th.join(JOIN_S)
    assert end is not None and served["rows_sent"] == ROWS
    t, lengths = protocol.parse_encoders(enc.string, 4)
    assert t == sim["log"].t[-1]
    np.testing.assert_array_equal(lengths, sim["log"].lengths[-1])


def test_ctrl_c_ends_cleanly_with_the_record_complete(sim, tmp_path):
    server, th, served = _serve(sim["log"], rate_x=2.0)  # 20 rows/s: still running at Ctrl-C
    rec = tmp_path / "rec"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "needlenav.cli", "track", "--params", str(sim["params"]),
                             "--connect", f"127.0.0.1:{server.port}", "--record", str(rec)],
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        while server.rows_sent < 15 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert server.rows_sent >= 15
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        server.stop.set()
        th.join(JOIN_S)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    log = read_insertion_log(rec / "log.csv", 4)
    assert len(log) >= 10
    _assert_rows_equal(log, sim["log"], slice(0, len(log)))
    assert read_track(rec / "est.csv").t.shape == log.t.shape


# ---------------------------------------------------------------------------- pieces


def _msg(device, mtype, obj, ts):
    return device, mtype, obj, ts


def test_row_assembler_counts_what_it_drops():
    a = RowAssembler(["A", "B"], 2)
    tr = pyigtl.TransformMessage(protocol.sensor_matrix([1.0, 2.0, 3.0], [0.0, 0.0, 1.0]))
    enc = pyigtl.StringMessage("0.5,10,11")
    assert a.message("A", "TRANSFORM", tr, 1.0, 0.0) is None
    assert a.message("A", "TRANSFORM", tr, 1.0, 0.0) is None  # a duplicate replaces
    row = a.message("Encoders", "STRING", enc, 1.0, 0.0)
    assert isinstance(row, Row) and row.t == 0.5
    np.testing.assert_array_equal(row.sensors[0], [1, 2, 3])
    assert np.isnan(row.sensors[1]).all()
    np.testing.assert_allclose(row.directions[0], [0, 0, 1], atol=1e-7)
    assert a.message("B", "TRANSFORM", tr, 0.5, 0.0) is None  # late: before the closed row's stamp
    assert a.message("Encoders", "STRING", pyigtl.StringMessage("0.4,10,11"), 2.0, 0.0) is None
    assert a.message("Encoders", "STRING", pyigtl.StringMessage("0.6,10"), 2.0, 0.0) is None
    assert a.message("Other", "STRING", enc, 2.0, 0.0) is None
    assert a.message("B", "STRING", enc, 2.0, 0.0) is None
    assert a.message("A", "TRANSFORM", tr, 2.0, 0.0) is None
    a.disconnected()
    assert a.message("EndOfLog", "STRING", pyigtl.StringMessage("end"), 2.0, 0.0) is END
    c = a.counters.as_dict()
    assert c == {"unknown_devices": {"Other": 1}, "late_sensor": 1, "out_of_order_rows": 1,
                 "malformed_encoders": 1, "malformed_sensor": 1, "duplicate_sensor": 1, "incomplete_rows": 1}


def test_protocol_frames_and_strings():
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("xyz", [30, -20, 75], degrees=True).as_quat(scalar_first=True)
    M = protocol.tip_matrix([1.0, 2.0, 3.0], q)
    np.testing.assert_allclose(M[:3, :3], Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(M[:3, 3], [1, 2, 3])
    p, u = protocol.parse_sensor(protocol.sensor_matrix([4.0, 5.0, 6.0]))
    assert np.isnan(u).all() and (p == [4, 5, 6]).all()
    axis = np.array([0.6, 0.0, 0.8])
    S = protocol.sensor_matrix([0, 0, 0], axis)
    np.testing.assert_allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(protocol.parse_sensor(S)[1], axis, atol=1e-12)
    t, L = protocol.parse_encoders(protocol.format_encoders(0.1 + 0.2, [1 / 3, 2.0]), 2)
    assert t == 0.1 + 0.2 and L[0] == 1 / 3
    for bad in ("1,2", "1,2,x", "1,nan,2", ""):
        with pytest.raises(protocol.MalformedMessage):
            protocol.parse_encoders(bad, 2)
    # the decoder cuts a stream fed byte by byte into the same messages, in order
    data = b"".join(m.pack() for m in [protocol.string_message("Encoders", "1,2,3", 1.0),
                                       protocol.transform_message("S", np.eye(4), 2.0)])
    dec = protocol.MessageDecoder()
    got = [m for k in range(len(data)) for m in dec.feed(data[k:k + 1])]
    assert [(d, t) for d, t, _m, _ts in got] == [("Encoders", "STRING"), ("S", "TRANSFORM")]
    assert got[0][2].string == "1,2,3"


def test_fast_packers_give_pyigtls_bytes_and_the_decoder_reads_what_pyigtl_reads():
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("zyx", [10, 50, -30], degrees=True).as_quat(scalar_first=True)
    pos = np.array([12.345678, -98.7654321, 3.25])
    ts = 1234.56789
    st = protocol.timestamp_fields(ts)
    M = protocol.tip_matrix(pos, q)
    ref = protocol.transform_message("NeedleTip1ToTracker", M, ts).pack()
    assert protocol.pack_transform("NeedleTip1ToTracker", M, st) == ref
    assert protocol.pack_tip("NeedleTip1ToTracker", pos, q, st) == ref
    text = protocol.format_status(1.5, -12.25, 0.125, True)
    assert protocol.pack_string("NeedleTip1Status", text, st) == protocol.string_message("NeedleTip1Status", text,
                                                                                         ts).pack()
    # what other senders send: header v1, and v2 with metadata (PLUS adds some)
    v1 = pyigtl.TransformMessage(M, timestamp=ts, device_name="S1")
    v2 = pyigtl.StringMessage("3.5,1,2", timestamp=ts, device_name="Encoders")
    v2.header_version = 2
    v2.metadata = {"Status": "OK"}
    v2m = pyigtl.TransformMessage(M, timestamp=ts, device_name="S2")
    v2m.header_version = 2
    v2m.metadata = {"TransformStatus": "OK", "x": "y"}
    got = protocol.MessageDecoder().feed(v1.pack() + v2.pack() + v2m.pack())
    assert [g[0] for g in got] == ["S1", "Encoders", "S2"]
    np.testing.assert_array_equal(got[0][2].matrix, np.asarray(M, dtype=np.float32))
    np.testing.assert_array_equal(got[2][2].matrix, got[0][2].matrix)
    assert got[1][2].string == "3.5,1,2"
    assert abs(got[0][3] - ts) < 1e-6
    # an unknown type is skipped and the stream stays in step
    blob = b"".join([protocol.string_message("A", "x", 1.0).pack()[:2] + b"NOSUCHTYPE\0\0"
                     + protocol.string_message("A", "x", 1.0).pack()[14:], v1.pack()])
    got = protocol.MessageDecoder().feed(blob)
    assert [(g[0], g[1], g[2] is None) for g in got] == [("A", "NOSUCHTYPE", True), ("S1", "TRANSFORM", False)]
    with pytest.raises(protocol.MalformedMessage):
        hdr = bytearray(v1.pack()[:58])
        hdr[42:50] = (2**40).to_bytes(8, "big")
        protocol.MessageDecoder().feed(bytes(hdr))


def test_recorder_canonical_values_are_what_log_csv_reads_back(tmp_path):
    r = Recorder(2)
    t, L, S, D = r.canonical(0.1 + 0.2, np.array([1 / 3, 2.0]), np.array([[np.pi, 1, 2], [1, 1, 1]]),
                             np.full((2, 3), np.nan))
    est = make_online(_params_spbn(), "ekf", 0)
    r.add(t, L, S, D, est.step(t, L, S), False)
    r.add(t + 1, L + 1, S, D, est.step(t + 1, L + 1, S), True)
    r.write(tmp_path / "rec", {"rows": 2})
    back = read_insertion_log(tmp_path / "rec" / "log.csv", 2)
    assert back.t[0] == t and back.lengths[0, 0] == L[0] and back.sensors[0, 0, 0] == S[0, 0]
    assert S[0, 0] != np.pi and abs(S[0, 0] - np.pi) < 1e-9  # rounded as the log writes it
    assert back.directions is None
    assert list(read_track(tmp_path / "rec" / "est.csv").extras["gap"]) == [0, 1]


def _params_spbn():
    from needlenav.io.params import parse_params
    return parse_params({"model": "spbn", "needle": {"radius_mm": 1.25, "k": 1.85e-4,
                                                     "sensor_offsets_mm": [[-1, 0.6, 0], [-1, -0.6, 0]]}})


# ---------------------------------------------------------------------------- bad input


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("argv, words", [
    ([], "neither"),
    (["--connect", "127.0.0.1:1", "--serve-log", "x.csv"], "both"),
    (["--connect", "127.0.0.1"], "HOST:PORT"),
    (["--connect", "127.0.0.1:70000"], "1-65535"),
    (["--connect", "127.0.0.1:abc"], "integer"),
    (["--connect", "127.0.0.1:18944", "--filter", "kalman"], "unknown filter"),
    (["--connect", "127.0.0.1:18944", "--port", "5"], "--serve-log"),
    (["--serve-log", "{log}"], "--port"),
    (["--serve-log", "{log}", "--port", "0", "--rate-x", "0"], "--rate-x"),
    (["--serve-log", "{log}", "--port", "0", "--rate-x", "fast"], "--rate-x"),
    (["--serve-log", "{log}", "--port", "70000"], "0-65535"),
    (["--serve-log", "{log}", "--port", "0", "--record", "r"], "--record"),
    (["--serve-log", "{dir}/nope.csv", "--port", "0"], "not found"),
])
def test_bad_command_lines_are_one_line_errors(sim, tmp_path, capsys, argv, words):
    argv = [a.format(log=sim["dir"] / "log.csv", dir=tmp_path) for a in argv]
    if "--connect" in argv and "--params" not in argv:
        argv += ["--params", str(sim["params"])]
    assert main(["track", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err


def test_record_onto_a_file_and_missing_params_are_bad_input(sim, tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    port = _free_port()
    assert main(["track", "--params", str(sim["params"]), "--connect", f"127.0.0.1:{port}", "--record", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["track", "--connect", f"127.0.0.1:{port}"]) == 2
    assert "--params" in capsys.readouterr().err


@pytest.mark.parametrize("live, words", [
    ('sensor_devices = ["A", "B"]', "4 devices"),
    ('sensor_devices = ["A", "B", "C", "A"]', "distinct"),
    ('sensor_devices = ["A", "B", "C", "Encoders"]', "reserved"),
    ('sensor_devices = ["A", "B", "C", "ThisNameIsLongerThan20"]', "20 bytes"),
    ('sensor_devices = "A"', "list"),
    ('devices = ["A", "B", "C", "D"]', "unknown key"),
])
def test_bad_live_table_is_one_line_error_and_nothing_written(sim, tmp_path, capsys, live, words):
    p = tmp_path / "params.toml"
    p.write_text(Path(sim["params"]).read_text() + f"\n[live]\n{live}\n")
    rec = tmp_path / "rec"
    assert main(["track", "--params", str(p), "--connect", f"127.0.0.1:{_free_port()}", "--record", str(rec)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err and "[live]" in err
    assert not rec.exists()


def test_parse_live_settings_reads_the_names_or_none():
    from needlenav.io.params import parse_live_settings

    assert parse_live_settings({"model": "spbn"}, 2) is None
    assert parse_live_settings({"live": {}}, 2) is None
    assert parse_live_settings({"live": {"sensor_devices": ["A", "B"]}}, 2) == ["A", "B"]
    from needlenav.errors import BadInputError
    with pytest.raises(BadInputError, match="must be a table"):
        parse_live_settings({"live": 3}, 2)


def test_live_sensor_devices_rename_the_sensors(sim, tmp_path):
    p = tmp_path / "params.toml"
    names = ["TipA", "TipB", "TipC", "TipD"]
    p.write_text(Path(sim["params"]).read_text() + f"\n[live]\nsensor_devices = {names!r}\n".replace("'", '"'))
    server = ReplayServer(sim["log"], names, rate_x=200.0, accept_timeout_s=20.0)
    th = threading.Thread(target=server.serve, daemon=True)
    th.start()
    rec = tmp_path / "rec"
    assert main(["track", "--params", str(p), "--connect", f"127.0.0.1:{server.port}", "--record", str(rec)]) == 0
    th.join(JOIN_S)
    _assert_rows_equal(read_insertion_log(rec / "log.csv", 4), sim["log"], slice(None))


def test_without_pyigtl_track_says_which_package_to_install(sim, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pyigtl", None)  # import pyigtl -> ImportError
    rec = tmp_path / "rec"
    assert main(["track", "--params", str(sim["params"]), "--connect", "127.0.0.1:18944", "--record", str(rec)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install" in err and "pyigtl" in err
    assert not rec.exists()
    assert main(["track", "--serve-log", str(sim["dir"] / "log.csv"), "--port", "0"]) == 2
    assert "pyigtl" in capsys.readouterr().err


def test_the_client_waits_for_a_server_that_comes_up_late_and_gives_up_when_told(sim):
    params = read_params(sim["params"])
    port = _free_port()
    client = TrackingClient(make_online(params, "ekf", 0), protocol.default_sensor_devices(4), 4,
                            "127.0.0.1", port, give_up_s=20.0, backoff_s=(0.02, 0.2))
    out = {}
    th = threading.Thread(target=lambda: out.update(client.run()), daemon=True)
    th.start()
    time.sleep(0.5)  # a few refused attempts first
    for _attempt in range(5):  # the port was free a moment ago; pick another if it was taken
        try:
            server = ReplayServer(sim["log"], protocol.default_sensor_devices(4), port=port, rate_x=500.0,
                                  accept_timeout_s=20.0)
            break
        except OSError:
            port = _free_port()
            client.port = port
    threading.Thread(target=server.serve, daemon=True).start()
    th.join(JOIN_S)
    assert out["end"] == "EndOfLog" and out["rows"] == ROWS and out["connections"] == 1
    lone = TrackingClient(make_online(params, "ekf", 0), protocol.default_sensor_devices(4), 4,
                          "127.0.0.1", _free_port(), give_up_s=0.3, backoff_s=(0.02, 0.1))
    s = lone.run()
    assert s["end"] == "gave up" and s["rows"] == 0


def test_an_internal_error_still_writes_the_record_and_is_one_line(sim, tmp_path, monkeypatch, capsys):
    original = TrackingClient._row
    calls = []

    def failing(self, row, sock):
        calls.append(1)
        if len(calls) == 20:
            raise RuntimeError("simulated defect")
        return original(self, row, sock)

    monkeypatch.setattr(TrackingClient, "_row", failing)
    server, th, served = _serve(sim["log"], rate_x=200.0, linger_s=0.5, accept_timeout_s=3.0)
    rec = tmp_path / "rec"
    rc = main(["track", "--params", str(sim["params"]), "--connect", f"127.0.0.1:{server.port}",
               "--record", str(rec)])
    th.join(JOIN_S)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and "simulated defect" in err[-1] and "Traceback" not in "\n".join(err)
    log = read_insertion_log(rec / "log.csv", 4)
    _assert_rows_equal(log, sim["log"], slice(0, 19))


def test_5dof_axes_travel_in_the_z_column_and_are_recorded(sim, tmp_path):
    """A log with s<i>_u* axes: the replay sends them as the TRANSFORM's z column, the record
    keeps them (float32), and the UKF (which uses axes) gives the same live and offline."""
    log = sim["log"]
    rng = np.random.default_rng(3)
    u = rng.normal(size=log.sensors.shape) * 0.05 + [1.0, 0.0, 0.0]
    u /= np.linalg.norm(u, axis=2, keepdims=True)
    u[~log.valid] = np.nan
    u[10, 2] = np.nan  # an axis missing where the position is there
    with_axes = InsertionLog(log.t, log.lengths, log.sensors, log.valid, u)
    write_insertion_log(tmp_path / "log_u.csv", with_axes)
    sent = read_insertion_log(tmp_path / "log_u.csv", 4)
    server, th, served = _serve(sent, rate_x=200.0)
    rec = tmp_path / "rec"
    assert main(["track", "--params", str(sim["params"]), "--connect", f"127.0.0.1:{server.port}",
                 "--filter", "ukf", "--record", str(rec)]) == 0
    th.join(JOIN_S)
    got = read_insertion_log(rec / "log.csv", 4)
    _assert_rows_equal(got, sent, slice(None))
    assert got.directions is not None
    np.testing.assert_array_equal(np.isnan(got.directions), np.isnan(sent.directions))
    np.testing.assert_allclose(got.directions, sent.directions, atol=1e-6)
    assert main(["estimate", "--params", str(sim["params"]), "--log", str(rec / "log.csv"), "--filter", "ukf",
                 "--out", str(tmp_path / "offline.csv")]) == 0
    _assert_same_estimate(read_track(rec / "est.csv"), read_track(tmp_path / "offline.csv"))


def test_ctrl_c_stops_the_replay_server_cleanly(sim):
    proc = subprocess.Popen([sys.executable, "-m", "needlenav.cli", "track", "--serve-log",
                             str(sim["dir"] / "log.csv"), "--port", "0"],
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        line = proc.stderr.readline()  # "serving … on 127.0.0.1:PORT; waiting for a client"
        assert "waiting for a client" in line
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err
