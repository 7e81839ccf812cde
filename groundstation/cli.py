"""The ``groundstation`` command line.

Subcommands that later work fills in say so and exit with status 2; they never pretend to run.
Bad arguments (a negative step size, an unknown subcommand, a non-finite number) give a one-line
error naming the value, and status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence

from control.params import ParameterError
from groundstation import __version__

#: Subcommands that exist in the interface but are not built yet, with what they will do.
NOT_BUILT: dict[str, str] = {
    "sim": "fly the simulated scenario through the full pipeline (ground station service)",
    "fly": "fly real Crazyflies with OptiTrack (ground station service)",
    "replay": "replay an MCAP flight log through the pipeline",
    "mocap-monitor": "show what a NatNet server streams (rigid bodies, rate, latency)",
}


def positive_seconds(text: str) -> float:
    """argparse type: a positive finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a positive finite number of seconds, got {text!r}")
    return value


def fraction(text: str) -> float:
    """argparse type: a number in [0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {text!r}") from None
    if not math.isfinite(value) or not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {text!r}")
    return value


def non_negative(text: str) -> float:
    """argparse type: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not math.isfinite(value) or value < 0.0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def drone_counts(text: str) -> list[int]:
    """argparse type: comma-separated positive drone counts, e.g. ``1,10,50``."""
    try:
        counts = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated drone counts such as 1,10,50, got {text!r}") from None
    if not counts or any(c < 1 or c > 1000 for c in counts):
        raise argparse.ArgumentTypeError(f"drone counts must be between 1 and 1000, got {text!r}")
    return counts


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="groundstation",
        description="Ground station for Crazyflie quadcopters: OptiTrack + Crazyradio, "
                    "sliding-mode control, Kalman filters, MPC, and a simulated back end.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    for name, what in NOT_BUILT.items():
        p = sub.add_parser(name, help=f"{what} [not built yet]", add_help=True)
        p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

    serve = sub.add_parser("serve-sim", help="serve simulated Crazyflies over UDP (cflib udp:// "
                                             "URIs) until Ctrl-C")
    serve.add_argument("--drones", type=int, default=1, help="how many (1..10, default 1)")
    serve.add_argument("--base-port", type=int, default=19850,
                       help="UDP port of the first drone (default 19850; the next ones follow)")
    serve.add_argument("--seed", type=int, default=0, help="random seed of the simulation")
    serve.add_argument("--raw-pwm", action="store_true",
                       help="thrust as raw PWM duty (the thesis's 2018 firmware) instead of the "
                            "current battery-compensated thrust")
    serve.add_argument("--kalman", action="store_true",
                       help="boot with the Kalman estimator (stabilizer.estimator=2)")
    serve.add_argument("--loss", type=fraction, default=0.0,
                       help="injected packet loss per direction, 0..1 (default 0)")
    serve.add_argument("--latency-ms", type=non_negative, default=0.0,
                       help="injected one-way latency in ms (default 0)")
    serve.add_argument("--duration", type=positive_seconds, default=None,
                       help="stop after this many seconds (default: run until Ctrl-C)")
    serve.add_argument("--status-period", type=positive_seconds, default=5.0,
                       help="seconds between status lines (default 5)")

    demo = sub.add_parser("physics-demo", help="run the Crazyflie 2.0 physics checks headless and "
                                               "print a summary (the default `make run` for now)")
    demo.add_argument("--step", type=positive_seconds, default=1e-3,
                      help="physics step in seconds (default 0.001)")
    demo.add_argument("--integrator", choices=("rk4", "rk5"), default="rk4")

    bench = sub.add_parser("bench", help="benchmarks that print figures and write JSON")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    bsim = bench_sub.add_parser("sim", help="real-time factor of the lockstep physics simulator")
    bsim.add_argument("--drones", type=drone_counts, default=[1, 10, 50],
                      help="comma-separated fleet sizes (default 1,10,50)")
    bsim.add_argument("--step", type=positive_seconds, default=1e-3,
                      help="physics step in seconds (default 0.001, i.e. 1 kHz)")
    bsim.add_argument("--seconds", type=positive_seconds, default=2.0,
                      help="wall time to measure each fleet size for (default 2)")
    bsim.add_argument("--integrator", choices=("rk4", "rk5"), default="rk4")
    bsim.add_argument("--backend", choices=("auto", "scalar", "vector"), default="auto")
    bsim.add_argument("--json", metavar="PATH", help="also write the figures as JSON to PATH")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command in NOT_BUILT:
            print(f"groundstation {args.command}: not built yet ({NOT_BUILT[args.command]}). "
                  "Nothing was run.", file=sys.stderr)
            return 2
        if args.command == "serve-sim":
            from groundstation.serve_sim import run_serve_sim

            return run_serve_sim(drones=args.drones, base_port=args.base_port, seed=args.seed,
                                 raw_pwm=args.raw_pwm, kalman=args.kalman, loss=args.loss,
                                 latency_ms=args.latency_ms, duration=args.duration,
                                 status_period=args.status_period)
        if args.command == "physics-demo":
            from groundstation.physics_demo import run_physics_demo

            return run_physics_demo(step=args.step, integrator=args.integrator)
        if args.command == "bench" and args.bench == "sim":
            from groundstation.bench_sim import run_bench_sim

            return run_bench_sim(drone_counts=args.drones, step=args.step,
                                 seconds=args.seconds, integrator=args.integrator,
                                 backend=args.backend, json_path=args.json)
    except ParameterError as exc:
        print(f"groundstation: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("groundstation: interrupted", file=sys.stderr)
        return 130
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
