"""Settings and hardware limits. Limits: ``afm_lab.config.limits``; rig settings and TOML:
``afm_lab.config.settings``."""
