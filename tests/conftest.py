"""Test set-up shared by every test module.

Qt runs offscreen (no display in CI); every random number is seeded by the tests.
"""

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("MPLBACKEND", "Agg")
