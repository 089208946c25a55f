"""The ``options`` table of the one backend constructor shape (``instruments.base``):
known keys with their defaults, everything else refused before anything is opened."""

from __future__ import annotations

import math
from typing import Any

from afm_lab.errors import InputError


def check_options(options: dict | None, defaults: dict[str, Any], what: str) -> dict[str, Any]:
    """``defaults`` updated with ``options``. InputError naming the key (``options.KEY``)
    and the allowed ones for a key ``defaults`` does not have, or when ``options`` is not
    a dict. ``what`` names the backend class in the message."""
    if options is None:
        return dict(defaults)
    if not isinstance(options, dict):
        raise InputError(f"{what} options", options, "a table (dict) of option keys")
    unknown = sorted(str(k) for k in options if k not in defaults)
    if unknown:
        key = unknown[0]
        allowed = ", ".join(sorted(defaults)) or "none"
        raise InputError(f"{what} options.{key}", options[key], f"a known option key ({allowed})")
    return {**defaults, **options}


def check_resource(resource: Any, what: str) -> str:
    """``resource`` if it is a non-empty string; InputError otherwise (e.g. a plant
    passed where the resource name goes)."""
    if not isinstance(resource, str) or not resource:
        raise InputError(f"{what} resource", resource, "a non-empty resource name (string)")
    return resource


def require_plant(plant: Any, what: str) -> Any:
    """``plant``; InputError naming ``plant`` when it is None (simulated instruments only)."""
    if plant is None:
        raise InputError(f"{what} plant", None, "the virtual AFM (plant=...) a simulated instrument runs on")
    return plant


def positive_seconds(value: Any, field: str) -> float:
    """``value`` as seconds > 0; InputError naming ``field`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InputError(field, value, "a number of seconds > 0")
    return float(value)


def flag(value: Any, field: str) -> bool:
    """``value`` if it is a bool; InputError naming ``field`` otherwise."""
    if not isinstance(value, bool):
        raise InputError(field, value, "true or false")
    return value
