"""Telemetry of a real run: a lockstep run over CAN (embedded emulator, virtual bus) with
telemetry on and `hil dashboard --save` in its own process. The recording read back holds
every entity of the blueprint with the run record's values and no gap; killing the
dashboard mid-run leaves the loop unaffected; with no router reachable the loop runs and
says telemetry is off; `status` answers during a run."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from hil.data import runlog
from hil.ports import free_tcp_port
from hil.rig import rigconfig
from hil.rig import runner as rig
from tests.dashboards.helpers import read_rrd
from tests.dashboards.test_logger_and_replay import check_recording

CLI = "import sys; from hil.cli import main; sys.exit(main())"


def cfg_for(vchannel, telemetry, cycles=1):
    return rigconfig.build(
        {
            "rig": {"name": "tel"},
            "loop": {"mode": "lockstep", "settle_s": 0.2, "hold_s": 0.1},
            "trajectory": {"cycles": cycles},
            "can": {"interface": "virtual", "channel": vchannel},
            "telemetry": telemetry,
        }
    )


def start_dashboard(port, rrd):
    argv = [
        sys.executable,
        "-c",
        CLI,
        "dashboard",
        "--rig",
        "tel",
        "--connect-zenoh",
        f"tcp/127.0.0.1:{port}",
    ]
    argv += ["--save", str(rrd), "--duration", "120", "--quiet"]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def test_recording_of_a_run_equals_its_record(vchannel, tmp_path):
    port = free_tcp_port()
    rrd = tmp_path / "run.rrd"
    dash = start_dashboard(port, rrd)
    try:
        cfg = cfg_for(vchannel, {"listen": [f"tcp/127.0.0.1:{port}"]})
        out = rig.run_rig(
            cfg,
            out_dir=tmp_path,
            run_id="tel",
            log=lambda s: None,
            install_signals=False,
            wait_for_subscriber_s=30,
        )
        time.sleep(1.0)  # the dashboard flushes every 0.1 s
    finally:
        so, se = stop(dash)
    assert out.result.exit_code == 0, out.result.end_reason
    assert dash.returncode == 0, se
    summary = json.loads(so.strip().splitlines()[-1])
    rec, meta = runlog.read_run(out.record_path)
    assert summary["rows"] == len(rec) and summary["lost_rows"] == 0, summary
    diagnostics = runlog.diagnostics_of(meta)  # the run's law's, drawn from the schema it published
    assert summary["diagnostics"] == [d["name"] for d in diagnostics]
    # every blueprint entity, every cycle where it has a value, the record's values
    check_recording(read_rrd(rrd), rec, diagnostics)
    assert out.telemetry["enabled"] and out.telemetry.get("failed_puts", 0) == 0


def test_killing_the_dashboard_mid_run_leaves_the_loop_unaffected(vchannel, tmp_path):
    port = free_tcp_port()
    dash = start_dashboard(port, tmp_path / "killed.rrd")
    killed = {}

    def cycle_hook(k):
        if k == 800:
            dash.kill()
            killed["at"] = k

    try:
        cfg = cfg_for(vchannel, {"listen": [f"tcp/127.0.0.1:{port}"]}, cycles=2)
        out = rig.run_rig(
            cfg,
            out_dir=tmp_path,
            run_id="killed",
            log=lambda s: None,
            install_signals=False,
            cycle_hook=cycle_hook,
            wait_for_subscriber_s=30,
        )
    finally:
        stop(dash)
    assert killed["at"] == 800
    assert out.result.exit_code == 0 and out.result.counters["overruns"] == 0, out.result.end_reason
    rec, _ = runlog.read_run(out.record_path)
    assert len(rec) == out.result.cycles and np.array_equal(rec["cycle"], np.arange(len(rec)))


def test_no_router_reachable_the_loop_runs_and_says_telemetry_is_off(vchannel, tmp_path):
    port = free_tcp_port()  # nothing listens there
    lines = []
    cfg = cfg_for(vchannel, {"mode": "client", "listen": [], "connect": [f"tcp/127.0.0.1:{port}"]})
    out = rig.run_rig(cfg, out_dir=tmp_path, run_id="norouter", log=lines.append, install_signals=False)
    assert out.result.exit_code == 0, out.result.end_reason
    assert any(line.startswith("telemetry off:") and "router" in line for line in lines), lines
    assert out.telemetry["enabled"] is False


def test_status_answers_during_a_run(vchannel, tmp_path):
    import zenoh

    from hil.telemetry.zenoh_config import ZenohOptions, build_config_json5

    port = free_tcp_port()
    answers = []
    started = threading.Event()

    def on_loop(loop):
        started.set()

    def ask():
        started.wait(30)
        # client_of: multicast scouting and gossip off, one explicit loopback endpoint
        opts = ZenohOptions.client_of(f"tcp/127.0.0.1:{port}", rig="tel")
        with zenoh.open(zenoh.Config.from_json5(build_config_json5(opts))) as s:
            t_end = time.monotonic() + 20
            while time.monotonic() < t_end and not answers:
                for reply in s.get("hil/tel/status", timeout=2.0):
                    if reply.ok is not None:
                        answers.append(json.loads(reply.ok.payload.to_bytes()))
                time.sleep(0.05)

    th = threading.Thread(target=ask)
    th.start()
    cfg = cfg_for(vchannel, {"listen": [f"tcp/127.0.0.1:{port}"]}, cycles=6)
    out = rig.run_rig(
        cfg, out_dir=tmp_path, run_id="status", log=lambda s: None, install_signals=False, on_loop=on_loop
    )
    th.join(30)
    assert out.result.exit_code == 0
    assert answers, "no status answer during the run"
    st = answers[0]
    assert st["cycle"] >= 0 and st["state"] in ("enable", "approach", "track", "hold", "ramp_down", "disable")
    assert "statusword" in st and "rmse_x_mm_running" in st
