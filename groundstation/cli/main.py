"""The ``groundstation`` command line.

Subcommands that later work fills in say so and exit with status 2; they never pretend to run.
Bad arguments (a negative step size, an unknown subcommand, a non-finite number) give a one-line
error naming the value, and status 2, never a traceback.

Output paths (every ``PATH`` and ``DIR`` argument, registered with :func:`_output`) are checked
before anything runs, flies or connects (:func:`output_path_problem`): a path that is a directory
where a file is expected (or a file where a directory is), whose directory does not exist, that
cannot be written, that would overwrite a flight log, or that names an input or another output is a
one-line error naming the flag, and status 2. A directory named on the command line is never
created for a file in it: a missing one is far more often a typo than a wish, and a refusal before
the flight costs a retyped command, not a flight. (The station's own defaults, ``runs/`` and the
configuration's ``[outputs]`` paths, do get their directory created.)

A reader that goes away (``groundstation ... | head``) ends the command quietly with status 1, as
the Python documentation recommends for SIGPIPE (stdout is pointed at /dev/null so that the final
flush does not raise again).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

# The station's matrices are small (the filters' 8x8 blocks, 3x3 exponentials): OpenBLAS's worker
# threads only contend with the control loop, the planner worker and the simulated back end for two
# cores (scipy's 3x3 expm measured 17 us with one thread, 5-32 ms under load with them). Set before
# numpy is first imported (nothing above imports it); a user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from groundstation import __version__
from groundstation.cli.console_output import output_path_problem, quiet_stdout
from groundstation.control.parameter_error import ParameterError

NATNET_VERSIONS = ("3.0", "3.1", "4.0", "4.1", "4.2")
"""The NatNet versions the client decodes (drivers/optitrack_natnet/client.py SUPPORTED_STREAM_VERSIONS;
not imported here: the command line starts without loading the NatNet modules)."""

#: Subcommands that exist in the interface but are not built yet, with what they will do.
NOT_BUILT: dict[str, str] = {}
"""Subcommands announced but not built yet (none now)."""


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






def _output(p: argparse.ArgumentParser, flag: str, kind: str, help: str, metavar: str = "PATH") -> None:
    """``p.add_argument(flag)`` for an output path of ``kind``, registered so that :func:`main`
    checks it before the command runs."""
    action = p.add_argument(flag, metavar=metavar, help=help)
    p.set_defaults(output_paths=(*(p.get_default("output_paths") or ()), (flag, action.dest, kind)))


def _inputs(p: argparse.ArgumentParser, *flags: tuple[str, str]) -> None:
    """Register ``(flag, dest)`` input paths: no output may name one of them."""
    p.set_defaults(input_paths=flags)


def check_outputs(args: argparse.Namespace) -> str | None:
    """The first problem with ``args``' output paths (:func:`output_path_problem`; an output that
    names an input or another output), as ``"--flag PATH: what"``, or None."""
    outputs = [(flag, value, kind) for flag, dest, kind in getattr(args, "output_paths", ())
               if isinstance(value := getattr(args, dest, None), str)]
    inputs = [(flag, value) for flag, dest in getattr(args, "input_paths", ())
              if isinstance(value := getattr(args, dest, None), str) and Path(value).exists()]
    for flag, value, kind in outputs:
        problem = output_path_problem(value, kind)
        if problem:
            return f"{flag} {value}: {problem}"
    for i, (flag, value, _) in enumerate(outputs):
        here = os.path.realpath(value)
        for other, name in inputs:
            if os.path.realpath(name) == here:
                return f"{flag} {value}: is the {other} input: an output must not overwrite it"
        for other, name, _ in outputs[i + 1:]:
            if os.path.realpath(name) == here:
                return f"{flag} {value}: {other} names the same path: give each output its own"
    return None


RERUN_MODES = ("spawn", "serve", "save", "connect", "none")
"""``--rerun MODE``: [outputs] rerun's choices (groundstation/config/station_config.py RERUN_OUTPUTS)."""


def _rerun_mode(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rerun", choices=RERUN_MODES, default=None, metavar="MODE",
                   help="the live view: spawn a Rerun viewer, serve a web viewer on 127.0.0.1, save to "
                        "a file (--rrd or [outputs] rrd_path), connect to a running viewer, or none "
                        "(default: the configuration's [outputs] rerun)")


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

    sim = sub.add_parser("sim", help="fly a simulated scenario through the full pipeline and print the "
                                     "summary (--fast: lockstep, in process)")
    sim.add_argument("--config", metavar="FILE", help="configuration TOML (default configs/sim.toml)")
    sim.add_argument("--scenario", metavar="NAME|FILE",
                     help="hover, helix, obstacle, swap4, robustness (configs/scenarios/) or a TOML file")
    sim.add_argument("--drones", type=int, default=None, help="fly N copies of the first drone")
    sim.add_argument("--duration", type=positive_seconds, default=None,
                     help="simulated seconds at most (default: the scenario's; ends when all landed)")
    sim.add_argument("--fast", action="store_true", help="lockstep in process, as fast as possible")
    _output(sim, "--rrd", "file", "save the Rerun recording here (default: the config's)")
    sim.add_argument("--no-rerun", action="store_true", help="no Rerun output at all (= --rerun none)")
    _rerun_mode(sim)
    _output(sim, "--summary-json", "file", "also write the summary as JSON")
    sim.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    _output(sim, "--record", "log", "the flight log (MCAP, a new file; default runs/<date-time>.mcap)")
    sim.add_argument("--no-record", action="store_true", help="no flight log")
    _inputs(sim, ("--config", "config"), ("--scenario", "scenario"))

    fly = sub.add_parser("fly", help="fly real Crazyflies with OptiTrack (Crazyradio + NatNet)")
    fly.add_argument("--config", metavar="FILE", required=True, help="the lab's configuration (see "
                     "configs/lab.example.toml)")
    fly.add_argument("--duration", type=positive_seconds, default=600.0,
                     help="longest session in seconds (default 600; Ctrl-C lands earlier)")
    _output(fly, "--rrd", "file", "save the Rerun recording here")
    _rerun_mode(fly)
    _output(fly, "--summary-json", "file", "also write the summary as JSON")
    _output(fly, "--record", "log", "the flight log (MCAP, a new file; default runs/<date-time>.mcap)")
    fly.add_argument("--no-record", action="store_true", help="no flight log")
    _inputs(fly, ("--config", "config"))
    fly.add_argument("--force", metavar="REASON", help="take off even if the preflight check says no-go; "
                     "the reason goes into the flight log")

    chk = sub.add_parser("check", help="preflight go/no-go: radio, firmware, battery, estimator, rigid "
                                       "bodies, up axis, yaw, geofence, clock sync (no motor spins)")
    chk.add_argument("--config", metavar="FILE", required=True, help="the lab's configuration")
    chk.add_argument("--sim", action="store_true", help="check a simulated back end of the configuration "
                     "(simulated Crazyflies on UDP, simulated Motive) instead of the lab")
    chk.add_argument("--window", type=positive_seconds, default=3.0,
                     help="how long to listen before judging [s] (default 3)")
    _output(chk, "--json", "file", "also write the table as JSON to PATH")
    _inputs(chk, ("--config", "config"))

    rp = sub.add_parser("replay", help="replay a flight log (MCAP) through the pipeline and compare the "
                                       "commands; --info lists it, --export writes CSV")
    rp.add_argument("log", metavar="LOG.mcap", help="a flight log written by sim or fly")
    rp.add_argument("--config", metavar="FILE", help="replay with this configuration instead of the "
                    "recorded one (same drones; e.g. retuned gains)")
    rp.add_argument("--info", action="store_true", help="list channels, durations, message counts and gaps")
    _output(rp, "--export", "dir", "write one CSV per channel into DIR (created if missing; files already "
            "there are never replaced)", metavar="DIR")
    rp.add_argument("--realtime", action="store_true", help="replay at 1x instead of as fast as possible")
    rp.add_argument("--strict", action="store_true", help="exit 1 if any tick's setpoint differs from the "
                    "recorded one (default: 0, the differences named)")
    _output(rp, "--rrd", "file", "write recorded and recomputed setpoints to a Rerun file")
    rp.add_argument("--rerun", choices=("spawn", "serve", "save", "none"), default=None, metavar="MODE",
                    help="the comparison in Rerun: spawn a viewer, serve a web viewer, save (to --rrd), "
                         "none (default: save when --rrd is given)")
    _output(rp, "--summary-json", "file", "write the comparison as JSON")
    _inputs(rp, ("LOG.mcap", "log"), ("--config", "config"))

    init = sub.add_parser("init", help="write lab.toml and sim.toml into DIR: a lab's configuration to "
                                       "start from")
    init.add_argument("directory", metavar="DIR", nargs="?", default=".",
                      help="where to write them (default: here; created if missing, its parent must exist)")
    init.add_argument("--force", action="store_true", help="replace lab.toml and sim.toml if they exist")
    init.set_defaults(output_paths=(("DIR", "directory", "dir"),))

    radio = sub.add_parser("radio", help="Crazyradio tools: scan for Crazyflies")
    radio_sub = radio.add_subparsers(dest="radio", metavar="TOOL", required=True)
    scan = radio_sub.add_parser("scan", help="the Crazyflies the Crazyradio hears on every channel, and the "
                                             "simulated ones on udp://127.0.0.1:19850-19859")
    scan.add_argument("--address", metavar="HEX", help="the radio address to scan for (10 hex digits; "
                      "default cflib's E7E7E7E7E7)")
    scan.add_argument("--no-udp", action="store_true", help="the Crazyradio only")

    param = sub.add_parser("param", help="read or write a Crazyflie parameter (radio:// or udp://)")
    param_sub = param.add_subparsers(dest="param", metavar="ACTION", required=True)
    pget = param_sub.add_parser("get", help="print a parameter's value")
    pset = param_sub.add_parser("set", help="write a parameter and print what the Crazyflie reports")
    for pp in (pget, pset):
        pp.add_argument("uri", metavar="URI", help="radio://0/80/2M/E7E7E7E7E7 or udp://127.0.0.1:19850")
        pp.add_argument("name", metavar="NAME", help="group.name, e.g. stabilizer.estimator")
        pp.add_argument("--timeout", type=positive_seconds, default=10.0,
                        help="connect timeout [s] (default 10; a first uncached connect over radio: 30)")
    pset.add_argument("value", metavar="VALUE", help="a number")

    logp = sub.add_parser("log", help="stream Crazyflie log variables live (and plot them in Rerun)")
    logp.add_argument("uri", metavar="URI", help="radio://... or udp://127.0.0.1:19850")
    logp.add_argument("variables", metavar="VAR", nargs="+", help="group.name, e.g. stateEstimate.z pm.vbat")
    logp.add_argument("--period-ms", type=int, default=100, help="sample period [ms], 10..2540 in steps of "
                      "10 (default 100)")
    logp.add_argument("--duration", type=positive_seconds, default=None, help="stop after S seconds "
                      "(default: Ctrl-C)")
    logp.add_argument("--rerun", choices=("spawn", "serve", "save", "none"), default="none", metavar="MODE",
                      help="also plot in Rerun: spawn a viewer, serve a web viewer, save to --rrd")
    _output(logp, "--rrd", "file", "save the values to this Rerun file (--rerun save)")
    logp.add_argument("--timeout", type=positive_seconds, default=10.0, help="connect timeout [s]")

    status = sub.add_parser("status", help="the fleet's state, battery, link and failsafes: a live table "
                                           "over a running station's API")
    status.add_argument("--endpoint", default="tcp://127.0.0.1:7770", help="the station's [api] "
                        "command_endpoint (default tcp://127.0.0.1:7770)")
    status.add_argument("--keys", metavar="KEYS_DIR", help="CurveZMQ keys (groundstation keygen) for a "
                        "station beyond loopback")
    status.add_argument("--period", type=positive_seconds, default=0.5, help="refresh period [s]")
    status.add_argument("--once", action="store_true", help="print the table once and exit")
    status.add_argument("--duration", type=positive_seconds, default=None, help="stop after S seconds")
    status.add_argument("--wait", type=positive_seconds, default=15.0, help="how long to wait for the "
                        "station's first answer [s] (default 15)")

    comp = sub.add_parser("completion", help="print a shell completion script: "
                                             "eval \"$(groundstation completion bash)\"")
    comp.add_argument("shell", choices=("bash", "zsh"))

    keygen = sub.add_parser("keygen", help="CurveZMQ keys for the API (needed to bind it beyond loopback)")
    keygen.add_argument("directory", metavar="DIR", help="where to write server.key(_secret), client keys "
                        "and clients/ (created if missing, owner-only; its parent must exist)")
    keygen.set_defaults(output_paths=(("DIR", "directory", "dir"),))
    keygen.add_argument("--clients", type=int, default=1, help="how many client key pairs (default 1)")
    keygen.add_argument("--force", action="store_true", help="replace keys that exist already (clients "
                        "holding the old ones are locked out)")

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
    serve.add_argument("--no-natnet", action="store_true", help="do not run the simulated Motive")
    serve.add_argument("--natnet-version", default="4.1", choices=NATNET_VERSIONS,
                       help="NatNet version the simulated Motive streams (default 4.1)")
    serve.add_argument("--natnet-multicast", metavar="GROUP", default=None,
                       help="stream to this multicast group instead of unicast (e.g. 239.255.42.99)")
    serve.add_argument("--natnet-rate", type=float, default=120.0, choices=(100.0, 120.0, 240.0, 360.0),
                       help="mocap frame rate in Hz (default 120)")
    serve.add_argument("--natnet-port", type=int, default=1510,
                       help="NatNet command port (default 1510)")
    serve.add_argument("--up-axis", choices=("y", "z"), default="y",
                       help="Motive's streaming up axis (default y, as Motive)")
    serve.add_argument("--radios", type=int, default=None,
                       help="the drones share this many simulated Crazyradios (drone k on radio k mod N; "
                            "default: an ideal link each)")
    serve.add_argument("--radio-protocol", choices=("legacy", "inline"), default="legacy",
                       help="the shared radios' capacity: legacy (the USB protocol cflib 0.1.34 speaks, "
                            "default) or inline (Crazyradio 2.0 firmware >= 5.1)")

    mon = sub.add_parser("mocap-monitor", help="live table of the rigid bodies a NatNet server "
                                                "(Motive) streams: the check before a flight")
    mon.add_argument("--server", default="127.0.0.1", help="Motive's address (default 127.0.0.1)")
    mon.add_argument("--port", type=int, default=1510, help="NatNet command port (default 1510)")
    group = mon.add_mutually_exclusive_group()
    group.add_argument("--multicast", action="store_true", help="receive frames by multicast")
    group.add_argument("--unicast", action="store_true", help="receive frames by unicast (default)")
    mon.add_argument("--interface", default="0.0.0.0",
                     help="local interface address to join the multicast group on")
    mon.add_argument("--version", dest="natnet_version", default=None,
                     choices=NATNET_VERSIONS,
                     help="ask the server to stream this NatNet version (default: its own)")
    mon.add_argument("--up-axis", choices=("y", "z"), default="y",
                     help="Motive's streaming up axis (default y)")
    mon.add_argument("--duration", type=positive_seconds, default=None,
                     help="stop after this many seconds (default: until Ctrl-C)")
    mon.add_argument("--json", action="store_true", help="one JSON object per refresh, per line")

    demo = sub.add_parser("physics-demo", help="run the Crazyflie 2.0 physics checks headless and "
                                               "print a summary (open loop: the plant alone, no controller)")
    demo.add_argument("--step", type=positive_seconds, default=1e-3,
                      help="physics step in seconds (default 0.001)")
    demo.add_argument("--integrator", choices=("rk4", "rk5"), default="rk4")

    bench = sub.add_parser("bench", help="benchmarks that print figures and write JSON")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    bsim = bench_sub.add_parser("sim", help="real-time factor of the lockstep simulator: simulated firmware "
                                            "+ physics (--full: the whole stack)")
    bsim.add_argument("--drones", type=drone_counts, default=[1, 4, 10],
                      help="comma-separated fleet sizes (default 1,4,10)")
    bsim.add_argument("--full", action="store_true",
                      help="the whole lockstep stack: firmware + physics + pipelines + planner, the shipped "
                           "helix with each fleet size, one core")
    bsim.add_argument("--step", type=positive_seconds, default=1e-3,
                      help="physics step in seconds (default 0.001, i.e. 1 kHz)")
    bsim.add_argument("--seconds", type=positive_seconds, default=2.0,
                      help="wall time to measure each fleet size for (default 2)")
    bsim.add_argument("--integrator", choices=("rk4", "rk5"), default="rk4")
    bsim.add_argument("--backend", choices=("auto", "scalar", "vector"), default="auto")
    _output(bsim, "--json", "file", "also write the figures as JSON to PATH")
    bctl = bench_sub.add_parser("control", help="the thesis's control results in the lockstep simulator")
    bctl.add_argument("--quick", action="store_true", help="shorter runs (for a smoke test)")
    _output(bctl, "--json", "file", "also write the figures as JSON to PATH")
    bmpc = bench_sub.add_parser("mpc", help="the MPC local planner: thesis obstacle scenario, swaps of 4 "
                                            "and 8 drones, solve time per tick, CVXPY comparison")
    bmpc.add_argument("--quick", action="store_true", help="shorter runs, no 8-drone swap (a smoke test)")
    _output(bmpc, "--json", "file", "also write the figures as JSON to PATH")
    _output(bmpc, "--rrd", "file", "also write the flights as a Rerun recording to PATH "
            "(open with: rerun PATH)")
    best = bench_sub.add_parser("estimation", help="the thesis's filter test (ESEKF, KF) and the "
                                                   "alternatives, in the lockstep simulator")
    best.add_argument("--seeds", type=int, default=4, help="number of seeds (default 4)")
    _output(best, "--json", "file", "also write the figures as JSON to PATH")
    btrk = bench_sub.add_parser("tracking", help="trajectories, headings, a yaw step and the scenarios "
                                                 "through the full pipeline, both estimators")
    btrk.add_argument("--estimator", choices=("kf", "esekf", "both"), default="both",
                      help="which estimator flies (default both)")
    btrk.add_argument("--no-realtime", action="store_true", help="lockstep only (skip the real-time helix)")
    _output(btrk, "--json", "file", "also write the figures as JSON to PATH")
    bloop = bench_sub.add_parser("loop", help="the service loop: per-drone tick for 1/4/10 drones, real-time "
                                              "lateness and mocap-to-setpoint latency over loopback")
    bloop.add_argument("--quick", action="store_true", help="shorter flights, 1 and 4 drones")
    _output(bloop, "--json", "file", "also write the figures as JSON to PATH")
    brep = bench_sub.add_parser("replay", help="flight-log replay throughput (a one-drone flight, "
                                               "recorded and replayed)")
    brep.add_argument("--seconds", type=positive_seconds, default=60.0, help="flight length (default 60)")
    _output(brep, "--json", "file", "also write the figures as JSON to PATH")
    bfault = bench_sub.add_parser("faults", help="the fault campaign: every failsafe x magnitudes x flight "
                                                 "phases, and combinations, in the lockstep simulator")
    bfault.add_argument("--quick", action="store_true", help="a handful of cases")
    _output(bfault, "--json", "file", "also write the cases as JSON to PATH")
    batk = bench_sub.add_parser("attack", help="a real-time flight while a loopback peer floods NatNet and "
                                               "the API with malformed input, against the same flight clean")
    batk.add_argument("--seconds", type=positive_seconds, default=15.0, help="helix length and attack "
                      "length (default 15)")
    _output(batk, "--json", "file", "also write the figures as JSON to PATH")
    bsoak = bench_sub.add_parser("soak", help="drones flying a repeating mission in real time over loopback "
                                             "for a long time: memory, deadline-miss drift, the log")
    bsoak.add_argument("--minutes", type=positive_seconds, default=30.0, help="flight time (default 30)")
    bsoak.add_argument("--drones", type=int, default=4, choices=(1, 2, 3, 4), help="drones (default 4)")
    _output(bsoak, "--log", "log", "keep the flight log here (a new file; default: a temporary file)")
    _output(bsoak, "--json", "file", "also write the figures as JSON to PATH")
    bfleet = bench_sub.add_parser("fleet", help="a fleet flying figure-eights in real time over loopback, "
                                                "the simulated back end on one core, the drones sharing "
                                                "simulated radios")
    bfleet.add_argument("--drones", type=int, default=10, help="drones (1..10, default 10)")
    bfleet.add_argument("--radios", type=int, default=3, help="simulated Crazyradios they share (default 3)")
    bfleet.add_argument("--seconds", type=positive_seconds, default=120.0,
                        help="figure-eight flight time (default 120)")
    bfleet.add_argument("--protocol", choices=("inline", "legacy"), default="inline",
                        help="the radios' capacity profile (default inline: Crazyradio 2.0)")
    bfleet.add_argument("--cpu", type=int, default=None,
                        help="CPU the back end is pinned to (default: the last)")
    bfleet.add_argument("--share-cpu", action="store_true",
                        help="let the station onto the back end's CPU too")
    _output(bfleet, "--json", "file", "also write the figures as JSON to PATH")
    brec = bench_sub.add_parser("reconnect", help="a link the driver closes: how fast cflib's link comes "
                                                  "back (the simulated Crazyflie's port closed, real UDP)")
    brec.add_argument("--closures", type=int, default=10, help="port closures (1..100, default 10)")
    brec.add_argument("--close-ms", type=int, default=300, help="each closure's length (20..1900 ms, "
                      "default 300)")
    _output(brec, "--json", "file", "also write the figures as JSON to PATH")
    bnat = bench_sub.add_parser("natnet", help="NatNet frame decode throughput")
    bnat.add_argument("--frames", type=int, default=200_000, help="frames to decode (default 200000)")
    bnat.add_argument("--rigid-bodies", type=int, default=10, help="rigid bodies per frame (default 10)")
    bnat.add_argument("--version", dest="natnet_version", default="4.1",
                      choices=NATNET_VERSIONS)
    _output(bnat, "--json", "file", "also write the figures as JSON to PATH")
    bmut = bench_sub.add_parser("mutation", help="how many seeded faults the core modules' tests catch "
                                                 "(cosmic-ray, a sample per module, in a copy of the tree)")
    bmut.add_argument("--module", action="append", dest="modules", metavar="NAME",
                      help="only this module of mutation.toml (repeatable; default all seven)")
    bmut.add_argument("--sample", type=int, default=None, help="mutants per module (default 25)")
    bmut.add_argument("--seed", type=int, default=None, help="seed of the draw (default 20)")
    bmut.add_argument("--source", metavar="CHECKOUT", default=None,
                      help="the checkout to measure (default: this one)")
    bmut.add_argument("--config", metavar="TOML", default=None,
                      help="the mutation config (default: mutation.toml of the checkout)")
    bmut.add_argument("--keep", action="store_true", help="keep the working copy and cosmic-ray's sessions")
    bmut.add_argument("--survivors", action="store_true", help="print each surviving mutant and its diff")
    _output(bmut, "--json", "file", "also write the figures as JSON to PATH")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        code = _main(argv)
        sys.stdout.flush()
    except BrokenPipeError:
        quiet_stdout()
        return 1
    return code



def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from groundstation.cli.terminal_logging import install_terminal_logging

    install_terminal_logging()   # every library's log lines: one line each, rate-limited, no traceback
    problem = check_outputs(args)
    if problem:
        label = f"{args.command} {args.bench}" if args.command == "bench" else args.command
        print(f"groundstation {label}: {problem}", file=sys.stderr)
        return 2
    try:
        if args.command in NOT_BUILT:
            print(f"groundstation {args.command}: not built yet ({NOT_BUILT[args.command]}). "
                  "Nothing was run.", file=sys.stderr)
            return 2
        if args.command == "sim":
            from groundstation.cli.sim_command import run_sim

            if args.no_rerun and args.rerun not in (None, "none"):
                parser.error(f"--no-rerun and --rerun {args.rerun} contradict each other: give one")
            return run_sim(config=args.config, scenario=args.scenario, drones=args.drones,
                           duration=args.duration, fast=args.fast, rrd=args.rrd,
                           summary_json=args.summary_json, seed=args.seed,
                           no_rerun=args.no_rerun or args.rerun == "none", rerun=args.rerun,
                           record=args.record, no_record=args.no_record)
        if args.command == "fly":
            from groundstation.cli.sim_command import run_fly_command

            return run_fly_command(args.config, args.duration, args.rrd, args.summary_json,
                                   record=args.record, no_record=args.no_record, force=args.force,
                                   rerun=args.rerun)
        if args.command == "check":
            from groundstation.cli.preflight_check import run_check_command

            if not args.sim:
                from groundstation.cli.sim_command import refuse_sim_faults

                if refuse_sim_faults(args.config, "check"):
                    return 2

            return run_check_command(args.config, sim=args.sim, window_s=args.window, json_path=args.json)
        if args.command == "replay":
            from groundstation.cli.replay_command import run_replay

            return run_replay(args.log, config=args.config, info_only=args.info, export=args.export,
                              realtime=args.realtime, rrd=args.rrd, summary_json=args.summary_json,
                              strict=args.strict, rerun=args.rerun)
        if args.command == "init":
            from groundstation.cli.init_command import run_init

            return run_init(args.directory, force=args.force)
        if args.command == "radio":
            from groundstation.cli.radio_tools import run_radio_scan

            return run_radio_scan(args.address, udp=not args.no_udp)
        if args.command == "param":
            from groundstation.cli.radio_tools import run_param

            return run_param(args.param, args.uri, args.name, getattr(args, "value", None), args.timeout)
        if args.command == "log":
            from groundstation.cli.radio_tools import run_log

            return run_log(args.uri, args.variables, args.period_ms, args.duration, args.rerun, args.rrd,
                           args.timeout)
        if args.command == "status":
            from groundstation.cli.fleet_status import run_status

            return run_status(args.endpoint, args.keys, args.period, args.once, args.duration, args.wait)
        if args.command == "completion":
            from groundstation.cli.shell_completion import completion_script

            print(completion_script(build_parser(), args.shell))
            return 0
        if args.command == "keygen":
            from groundstation.api.station_api import KeysExistError, generate_keys, stale_client_keys

            if not 1 <= args.clients <= 100:
                parser.error(f"--clients must be within 1..100, got {args.clients}")
            try:
                made = generate_keys(args.directory, args.clients, force=args.force)
            except KeysExistError as exc:
                print(f"groundstation keygen: {exc}", file=sys.stderr)
                return 2
            for path in made:
                print(path)
            print(f"Set [api] keys_dir = \"{args.directory}\" in the station's configuration; give each "
                  "client its clientN.key_secret and server.key (secret keys are readable by you only).")
            stale = stale_client_keys(args.directory, args.clients)
            if stale:
                print(f"note: {Path(args.directory) / 'clients'} also allows {', '.join(stale)} (not made "
                      "now): remove them to lock those clients out", file=sys.stderr)
            return 0
        if args.command == "serve-sim":
            from groundstation.station.serve_sim import run_serve_sim

            return run_serve_sim(drones=args.drones, base_port=args.base_port, seed=args.seed,
                                 raw_pwm=args.raw_pwm, kalman=args.kalman, loss=args.loss,
                                 latency_ms=args.latency_ms, duration=args.duration,
                                 status_period=args.status_period, natnet=not args.no_natnet,
                                 natnet_version=args.natnet_version,
                                 natnet_multicast=args.natnet_multicast, natnet_rate=args.natnet_rate,
                                 natnet_port=args.natnet_port, up_axis=args.up_axis,
                                 radios=args.radios, radio_protocol=args.radio_protocol)
        if args.command == "physics-demo":
            from groundstation.cli.physics_demo import run_physics_demo

            return run_physics_demo(step=args.step, integrator=args.integrator)
        if args.command == "mocap-monitor":
            from groundstation.cli.mocap_monitor import run_mocap_monitor

            return run_mocap_monitor(server=args.server, port=args.port, multicast=args.multicast,
                                     version=args.natnet_version, duration=args.duration,
                                     as_json=args.json, up_axis=args.up_axis,
                                     interface=args.interface)
        if args.command == "bench" and args.bench == "control":
            from groundstation.bench.bench_control import run_bench_control

            return run_bench_control(json_path=args.json, quick=args.quick)
        if args.command == "bench" and args.bench == "mpc":
            from groundstation.bench.bench_mpc import run_bench_mpc

            return run_bench_mpc(json_path=args.json, quick=args.quick, rrd_path=args.rrd)
        if args.command == "bench" and args.bench == "estimation":
            from groundstation.bench.bench_estimation import run_bench_estimation

            if not 1 <= args.seeds <= 50:
                parser.error(f"--seeds must be within 1..50, got {args.seeds}")
            return run_bench_estimation(json_path=args.json, seeds=args.seeds)
        if args.command == "bench" and args.bench == "tracking":
            from groundstation.bench.bench_tracking import ESTIMATORS, run_bench_tracking

            chosen = ESTIMATORS if args.estimator == "both" else (args.estimator,)
            return run_bench_tracking(json_path=args.json, estimators=chosen, realtime=not args.no_realtime)
        if args.command == "bench" and args.bench == "loop":
            from groundstation.bench.bench_loop import run_bench_loop

            return run_bench_loop(json_path=args.json, quick=args.quick)
        if args.command == "bench" and args.bench == "replay":
            from groundstation.bench.bench_replay import run_bench_replay

            return run_bench_replay(seconds=args.seconds, json_path=args.json)
        if args.command == "bench" and args.bench == "faults":
            from groundstation.bench.bench_faults import run_bench_faults

            return run_bench_faults(json_path=args.json, quick=args.quick)
        if args.command == "bench" and args.bench == "attack":
            from groundstation.bench.bench_attack import run_bench_attack

            return run_bench_attack(json_path=args.json, seconds=args.seconds)
        if args.command == "bench" and args.bench == "soak":
            from groundstation.bench.bench_soak import run_bench_soak

            return run_bench_soak(minutes=args.minutes, drones=args.drones, json_path=args.json,
                                  log_path=args.log)
        if args.command == "bench" and args.bench == "fleet":
            from groundstation.bench.bench_fleet import run_bench_fleet

            return run_bench_fleet(drones=args.drones, radios=args.radios, seconds=args.seconds,
                                   protocol=args.protocol, cpu=args.cpu, json_path=args.json,
                                   share_cpu=args.share_cpu)
        if args.command == "bench" and args.bench == "reconnect":
            from groundstation.bench.bench_reconnect import run_bench_reconnect

            return run_bench_reconnect(closures=args.closures, close_ms=args.close_ms, json_path=args.json)
        if args.command == "bench" and args.bench == "natnet":
            from groundstation.bench.bench_natnet import run_bench_natnet

            return run_bench_natnet(frames=args.frames, rigid_bodies=args.rigid_bodies,
                                    version=args.natnet_version, json_path=args.json)
        if args.command == "bench" and args.bench == "mutation":
            from groundstation.bench.mutation import run_bench_mutation

            return run_bench_mutation(json_path=args.json, modules=args.modules, sample=args.sample,
                                      seed=args.seed, source=args.source, config=args.config,
                                      keep=args.keep, survivors=args.survivors)
        if args.command == "bench" and args.bench == "sim":
            from groundstation.bench.bench_sim import run_bench_sim

            return run_bench_sim(drone_counts=args.drones, step=args.step,
                                 seconds=args.seconds, integrator=args.integrator,
                                 backend=args.backend, json_path=args.json, full=args.full)
    except (ParameterError, ValueError) as exc:
        print(f"groundstation: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        raise                                   # main: the reader went away, end quietly
    except OSError as exc:
        # the last resort for a file or socket that failed after the checks (a full disk): one line
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"groundstation {args.command}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("groundstation: interrupted", file=sys.stderr)
        return 130
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
