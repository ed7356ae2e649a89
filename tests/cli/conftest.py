"""Fixtures of the CLI tests: synthetic Parquet datasets (written once per size) and torch's thread
count restored after each training test."""

import numpy as np
import pytest

from almpc.data.flightlog import write_dataset
from almpc.learning.synthetic import synthetic_flights
from almpc.systems.vehicles import PAPER_QUADROTOR


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    """``make(n_flights, duration)`` -> path of a synthetic paper250 dataset of that many flights of
    ``duration`` [s] at 100 Hz (rng seed 0), written on first use and shared by the session."""
    written = {}

    def make(n_flights: int, duration: float):
        key = (n_flights, duration)
        if key not in written:
            flights = synthetic_flights(PAPER_QUADROTOR, np.random.default_rng(0), n_flights=n_flights,
                                        duration=duration, dt=0.01)
            path = tmp_path_factory.mktemp("data") / "synthetic.parquet"
            write_dataset(path, flights, dt=0.01, seed=0, command="test")
            written[key] = path
        return written[key]

    return make


@pytest.fixture
def restore_torch_threads():
    """Training sets torch's thread count: put it back after the test."""
    import torch

    previous = torch.get_num_threads()
    yield
    torch.set_num_threads(previous)
