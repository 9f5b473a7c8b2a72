"""A service's telemetry on real Zenoh -> `hil dashboard --save` in its own process -> the .rrd
read back: each job drawn with its law, even when its job_start event comes after its first
rows (events and telemetry are separate keys, nothing orders them between each other).

TODO(issue 21): publish through the TelemetryPublisher once it speaks schema 4.
"""

from __future__ import annotations

import json
import signal
import time

import pytest

from dashboards import blueprint as bp
from hil.control.laws import make_law
from hil.ports import free_tcp_port
from tests.dashboards.helpers import column, read_rrd, texts
from tests.dashboards.service_helpers import Job, ZenohService, service_run, service_schema
from tests.dashboards.test_dashboard_live import start_dashboard
from tests.dashboards.test_law_panels import SlidingPD
from tests.dashboards.test_service_dashboard import check_law_series

pytestmark = pytest.mark.timeout(90)
LATE_S = 0.3  # the second job_start comes this long after the job's first rows


def test_live_service_jobs_commands_and_a_late_job_start(tmp_path):
    rise, user = make_law("rise").declaration(), SlidingPD().declaration()
    run = service_run(
        [
            Job(rise, 600, changes={300: {"alpha1": 400.0}}, hold_after=100,
                commands=[(400, "refused", {"set": {"alpha1": -1.0}}, "alpha1: -1 is out of range")]),
            Job(user, 500, changes={250: {"kd": 3.0}}),
        ],
        hold_before=100,
        seed=9,
    )  # fmt: skip
    rec, n = run.rec, len(run.rec)
    port, rig = free_tcp_port(), "service1"
    pub = ZenohService(rig, port, service_schema(rec.dtype, None))  # starting: no law yet
    rrd = tmp_path / "service.rrd"
    proc = start_dashboard(rig, port, rrd)
    k_user = run.spans[2][0]
    late = [e for e in run.events if e["kind"] == "job_start" and e["job"] == 2]
    try:
        t_end = time.monotonic() + 30
        while not pub.has_dashboard():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < t_end, "the dashboard never subscribed"
            time.sleep(0.01)
        time.sleep(0.3)  # its events and schema subscribers come right after
        events = [e for e in run.events if e not in late]
        k = 0
        for k_next in sorted({e["k"] for e in events} | {k_user + 100, n}):
            pub.rows(rec, k, k_next)
            if k_next == k_user + 100:
                time.sleep(LATE_S)
                pub.put_schema(service_schema(rec.dtype, user))  # re-put with the job's law
                pub.event(late[0])
            for e in events:
                if e["k"] == k_next:
                    if e["kind"] == "job_start":
                        pub.put_schema(service_schema(rec.dtype, e["law"]))
                    pub.event(e)
            k = k_next
        pub.rows(rec, k, n)
        time.sleep(1.5)  # the dashboard flushes every 0.1 s; rows of an unknown job wait 1 s at most
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        pub.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["rows"] == n and summary["lost_rows"] == 0, summary
    assert summary["schema_version"] == 4 and summary["bad_events"] == 0, summary
    assert summary["laws"] == [None, "rise", "sliding_pd"] and summary["gains"] == ["kp", "kd", "lam"], (
        summary
    )
    assert summary["jobs_started"] == 2 and summary["jobs_ended"] == 2 and summary["commands"] == 5, summary
    ents = read_rrd(rrd)
    check_law_series(ents, run, "diag")  # the late job's first 100 rows too: with its own law
    check_law_series(ents, run, "gains")
    k0 = run.spans[1][0]
    e = ents["/gains_in_force/alpha1"]
    at = dict(zip(e["cycle"].tolist(), column(e, "Scalars:scalars", (1,))[:, 0], strict=True))
    assert (at[k0 + 299], at[k0 + 300]) == (360.0, 400.0)
    assert ents[f"/{bp.COMMAND_MARKS}/refused"]["cycle"].tolist() == [k0 + 400]
    assert ents["/gains_in_force/alpha1/refused"]["cycle"].tolist() == [k0 + 400]
    assert any(t.startswith("job 2 started at cycle") for t in texts(ents[f"/{bp.JOBS_LOG}"]))
