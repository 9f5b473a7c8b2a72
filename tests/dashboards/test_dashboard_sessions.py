"""Issue 12, item 6: a router and a dashboard keep no memory per telemetry session that comes
and goes (Zenoh's shared-memory transport off). Real processes, real Zenoh sessions on
127.0.0.1, RSS read from /proc."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from hil.ports import free_tcp_port
from hil.telemetry.zenoh_config import ZenohOptions
from tests.dashboards.helpers import open_publisher, synthetic_run
from tests.dashboards.test_dashboard_join import CLI, dashboard, finish
from tests.dashboards.test_dashboard_live import paced, wait_until

pytestmark = pytest.mark.timeout(90)


# ----------------------------------------------------------------------------- sessions
def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(ln.split()[1]) / 1024.0 for ln in f if ln.startswith("VmRSS:"))


def test_router_and_dashboard_keep_no_memory_per_telemetry_session(tmp_path):
    # Zenoh's shared-memory transport (on by default) mapped a 16 MiB pool per session that
    # sent data: +16-19 MB in the router and in the dashboard for each run that came and went
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [sys.executable, "-c", CLI, "router", "--listen", ep, "--duration", "80"],
        stderr=subprocess.PIPE,
        text=True,
    )
    dash = None
    try:
        assert "listening on" in router.stderr.readline()
        dash = dashboard(port, "--rig", "sessions", "--save", str(tmp_path / "s.rrd"), "--duration", "80")
        rec = synthetic_run(1000, seed=3)
        rss = []
        for _ in range(4):
            pub = open_publisher(ZenohOptions(mode="client", connect=(ep,), listen=()), "sessions")
            assert wait_until(pub.has_subscribers, 40.0, pub)
            paced(pub, rec, 0, 500)
            pub.close()
            time.sleep(0.8)
            rss.append((_rss_mb(dash.pid), _rss_mb(router.pid)))
        summary, _err = finish(dash)
    finally:
        if dash is not None and dash.poll() is None:
            dash.kill()
        router.send_signal(signal.SIGINT)
        router.wait(timeout=20)
    assert summary["rows"] == 4 * 500 and summary["restarts"] == 3, summary
    # after the first session (start-up), each further one may cost a little, not 16 MB
    for who in (0, 1):
        per_session = (rss[-1][who] - rss[0][who]) / (len(rss) - 1)
        assert per_session < 4.0, (who, rss)
