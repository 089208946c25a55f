"""Properties of the input parsers: any text is either a value within the limits or an
InputError naming the field, never another exception or an oversized result."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from afm_lab.cli.common import InvalidValue, checked
from afm_lab.errors import InputError
from afm_lab.parsing import parse_float_list, parse_range

#: Deterministic: the same examples on every run.
PROPS = settings(derandomize=True, max_examples=150, deadline=None)
NUMBER_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(10**30), max_value=10**30).map(str),
    st.sampled_from(["", " ", "abc", "1e308", "-1e-308", "nan", "-inf", "0x10", "1_000", "1,2"]),
    st.text(max_size=12),
)


@PROPS
@given(st.lists(NUMBER_TEXT, min_size=1, max_size=3).map(":".join), st.integers(min_value=1, max_value=1000))
def test_parse_range_is_bounded_or_refused(text, max_points):
    try:
        grid = parse_range(text, "beta", max_points=max_points)
    except InputError as err:
        assert err.field == "beta"
        return
    assert 1 <= len(grid) <= max_points and all(math.isfinite(x) for x in grid)


@PROPS
@given(st.lists(NUMBER_TEXT, max_size=4).map(",".join))
def test_parse_float_list_returns_floats_or_refuses(text):
    try:
        values = parse_float_list(text, "xs")
    except InputError as err:
        assert err.field == "xs"
        return
    assert all(isinstance(v, float) for v in values)


CHECKED = checked("exit_after_s", unit="s", min=0, max=3600)
CHECKED_INT = checked("workers", "int", min=1, max=64)


@PROPS
@given(NUMBER_TEXT)
def test_checked_values_are_within_their_limits(text):
    for parse, lo, hi in ((CHECKED, 0, 3600), (CHECKED_INT, 1, 64)):
        value = parse(text)
        if isinstance(value, InvalidValue):
            assert value.error.field in ("exit_after_s", "workers")
            assert str(value.error).count("\n") == 0
        else:
            assert math.isfinite(value) and lo <= value <= hi
