"""``almpc study NAME ARGS``: the former ``python -m`` entry points."""

from __future__ import annotations

import pytest

from almpc.cli import main


def test_study_runs_sim_test_flights(tmp_path):
    from almpc.data.flightlog import read_dataset

    out = tmp_path / "sim.parquet"
    assert main(["study", "sim_test_flights", "--out", str(out), "--duration", "0.2",
                 "--trajectories", "ellipse,lemniscate"]) == 0
    flights, _ = read_dataset(out)
    assert [f.meta["reference"] for f in flights] == ["ellipse", "lemniscate"]
    # an existing --out is refused before any flight (it used to be overwritten after them), unless --force
    argv = ["study", "sim_test_flights", "--out", str(out), "--duration", "0.2", "--trajectories", "ellipse"]
    assert main(argv) == 2
    assert read_dataset(out)[0][1].meta["reference"] == "lemniscate"
    assert main([*argv, "--force"]) == 0
    assert [f.meta["reference"] for f in read_dataset(out)[0]] == ["ellipse"]


def test_study_help_and_bad_input(capsys):
    assert main(["study", "lofo", "--help"]) == 0
    assert "leave" in capsys.readouterr().out.lower()
    with pytest.raises(SystemExit) as err:
        main(["study", "nope"])
    assert err.value.code == 2
