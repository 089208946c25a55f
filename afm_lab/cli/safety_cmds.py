"""``afm-lab withdraw``: retract the tip now (``experiments.safety.withdraw``).

The rig is ``--backend sim|ni|visa`` (every instrument on that backend, default
resources) or ``--config FILE`` (a rig TOML; its ``[rig] withdraw_slew_nm_per_s`` and
``withdraw_coarse_steps`` are the defaults of the options below). Z ramps from its
read-back value to the fully retracted end at the slew, then the coarse positioner (sim
only) backs off. ``--json`` prints ``WITHDRAW_KEYS``.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys

from afm_lab.cli.common import emit_json, rig_settings_from
from afm_lab.config.limits import SAFETY

#: Backends ``--backend`` offers (every instrument on the one backend).
WITHDRAW_BACKENDS = ("sim", "ni", "visa")
#: Keys of ``withdraw --json`` (stable: scripts read them; ``WithdrawResult``'s fields).
WITHDRAW_KEYS = ("z_output_v", "z_extension_nm", "coarse_steps", "elapsed_s")


def register(sub) -> None:
    """Add ``withdraw`` to the afm-lab parser."""
    p = sub.add_parser("withdraw", help="retract Z to its end at a limited slew and back the positioner off")
    p.add_argument("--backend", default=None, choices=WITHDRAW_BACKENDS,
                   help="every instrument on this backend (default sim)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="rig TOML ([rig] table: backends, resources, withdraw_slew_nm_per_s, "
                        "withdraw_coarse_steps) instead of --backend")
    p.add_argument("--slew-nm-per-s", type=float, default=None,
                   help=f"Z slew while retracting (nm/s; {SAFETY.withdraw_slew_min_nm_per_s:g} <= x <= "
                        f"{SAFETY.withdraw_slew_max_nm_per_s:g}; default the rig's, {SAFETY.withdraw_slew_nm_per_s:g})")
    p.add_argument("--coarse-steps", type=int, default=None,
                   help=f"coarse-positioner steps away from the tip after Z (0 <= x <= "
                        f"{SAFETY.withdraw_coarse_steps_max}; default the rig's, {SAFETY.withdraw_coarse_steps}; "
                        "none on a rig without a positioner)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_withdraw)


def _build_rig(args):
    """The rig ``--backend``/``--config`` name: virtual clock when simulated, wall clock
    on hardware; VISA instruments open without ``*RST`` (it would jump Z)."""
    from afm_lab.clock import VirtualClock, WallClock
    from afm_lab.config.settings import INSTRUMENT_BACKENDS
    from afm_lab.instruments.rig import build_rig

    settings = rig_settings_from(args)
    for name in INSTRUMENT_BACKENDS:
        inst = getattr(settings, name)
        if inst.backend == "visa":
            inst.options.setdefault("reset", False)
    return build_rig(settings, clock=VirtualClock() if settings.all_sim else WallClock())


@contextlib.contextmanager
def _finishing_on_ctrl_c():
    """Ctrl-C (SIGINT) during a withdraw does not stop it halfway (Z part-way retracted,
    no back-off): it says so and the withdraw finishes; the command then prints where it
    left the rig and exits 130. Yields the list of signals received."""
    interrupted: list[int] = []

    def note(signum, frame):
        interrupted.append(signum)
        sys.stderr.write("afm-lab: withdraw in progress, it finishes first\n")

    try:
        previous = signal.signal(signal.SIGINT, note)
    except ValueError:  # not the main thread (tests, embedding): nothing to guard
        yield interrupted
        return
    try:
        yield interrupted
    finally:
        signal.signal(signal.SIGINT, previous)


def _withdraw(args: argparse.Namespace) -> int:
    from afm_lab.cli.common import progress_line
    from afm_lab.experiments.safety import check_withdraw, withdraw

    check_withdraw(args.slew_nm_per_s, args.coarse_steps)  # before any instrument is opened
    rig = _build_rig(args)
    try:
        with _finishing_on_ctrl_c() as interrupted:
            result = withdraw(rig, slew_nm_per_s=args.slew_nm_per_s, coarse_steps=args.coarse_steps,
                              progress=progress_line("withdraw"))
    finally:
        rig.close()
    out = result.to_dict()
    if args.json:
        emit_json({k: out[k] for k in WITHDRAW_KEYS})
    else:
        for key in WITHDRAW_KEYS:
            sys.stdout.write(f"{key}: {out[key]}\n")
    return 130 if interrupted else 0
