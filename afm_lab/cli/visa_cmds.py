"""``afm-lab serve-sim``: the virtual AFM as a benchtop AWG, oscilloscope and DAQ (error
signal in, Z command out) on raw SCPI sockets (loopback only unless ``--allow-remote``),
in wall-clock time, until Ctrl-C or SIGTERM; both stop cleanly (exit status 0). All three
front the same virtual AFM, so a rig with ``backend = "visa"`` for the generator,
digitizer and DAQ drives, records and Z-controls one cantilever.

``--json`` prints one JSON object on stdout once the servers listen: ``host``,
``awg_port``, ``scope_port``, ``daq_port``, ``resources`` (``generator``, ``digitizer``,
``daq``: VISA resource strings for ``[rig.generator]`` / ``[rig.digitizer]`` /
``[rig.daq]`` with ``backend = "visa"``).
Port 0 picks a free port (the JSON / the stderr line tell which).

Each port serves ``--max-clients`` clients at once, each with its own SCPI error queue;
one more is told so in one line and closed, after the clients silent for longer than
``--idle-timeout-s`` have been dropped to make room (``sim.emulators.server``).
"""

from __future__ import annotations

import math
import signal
import sys
import threading

from afm_lab.cli.common import SEED, check_seed, checked, emit_json, load_config
from afm_lab.config.limits import SCPI

#: Default models (kept in step with afm_lab.sim.emulators; not imported here so the CLI
#: parser does not load the simulator).
AWG_DEFAULT, SCOPE_DEFAULT, DAQ_DEFAULT = "33522B", "DSOX3024T", "U2351A"
#: Longest ``--duration-s`` (s): a year; leave it out to serve until stopped.
MAX_DURATION_S = 366 * 24 * 3600.0


def _serve_sim(args) -> int:
    from afm_lab.clock import WallClock
    from afm_lab.sim.plant.config import plant_config_from
    from afm_lab.errors import InputError
    from afm_lab.sim.emulators.server import SimInstrumentServers, check_client_limits, check_host
    from afm_lab.sim.plant.virtual_afm import VirtualAFM

    check_host(args.host, args.allow_remote)
    ports = (("awg_port", args.awg_port), ("scope_port", args.scope_port), ("daq_port", args.daq_port))
    for field, port in ports:
        if not 0 <= port <= 65535:
            raise InputError(field, port, "0 .. 65535 (0: any free port)")
    for i, (field, port) in enumerate(ports):
        for other, other_port in ports[:i]:
            if port == other_port and port != 0:
                raise InputError(field, port, f"a port other than --{other.replace('_', '-')}")
    if args.duration_s is not None and not (math.isfinite(args.duration_s)
                                            and 0 <= args.duration_s <= MAX_DURATION_S):
        raise InputError("duration_s", args.duration_s, f"0 <= duration <= {MAX_DURATION_S:g} s (leave it out to "
                         "serve until Ctrl-C / SIGTERM)")
    check_seed(args.seed)
    check_client_limits(args.max_clients, args.idle_timeout_s)
    overrides = dict(load_config(args.config).plant) if args.config is not None else {}
    if args.demo:
        overrides["demo"] = True
    plant = VirtualAFM(plant_config_from(overrides, args.seed), WallClock(), pacer=False)  # lazy: see sim/emulators/server.py
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    servers = SimInstrumentServers(plant, args.host, args.awg_port, args.scope_port, args.allow_remote,
                                   daq_port=args.daq_port, awg_model=args.awg_model,
                                   scope_model=args.scope_model, daq_model=args.daq_model,
                                   max_clients=args.max_clients, idle_timeout_s=args.idle_timeout_s)
    try:
        servers.start()
        res = servers.resources
        sys.stderr.write(f"afm-lab serve-sim: AWG {res['generator']} ({servers.awg.model}), scope "
                         f"{res['digitizer']} ({servers.scope.model}), DAQ {res['daq']} ({servers.daq.model}) "
                         "(Ctrl-C or SIGTERM stops)\n")
        sys.stderr.flush()
        if args.json:
            emit_json({"host": args.host, "awg_port": servers.awg_server.port,
                       "scope_port": servers.scope_server.port, "daq_port": servers.daq_server.port,
                       "resources": res})
        stop.wait(args.duration_s)
    finally:
        servers.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    sys.stderr.write("afm-lab serve-sim: stopped\n")
    return 0


def register(sub) -> None:
    """Add ``serve-sim`` to the afm-lab parser."""
    p = sub.add_parser("serve-sim", help="serve the virtual AFM as SCPI AWG + oscilloscope + DAQ on loopback sockets")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; "
                   "a non-loopback address needs --allow-remote)")
    p.add_argument("--awg-port", type=checked("awg_port", "int", min=0, max=65535), default=SCPI.awg_port, help=f"AWG port (default {SCPI.awg_port})")
    p.add_argument("--scope-port", type=checked("scope_port", "int", min=0, max=65535), default=SCPI.scope_port,
                   help=f"oscilloscope port (default {SCPI.scope_port})")
    p.add_argument("--daq-port", type=checked("daq_port", "int", min=0, max=65535), default=SCPI.daq_port,
                   help=f"DAQ port: error signal in (101), Z command out (201) (default {SCPI.daq_port})")
    p.add_argument("--awg-model", default=AWG_DEFAULT, help=f"33500B model the AWG answers as "
                   f"(*IDN?, channels, limits; default {AWG_DEFAULT}; e.g. 33511B, 33522B)")
    p.add_argument("--scope-model", default=SCOPE_DEFAULT, help=f"InfiniiVision model of the scope "
                   f"(default {SCOPE_DEFAULT}; e.g. DSOX1102G, DSOX3024T)")
    p.add_argument("--daq-model", default=DAQ_DEFAULT, help=f"U2300A model of the DAQ (default {DAQ_DEFAULT}; "
                   "e.g. U2331A)")
    p.add_argument("--allow-remote", action="store_true", help="allow binding a non-loopback address")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the virtual AFM's noise")
    p.add_argument("--demo", action="store_true", help="imperfections on (noise, drift, quantization)")
    p.add_argument("--config", default=None, help="TOML file whose [rig.plant] overrides the virtual AFM")
    p.add_argument("--duration-s", type=checked("duration_s", "float", min=0.0, max=MAX_DURATION_S), default=None,
                   help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")
    p.add_argument("--max-clients", type=checked("max_clients", "int", min=1), default=SCPI.max_clients,
                   help=f"clients each port serves at once; one more is told so and closed (default "
                        f"{SCPI.max_clients})")
    p.add_argument("--idle-timeout-s", type=checked("idle_timeout_s", "float", min=0.0, min_inclusive=False),
                   default=SCPI.idle_timeout_s,
                   help="a client silent this long is dropped when its port is full and another connects "
                        f"(s, default {SCPI.idle_timeout_s:g})")
    p.add_argument("--json", action="store_true", help="print one JSON object (ports, resources) when serving")
    p.set_defaults(func=_serve_sim)
