"""Real-time factor of the closed loop in lockstep through the whole CAN stack (master,
CANopen PDOs, emulated CiA 402 drives, plant), against the direct loop of hil.science.sim measured in
the same run as the baseline.

Cases: virtual bus with the emulator pumped in the same thread (the default of an embedded
lockstep run), virtual bus with the emulator in its own thread, udp_multicast with the
emulator as a separate sim-target process. Targets: >= 10x on virtual, >= 3x on
udp_multicast across processes. Prints one JSON object on its last line.

  python benchmarks/bench_closed_loop_can.py [--cycles 2] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from hil.rig import rigconfig
from hil.rig import runner as rig


def one_run(table: dict, pumped: bool = True) -> dict:
    cfg = rigconfig.build(table)
    holder = {}

    def on_loop(loop):
        holder["loop"] = loop
        orig = loop.run

        def timed():
            t0 = time.perf_counter()
            r = orig()
            holder["wall"] = time.perf_counter() - t0
            return r

        loop.run = timed

    if not pumped:
        # keep the emulator thread: make the pump a no-op by hiding the embedded target
        orig_detach = None

        def on_target(emu):
            nonlocal orig_detach
            orig_detach = emu.detach
            emu.detach = lambda *a, **k: None
            emu.pump = lambda: 0

    out = rig.run_rig(
        cfg, out_dir=f"/tmp/bench-can-{os.getpid()}", log=lambda s: None, install_signals=False,
        on_loop=on_loop, on_target=None if pumped else on_target,
    )  # fmt: skip
    assert out.result.exit_code == 0, out.result.end_reason
    sim_s = out.result.cycles * cfg.loop.period_s
    return {
        "rtf": sim_s / holder["wall"],
        "us_per_cycle": 1e6 * holder["wall"] / out.result.cycles,
        "rmse_x_mm": out.summary["rmse_x_mm"],
    }


def direct_baseline(cycles: int) -> dict:
    from hil.control.laws import make_law
    from hil.robot import model, trajectory
    from hil.robot.plant import PlantOptions
    from hil.science import sim

    p = model.DeltaParams()
    ref = trajectory.PickAndPlace(p, 2.5, cycles=cycles).tabulate(1e-3)
    ctl = make_law("tvf_rise")
    sim.simulate(p, ref, ctl, PlantOptions())  # warm
    t0 = time.perf_counter()
    rec = sim.simulate(p, ref, make_law("tvf_rise"), PlantOptions())
    wall = time.perf_counter() - t0
    return {"rtf": len(rec) * 1e-3 / wall, "us_per_cycle": 1e6 * wall / len(rec)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-udp", action="store_true")
    a = ap.parse_args()
    base = {
        "loop": {"mode": "lockstep"},
        "trajectory": {"cycles": a.cycles},
        "telemetry": {"enabled": False},
    }
    cases = {
        "virtual_pumped": (dict(base, can={"interface": "virtual", "channel": "bench-p"}), True),
        "virtual_pumped_shared_torque": (
            dict(
                base, can={"interface": "virtual", "channel": "bench-s"}, drives={"layout": "shared_torque"}
            ),
            True,
        ),
        "virtual_thread": (dict(base, can={"interface": "virtual", "channel": "bench-t"}), False),
    }
    if not a.no_udp:
        udp = dict(base, can={"interface": "udp_multicast"}, rig={"target": "sim-target"})
        cases["udp_multicast_process"] = (dict(udp, drives={"layout": "shared_torque"}), True)
    results = {}
    for name, (table, pumped) in cases.items():
        runs = [one_run(table, pumped) for _ in range(a.repeat)]
        results[name] = {
            "rtf_median": statistics.median(r["rtf"] for r in runs),
            "us_per_cycle_median": statistics.median(r["us_per_cycle"] for r in runs),
            "rmse_x_mm": runs[0]["rmse_x_mm"],
        }
        print(name, results[name], flush=True)
    d = direct_baseline(a.cycles)
    results["direct_hil_sim"] = d
    for name in list(cases):
        results[name]["ratio_to_direct"] = results[name]["rtf_median"] / d["rtf"]
    results["targets"] = {
        "virtual_rtf>=10": results["virtual_pumped"]["rtf_median"] >= 10,
        "virtual_shared_rtf>=10": results["virtual_pumped_shared_torque"]["rtf_median"] >= 10,
        "udp_rtf>=3": results.get("udp_multicast_process", {}).get("rtf_median", 0) >= 3,
    }
    print(json.dumps(results))


if __name__ == "__main__":
    main()
