"""Bad input through the real command line, each in its own process: configs (wrong types,
missing and unknown keys, out-of-range gains and limits, inconsistent sections, a trajectory
outside the workspace or beyond the torque limits), command-line arguments, an unreachable
bus, a drive with the wrong identity, a run record that is truncated or not ours. Each must
give a message naming the problem, a non-zero exit code, no traceback, and lose nothing:
no run record or live file is left behind by a run refused before it started, and a bad run
record given to `hil report` is left as it was."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hil.data import runlog
from hil.rig import rigconfig
from hil.rig import runner as rig
from tests.forkrun import Command, run_forked

ROOT = Path(__file__).resolve().parents[2]
GOOD = "[telemetry]\nenabled = false\n[trajectory]\ncycles = 1\n[loop]\nsettle_s = 0.2\nhold_s = 0.1\n"


@dataclass(frozen=True)
class Bad:
    id: str
    argv: tuple[str, ...]  # {cfg}, {out}, {run} are filled in
    code: int
    says: tuple[str, ...]
    config: str = GOOD  # written to {cfg}
    prog: str = "hil"


RUN = ("run", "--config", "{cfg}", "--out", "{out}")
RUN_LS = (*RUN, "--lockstep")
CASES = [
    # ---- configuration: every message names the key path, and the range where there is one
    Bad(
        "wrong type",
        RUN,
        2,
        ("loop.period_s: expected a number in [0.0001, 0.1], got string 'fast'",),
        GOOD.replace("[loop]\n", '[loop]\nperiod_s = "fast"\n'),
    ),
    Bad(
        "unknown key",
        RUN,
        2,
        ("safety.torque_limit: unknown key; did you mean 'torque_limit_nm'?",),
        GOOD + "[safety]\ntorque_limit = 10.0\n",
    ),
    Bad("unknown section", RUN, 2, ("saftey: unknown section; did you mean 'safety'?",), GOOD + "[saftey]\n"),
    Bad(
        "missing key",
        RUN,
        2,
        ("telemetry: connect: client mode needs the router's endpoint",),
        '[telemetry]\nmode = "client"\n',
    ),
    Bad("missing file", ("run", "--config", "{out}/nothing.toml"), 2, ("nothing.toml: no such config file",)),
    Bad(
        "toml syntax", ("run", "--config", "{cfg}"), 2, ("TOML syntax error at line 1",), "[loop\nmode = 1\n"
    ),
    Bad(
        "gain out of range",
        RUN,
        2,
        ("controller.tvf_rise.ks0: -1 is out of range, accepted a number in [0, 1000]",),
        GOOD + "[controller.tvf_rise]\nks0 = -1.0\n",
    ),
    Bad(
        "limit out of range",
        RUN,
        2,
        ("safety.torque_limit_nm: 5000 is out of range, accepted a number in [0, 1000]",),
        GOOD + "[safety]\ntorque_limit_nm = 5000.0\n",
    ),
    Bad(
        "inconsistent limits",
        RUN,
        2,
        ("safety.joint_min_rad (1.0) must be < joint_max_rad (0.5)",),
        GOOD + "[safety]\njoint_min_rad = 1.0\njoint_max_rad = 0.5\n",
    ),
    Bad(
        "inconsistent sections",
        RUN,
        2,
        ("drives.period_s (0.002) must equal loop.period_s (0.001)",),
        GOOD + "[drives]\nperiod_s = 0.002\n",
    ),
    Bad(
        "bad fault spec",
        RUN,
        2,
        ("emulator.faults: inject[0] 'los:rate=1': unknown fault kind 'los'; did you mean 'loss'?",),
        GOOD + '[emulator.faults]\ninject = ["los:rate=1"]\n',
    ),
    # ---- refused before anything moves (checked before the bus is even opened)
    Bad(
        "trajectory outside the workspace",
        RUN,
        2,
        ("trajectory refused before anything moves",),
        GOOD.replace("cycles = 1", "cycles = 1\nlength_m = 0.9"),
    ),
    Bad(
        "trajectory beyond the torque limit",
        RUN,
        2,
        ("trajectory refused before anything moves", "above the 23.0 N m torque limit"),
        GOOD.replace("cycles = 1", "cycles = 1\naccel_g = 10.0") + "[emulator]\npayload_kg = 5.0\n",
    ),
    Bad("layout does not fit the bus", RUN, 2, ("PDO layout refused",), GOOD + "[can]\nbitrate = 125000\n"),
    # ---- command-line arguments
    Bad("no --config", ("run",), 2, ("the following arguments are required: --config",)),
    Bad(
        "bad --cycles",
        ("run", "--config", "{cfg}", "--cycles", "0", "--out", "{out}"),
        2,
        ("--cycles: 0 is outside [1, 10000]",),
    ),
    Bad(
        "bad --controller",
        ("run", "--config", "{cfg}", "--controller", "lqr"),
        2,
        ("unknown controller 'lqr'", "hil controllers"),
    ),
    Bad("unknown command", ("rnu",), 2, ("invalid choice: 'rnu'",)),
    Bad(
        "hil faults bad case",
        ("faults", "--out", "{out}", "--only", "stuck drvie"),
        2,
        ("unknown fault case 'stuck drvie'; did you mean 'stuck drive'?",),
    ),
    Bad(
        "sim-target bad fault",
        ("--config", "{cfg}", "--fault", "glitch:node=1"),
        2,
        ("--fault 'glitch:node=1': glitch: give the spike",),
        '[can]\ninterface = "virtual"\n',
        "sim-target",
    ),
    Bad(
        "sim-target no config", (), 2, ("the following arguments are required: --config",), prog="sim-target"
    ),
    # ---- the bus cannot be reached: a clear error, exit code 3 (bring-up class), nothing recorded
    Bad(
        "socketcan on this kernel",
        RUN_LS,
        3,
        ("cannot open the CAN bus", "this kernel has no SocketCAN"),
        GOOD + '[can]\ninterface = "socketcan"\nchannel = "vcan0"\n',
    ),
    Bad(
        "unknown interface",
        RUN_LS,
        3,
        ("cannot open CAN bus interface='nosuchbus'", "python-can knows:"),
        GOOD + '[can]\ninterface = "nosuchbus"\n',
    ),
    Bad(
        "multicast group leaving the host",
        RUN_LS,
        3,
        ("udp_multicast group ff15::1 is not interface-local",),
        GOOD + '[can]\ninterface = "udp_multicast"\nchannel = "ff15::1"\n',
    ),
    # ---- a device that answers SDO with another identity
    Bad(
        "wrong vendor id",
        RUN_LS,
        3,
        (
            "bring-up of node 1 failed at step 'identity', object 0x1018",
            "vendor_id (0x1018:01) is 0x00D17A00, expected 0x12345678",
        ),
        GOOD + "[drives]\nvendor_id = 0x12345678\n",
    ),
    Bad(
        "wrong product code",
        RUN_LS,
        3,
        ("product_code (0x1018:02) is 0x00000402, expected 0x00000999",),
        GOOD + "[drives]\nproduct_code = 0x999\n",
    ),
    # ---- run records that are truncated or not ours (filled in by the records fixture)
    Bad(
        "record truncated",
        ("report", "{run}truncated.parquet"),
        2,
        ("not a readable Parquet file (truncated or another format)",),
    ),
    Bad(
        "record not ours",
        ("report", "{run}foreign.parquet"),
        2,
        ("a Parquet file but not a Delta HIL run record",),
    ),
    Bad("record not parquet", ("report", "{run}text.parquet"), 2, ("not a readable Parquet file",)),
    Bad(
        "record of another schema",
        ("report", "{run}schema.parquet"),
        2,
        ("record schema version 999, this software reads version",),
    ),
    Bad("record rows missing", ("report", "{run}short.parquet"), 2, ("but the metadata says",)),
    Bad("record missing", ("report", "{run}nothing.parquet"), 2, ("no such run file",)),
]


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def records(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    """A real run record, and bad ones made from it; their hashes before `hil report`."""
    d = tmp_path_factory.mktemp("records")
    cfg = rigconfig.build(
        {
            "loop": {"mode": "lockstep", "settle_s": 0.2, "hold_s": 0.1},
            "can": {"interface": "virtual", "channel": f"bad-input-{os.getpid()}"},
            "trajectory": {"cycles": 1},
            "telemetry": {"enabled": False},
        }
    )
    good = rig.run_rig(cfg, out_dir=d, run_id="good", log=lambda s: None, install_signals=False).record_path
    data = good.read_bytes()
    (d / "truncated.parquet").write_bytes(data[: len(data) // 2])
    pq.write_table(pa.table({"x": [1, 2, 3]}), d / "foreign.parquet")
    (d / "text.parquet").write_text("cycle,q\n0,0.1\n")
    recs, meta = runlog.read_run(good)
    table = pq.read_table(good)
    import json

    m = dict(meta, record_schema_version=999)
    other = table.replace_schema_metadata({runlog.META_KEY: json.dumps(m).encode()})
    pq.write_table(other, d / "schema.parquet")
    pq.write_table(table.slice(0, len(recs) - 10), d / "short.parquet")  # metadata still says all
    return d, {p.name: _sha(p) for p in d.glob("*.parquet")}


# Imported once by the warm interpreter the cases are forked from (tests/forkrun.py): what
# `hil run` and `sim-target` import before they read their configuration.
PRELOAD = ("hil.cli", "hil.rig.rigconfig", "hil.rig.runner", "hil.commands.report", "sim_target.cli")


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory, records) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    """Every case as `python -m hil|sim_target ARGS` in a process of its own, forked from one
    warm interpreter (tests/forkrun.py: each case pays for its own work, not for the imports)."""
    rec_dir, _ = records
    base = tmp_path_factory.mktemp("cli")
    commands, outs = [], {}
    for case in CASES:
        d = base / case.id.replace(" ", "-")
        d.mkdir()
        cfg = d / "rig.toml"
        cfg.write_text(case.config)
        outs[case.id] = out = d / "out"
        argv = [a.format(cfg=cfg, out=out, run=f"{rec_dir}/") for a in case.argv]
        mod = "hil" if case.prog == "hil" else "sim_target"
        commands.append(Command(case.id, mod, argv, d / "console"))
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    done = run_forked(commands, PRELOAD, cwd=ROOT, env=env, jobs=2, timeout_s=120)
    return {c.id: (done[c.id], outs[c.id]) for c in CASES}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_gives_a_clear_message_and_a_non_zero_exit_code(case: Bad, outcomes, records) -> None:
    p, out = outcomes[case.id]
    text = p.stdout + p.stderr
    assert p.returncode == case.code, text
    for s in case.says:
        assert s in text, text
    assert "Traceback" not in text
    # nothing half-made: a refused run leaves no run record and no live file behind
    if out.exists():
        left = [f for f in out.rglob("*") if f.suffix in (".parquet", ".npy", ".json")]
        assert not left, left
    # a bad record given to `hil report` is not touched, and no plots were written for it
    rec_dir, before = records
    assert {p.name: _sha(p) for p in rec_dir.glob("*.parquet")} == before
    assert not list(rec_dir.glob("*.png"))


def test_the_good_record_still_reports(records) -> None:
    rec_dir, _ = records
    p = subprocess.run(
        [sys.executable, "-m", "hil", "report", str(rec_dir / "good.parquet"), "--no-plots"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert p.returncode == 0, p.stderr
    assert "end reason: completed" in p.stdout and "RMSE_x" in p.stdout
