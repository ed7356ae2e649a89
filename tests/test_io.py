"""almpc.io: atomic_path (all-or-nothing writes with ordinary permissions) and strict JSON
(dumps_strict: null, never NaN or Infinity)."""

import json
import math
import os
import stat

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from almpc.io import atomic_path, dumps_strict


def test_atomic_path_writes_with_umask_permissions(tmp_path):
    target = tmp_path / "sub" / "out.bin"
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp != target
        tmp.write_bytes(b"payload")
    assert target.read_bytes() == b"payload"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o644 & ~umask
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.bin"]


def test_atomic_path_failure_keeps_previous_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="boom"), atomic_path(target) as tmp:
        tmp.write_bytes(b"half-written")
        raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def _strict_loads(text):
    def refuse(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


_LEAVES = st.floats() | st.integers(-10**6, 10**6) | st.booleans() | st.none() | st.text(max_size=4)


@settings(max_examples=200, deadline=None)
@given(st.recursive(_LEAVES, lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.text(max_size=4), inner, max_size=4), max_leaves=20))
def test_dumps_strict_writes_null_for_every_non_finite_number(value):
    def expected(v):
        if isinstance(v, dict):
            return {k: expected(x) for k, x in v.items()}
        if isinstance(v, list):
            return [expected(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    assert _strict_loads(dumps_strict(value)) == expected(value)


def test_dumps_strict_takes_numpy_values():
    value = {"a": np.array([1.0, np.nan, -np.inf]), "b": np.float32("inf"), "c": np.int64(3),
             "d": np.bool_(True), "e": (np.float64(0.5), np.array(np.nan)), 7: np.zeros((2, 1))}
    assert _strict_loads(dumps_strict(value)) == {"a": [1.0, None, None], "b": None, "c": 3, "d": True,
                                                  "e": [0.5, None], "7": [[0.0], [0.0]]}


def test_number_or_nan_reads_back_what_dumps_strict_wrote():
    import json
    import math

    from almpc.io import dumps_strict, number_or_nan

    back = json.loads(dumps_strict([1.5, float("nan"), float("inf"), 2]))
    assert back == [1.5, None, None, 2]
    values = [number_or_nan(v) for v in back]
    assert values[0] == 1.5 and values[3] == 2.0 and isinstance(values[3], float)
    assert math.isnan(values[1]) and math.isnan(values[2])
