"""`python -m afm_lab` is the same as the `afm-lab` console script."""

from afm_lab.cli import entry

raise SystemExit(entry())
