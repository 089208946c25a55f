"""Settings and hardware limits. Limits: ``afm_lab.config.limits``; rig settings and TOML:
``afm_lab.config.settings``."""

from afm_lab.config.limits import DAQ_6221, FGEN_5421, LAB, SCOPE_5122, Z_CHAIN  # noqa: F401
