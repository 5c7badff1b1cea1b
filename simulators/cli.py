"""``armm-sim``: run a simulator on its own.

``armm-sim ur --model ur10 --host 127.0.0.2`` serves a simulated UR controller (RTDE 30004,
secondary interface 30002, dashboard 29999) on that address until interrupted; each arm needs an
address of its own, since UR's ports are fixed. ``armm-sim all --config config.yaml`` serves every
device that config's drivers point at — both UR controllers, the NatNet tracker (the arms' tool
bodies follow the simulated arms), the CID's servo on a pty, and the CiA 402 coil drive when its
bus reaches other processes (python-can ``virtual`` does not: use ``udp_multicast``) — for a daemon
started apart with the same file minus its ``simulation`` section. ``armm-sim ur-model`` runs the bare kinematic
controller model under a constant speedj and prints its state as JSON lines (ramping, speed
limits, protective stop).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from simulators.ur_controller import URControllerModel


def until_signalled(main) -> int:
    """Run ``main()`` until it ends or SIGINT / SIGTERM arrives. The handlers are the loop's own,
    so they work even where SIGINT is inherited as ignored (a background job of a non-interactive
    shell) and under supervisors that send SIGTERM."""
    import asyncio
    import contextlib
    import signal

    async def run() -> None:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, task.cancel)
        await main()

    with contextlib.suppress(KeyboardInterrupt, asyncio.CancelledError):
        asyncio.run(run())
    return 0


def _serve_ur(args: argparse.Namespace) -> int:
    import logging

    from planner.kinematics import ArmKinematics
    from simulators.ur import URPorts, URSimulator

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    kinematics = ArmKinematics(args.model)
    model = URControllerModel(args.model, np.array(args.q0), args.rate, kinematics.q_lower, kinematics.q_upper,
                              watchdog_s=1e9)  # a UR's speedj holds until the program stops it
    sim = URSimulator(model, args.host, URPorts(args.rtde_port, args.secondary_port, args.dashboard_port,
                                                args.realtime_port),
                      powered=args.powered, tcp_pose=lambda q: _pose6(kinematics, q))

    async def serve() -> None:
        await sim.start()  # listening before it says so: a caller may connect as soon as it reads the line
        print(json.dumps({"serving": args.host, "model": args.model, "rate_hz": args.rate,
                          "controller_version": ".".join(map(str, sim.version))}), flush=True)
        try:
            await sim.tick_forever()
        finally:
            await sim.stop()

    return until_signalled(serve)


def _serve_all(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    import yaml

    from drivers.base import ArmSpec
    from planner.se3 import transform_from_rotvec
    from simulators.embedded import EmbeddedSimulation

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    with open(args.config) as file:  # simulators read the file themselves: they may not import the daemon
        config = yaml.safe_load(file)
    tracking = config["tracking"]
    truth = (config.get("simulation") or {}).get("tracker_to_global") or tracking.get("tracker_to_global")
    sim = EmbeddedSimulation(np.array(truth if truth is not None else np.eye(4), dtype=float),
                             ur_processes=not args.ur_on_loop, ur_realtime_priority=args.ur_realtime_priority)
    served: dict[str, str] = {}

    def pose(section: dict, key: str) -> tuple:
        p = section.get(key, {})
        T = transform_from_rotvec(np.array(p.get("position_mm", p.get("offset_mm", [0, 0, 0])), dtype=float) * 1e-3,
                                  np.array(p.get("rotvec_rad", [0, 0, 0]), dtype=float))
        return tuple(map(tuple, T.tolist()))

    for name, arm in config["arms"].items():
        driver = arm["driver"]
        if driver.get("kind") != "ur":
            continue
        tool = arm.get("tool", {})
        spec = ArmSpec(name, arm["model"], float(arm.get("control_rate_hz", 500)), tuple(arm["initial_q_rad"]),
                       pose(arm, "base"), pose({"t": tool}, "t"), tuple(arm.get("joint_acceleration_limits_rad_s2",
                                                                               [3.0] * 6)), tool.get("body"))
        sim.serve_ur(spec, driver["host"], (driver.get("rtde_port", 30004), driver.get("secondary_port", 30002),
                                            driver.get("dashboard_port", 29999)))
        served[f"arm:{name}"] = driver["host"]
    tracker = tracking["driver"]
    if tracker.get("kind") == "natnet":
        options = (config.get("simulation") or {}).get("tracker") or {}
        sim.serve_natnet(tracker["server"], tracker.get("command_port", 1510), tracker.get("data_port", 1511),
                         tracker.get("rate_hz", 120.0), options,
                         tracker.get("multicast_group", "239.255.42.99") if tracker.get("multicast") else None)
        served["tracker"] = tracker["server"]
    coil = config["coil"]["driver"]
    if coil.get("kind") == "cia402" and coil.get("transport", "canopen") == "canopen":
        if coil.get("interface", "virtual") == "virtual":
            print(json.dumps({"note": "coil.driver uses python-can's virtual bus, which reaches no other process: "
                                      "not served here (use interface udp_multicast)"}), flush=True)
        else:
            sim.serve_amplifier(coil["interface"], coil.get("channel", "armm-coil"), coil.get("node_id", 1),
                                3.4, 0.15, 15.0, 16.0, 8.0, 200.0, port=coil.get("port"))
            served["amplifier"] = f"{coil['interface']}:{coil.get('channel')}"
    cid = config["cid"]["driver"]
    if cid.get("kind") == "dynamixel":
        sim.serve_cid(cid["port"], cid.get("servo_id", 1))
        served["cid"] = cid["port"]
    ultrasound = config.get("ultrasound") or {}
    scanner = (config.get("simulation") or {}).get("ultrasound")
    us_driver = ultrasound.get("driver") or {}
    if ultrasound.get("enabled") and scanner is not None and us_driver.get("kind") == "openigtlink":
        phantom = {k: tuple(scanner[k]) if isinstance(scanner[k], list) else scanner[k]
                   for k in ("phantom_size_mm", "tube_center_mm", "tube_inner_radius_mm") if k in scanner}
        sim.serve_ultrasound(us_driver["host"], us_driver.get("port", 18944), scanner.get("rate_hz", 20.0),
                             ultrasound.get("arm", "ur5"), {"frequency_mhz": scanner.get("frequency_mhz", 7.5)},
                             {{"phantom_size_mm": "size_mm"}.get(k, k): v for k, v in phantom.items()},
                             {"phantom_body": scanner.get("phantom_body", "PHANTOM"),
                              "entry_mm": scanner.get("entry_mm", 20.0),
                              "gear_radius_mm": cid.get("gear_radius_mm", 10.0)},
                             ultrasound.get("image_to_probe"), us_driver.get("device", "Image"))
        served["ultrasound"] = f"{us_driver['host']}:{us_driver.get('port', 18944)}"

    async def serve() -> None:
        runner = asyncio.create_task(sim.run())
        await sim.wait_ready()
        print(json.dumps({"serving": served}), flush=True)
        await runner

    return until_signalled(serve)


def _serve_one(args: argparse.Namespace) -> int:
    """``armm-sim tracker|amplifier|cid``: one device on its own (a tracker streams an empty room)."""
    import asyncio
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    device = None
    if args.device == "tracker":
        from simulators.tracker import NatNetSimulator

        device = NatNetSimulator(lambda t: (), args.host, args.command_port, args.data_port, args.rate)
        served = f"{args.host}:{args.command_port}"
    elif args.device == "amplifier":
        from simulators.amplifier import CoilDriveSimulator

        device = CoilDriveSimulator(args.interface, args.channel, args.node_id, args.resistance, args.inductance)
        served = f"{args.interface}:{args.channel} node {args.node_id}"
    else:
        from simulators.cid import MX64Simulator

        device = MX64Simulator(args.servo_id, args.link)
        served = args.link

    async def serve() -> None:
        if args.device == "tracker":
            await device.start()
        else:
            device.start()
        print(json.dumps({"serving": served, "device": args.device}), flush=True)
        try:
            if args.device == "tracker":
                await device.tick_forever()
            else:
                await asyncio.Future()
        finally:
            if args.device == "tracker":
                await device.stop()
            else:
                device.stop()

    return until_signalled(serve)


def _survey(args: argparse.Namespace) -> int:
    import dataclasses
    from pathlib import Path

    from planner.magnetics import CoilModel, synthetic_field_map

    model = CoilModel()
    x = np.arange(args.x_mm[0], args.x_mm[1] + 1e-9, args.x_mm[2])
    z = np.arange(args.z_mm[0], args.z_mm[1] + 1e-9, args.z_mm[2])
    rows = synthetic_field_map(model, x, z, args.noise_mt, args.relative_noise, args.seed)
    header = (f"# ARMM coil current-to-field map at 1 A on the coil's xz plane (z from the front face), synthetic: "
              f"armm-sim field-map from planner.magnetics.CoilModel {dataclasses.asdict(model)}; teslameter noise "
              f"{args.noise_mt} mT + {args.relative_noise * 100:g} % of |B|, seed {args.seed}. A lab replaces this "
              f"file with its own survey.\nx_mm,z_mm,bx_mT,by_mT,bz_mT")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(out, rows, delimiter=",", fmt="%.6g", header=header, comments="")
    print(json.dumps({"written": str(out), "points": len(rows)}))
    return 0


def _pose6(kinematics, q: np.ndarray) -> list[float]:
    from planner.se3 import matrix_to_rotvec

    T = kinematics.forward(q)
    return [*T[:3, 3].tolist(), *matrix_to_rotvec(T[:3, :3]).tolist()]


def _run_ur(args: argparse.Namespace) -> int:
    model = URControllerModel(args.model, np.array(args.q0), args.rate, watchdog_s=args.duration + 1.0)
    model.speedj(np.array(args.qd), args.acceleration)
    ticks = int(args.duration * args.rate)
    every = max(1, int(args.rate / args.print_hz))
    start = time.monotonic()
    for k in range(1, ticks + 1):
        state = model.tick()
        if k % every == 0 or state.protective_stop:
            print(json.dumps({"t_s": round(state.time_s, 4), "q_rad": state.q.round(5).tolist(),
                              "qd_rad_s": state.qd.round(5).tolist(), "protective_stop": state.protective_stop,
                              "reason": model.protective_stop_reason}), flush=True)
        if state.protective_stop:
            return 1
        if args.realtime:
            time.sleep(max(0.0, start + k / args.rate - time.monotonic()))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="armm-sim", description="Run an ARMM simulator on its own.")
    sub = parser.add_subparsers(dest="device", required=True)
    serve = sub.add_parser("ur", help="a simulated UR controller: RTDE, secondary interface, dashboard")
    serve.add_argument("--model", choices=["ur5", "ur10"], default="ur10")
    serve.add_argument("--host", default="127.0.0.2", help="address to serve on (one per simulated arm)")
    serve.add_argument("--rate", type=float, default=500.0, help="controller rate, Hz (125 CB3, 500 e-Series)")
    serve.add_argument("--q0", type=float, nargs=6, default=[0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
    serve.add_argument("--powered", action="store_true", help="start powered with the brakes released")
    serve.add_argument("--rtde-port", type=int, default=30004)
    serve.add_argument("--secondary-port", type=int, default=30002)
    serve.add_argument("--dashboard-port", type=int, default=29999)
    serve.add_argument("--realtime-port", type=int, default=30003)
    tracker = sub.add_parser("tracker", help="a NatNet server (an empty room: `all` streams the arms' tools)")
    tracker.add_argument("--host", default="127.0.0.4")
    tracker.add_argument("--command-port", type=int, default=1510)
    tracker.add_argument("--data-port", type=int, default=1511)
    tracker.add_argument("--rate", type=float, default=120.0)
    amplifier = sub.add_parser("amplifier", help="a CiA 402 coil drive on a python-can bus (not 'virtual': "
                                                 "that bus reaches no other process)")
    amplifier.add_argument("--interface", default="udp_multicast")
    amplifier.add_argument("--channel", default="239.74.163.2")
    amplifier.add_argument("--node-id", type=int, default=1)
    amplifier.add_argument("--resistance", type=float, default=3.4)
    amplifier.add_argument("--inductance", type=float, default=0.15)
    cid = sub.add_parser("cid", help="the CID's MX-64(2.0) on a pty; --link makes PATH a symlink to it")
    cid.add_argument("--link", required=True)
    cid.add_argument("--servo-id", type=int, default=1)
    every = sub.add_parser("all", help="every device a config file's drivers point at, in this one process")
    every.add_argument("--config", default="config.yaml")
    every.add_argument("--ur-on-loop", action="store_true",
                       help="tick the UR controllers on this process's loop (default: a process each, as real ones)")
    every.add_argument("--ur-realtime-priority", type=int, default=0, metavar="N",
                       help="run each UR controller process at SCHED_FIFO N (1-99), as a real controller's loop is "
                            "real-time (default 0: normal priority; refused without CAP_SYS_NICE, then logged)")
    ur = sub.add_parser("ur-model", help="the kinematic UR controller model under a constant speedj")
    ur.add_argument("--model", choices=["ur5", "ur10"], default="ur10")
    ur.add_argument("--rate", type=float, default=500.0, help="controller rate, Hz (125 CB3, 500 e-Series)")
    ur.add_argument("--q0", type=float, nargs=6, default=[0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
    ur.add_argument("--qd", type=float, nargs=6, default=[0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    ur.add_argument("--acceleration", type=float, default=1.0)
    ur.add_argument("--duration", type=float, default=2.0)
    ur.add_argument("--print-hz", type=float, default=10.0)
    ur.add_argument("--realtime", action="store_true", help="pace the ticks on the wall clock")
    survey = sub.add_parser("field-map", help="survey the physical coil model at 1 A on its xz plane, as a "
                                              "teslameter would: the CSV config.yaml's catheter.field_map names")
    survey.add_argument("--out", default="armm_server/data/coil_field_map_1A.csv")
    survey.add_argument("--x-mm", type=float, nargs=3, default=[-100.0, 100.0, 10.0], metavar=("FROM", "TO", "STEP"))
    survey.add_argument("--z-mm", type=float, nargs=3, default=[10.0, 200.0, 5.0], metavar=("FROM", "TO", "STEP"))
    survey.add_argument("--noise-mt", type=float, default=0.02, help="teslameter noise, σ per component")
    survey.add_argument("--relative-noise", type=float, default=0.002, help="… plus this share of |B|")
    survey.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.device == "field-map":
        return _survey(args)
    if args.device == "ur":
        return _serve_ur(args)
    if args.device == "ur-model":
        return _run_ur(args)
    if args.device == "all":
        return _serve_all(args)
    if args.device in ("tracker", "amplifier", "cid"):
        return _serve_one(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
