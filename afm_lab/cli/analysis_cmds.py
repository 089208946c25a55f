"""Subcommands of afm-lab registered by this module (see cli/main.py)."""

from __future__ import annotations


def register(sub) -> None:
    """Add this module's subcommands to the afm-lab parser."""
