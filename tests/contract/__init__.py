"""The backend contract of ``afm_lab.instruments.base``, written once and run on every
backend (``conftest.BACKENDS``: sim, NI on the driver fakes, VISA against serve-sim)."""
