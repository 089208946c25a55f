"""Headless experimental procedures (thesis sections 3.3.2, 3.3.4, 4.3.1, 4.3.2) shared by
the GUI, the CLI and the demo.

Every procedure is ``Proc(Params(...)).run(rig, progress=None, cancel=None,
run_path=None, zloop=None) -> Result``: ``progress(fraction, status)``, a cooperative
``threading.Event`` cancel (the rig is left safe: Z held, drive off), one run file per run,
a result object with ``status``.

* ``base``: ``Procedure``, ``ProcedureResult``, ``Progress`` (sub-ranges, time remaining),
  ``Context``; ``safety``: ``withdraw``, ``make_safe`` (hold | withdraw), ``stop_all`` (STOP).
* ``tune``: ``Tune`` / ``TuneParams`` / ``TuneResult``, ``fit_resonance``.
* ``calibrate``: ``Calibrate`` (force curve, nm/V), ``fit_contact_slope``.
* ``approach``: ``Approach`` (250 nm / 26 nm steps, hand-over to the Z loop),
  ``AmplitudeCollapse``.
* ``freqresp``: ``FreqResp`` (held distances, burst switching, drop/jump).
* ``series``: ``Series`` (step sensitivity over B/Q, group statistics).
* ``demo``: ``run_demo`` (the whole study against the virtual AFM), ``report``: its
  HTML/PNG/JSON report.
* ``studies_run``: the Studies panel's simulation studies as plain data
  (``compute_study``), run in a child process (``run_in_process``).
* helpers: ``drive_control.DriveControl`` (designs, loads and switches drive records by
  the generator's capabilities), ``measure.AmplitudeMeter``, ``zaxis.ZAxis`` /
  ``run_loop_for``.
"""
