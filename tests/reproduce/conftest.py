"""One tiny serial run shared by the reproduce tests: mixed_props, Nominal and Static, 0.3 s flights,
two seeds (4 flights, seconds)."""

from __future__ import annotations

from pathlib import Path

import pytest

NANOBENCH = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "nanobench"
# one flight per family, cut to its first rows (seconds of data; the loader cleans them as any flight)
TINY_FLIGHTS = {"B2_circle_fast_rep1": 900, "B7_oval_fast_rep1": 900, "B3_figure8_slow_rep1": 900}

TINY = {"duration": 0.3, "controllers": ("nominal", "static"), "seeds": 2}


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    from almpc.reproduce import reproduce

    out = tmp_path_factory.mktemp("reproduce_serial")
    done = reproduce(out, only=("mixed_props",), workers=1, settings=TINY, progress=False, command="tiny")
    return out, done


@pytest.fixture(scope="module")
def tiny_nanobench(tmp_path_factory) -> Path:
    """A tiny NanoBench folder: three families, one truncated flight each."""
    if not NANOBENCH.is_dir():
        pytest.skip(f"no NanoBench flights at {NANOBENCH}")
    out = tmp_path_factory.mktemp("nanobench")
    for stem, rows in TINY_FLIGHTS.items():
        lines = (NANOBENCH / f"{stem}.csv").read_text().splitlines(keepends=True)[: rows + 1]
        (out / f"{stem}.csv").write_text("".join(lines))
        (out / f"{stem}_metadata.yaml").write_text((NANOBENCH / f"{stem}_metadata.yaml").read_text())
    return out
