"""Model-file guard rails (issue 9): the digest covers header and weights, weights are finite,
a model is checked against the flight, schema-1 files are re-stamped with the arrays unchanged;
Hypothesis round trips and byte flips."""

import io
import json
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from almpc.models import SHIPPED_DIR, files
from almpc.models.continuous import NA, ContinuousTimeMLP
from almpc.models.factory import random_continuous_mlp, random_discrete_mlp
from almpc.models.files import (
    check_model_fits,
    load_model,
    read_header,
    read_model_file,
    restamp_model_file,
    save_model,
)
from almpc.models.mlp import NY, NZ, DiscreteTimeMLP
from almpc.systems.vehicles import CRAZYFLIE, PAPER_QUADROTOR


@pytest.fixture
def model():
    return random_discrete_mlp(np.random.default_rng(0), (16, 8), dt=0.02)


def members(path):
    with np.load(path) as data:
        return {k: np.array(data[k]) for k in data.files}


def header_of(arrays):
    return json.loads(arrays["header"].tobytes().decode())


def with_header(arrays, **changes):
    """The members with header fields changed and the zip rewritten validly (CRC recomputed)."""
    header = header_of(arrays) | changes
    return arrays | {"header": np.frombuffer(json.dumps(header, indent=1).encode(), np.uint8)}


# --- the digest covers the header -------------------------------------------------------------
def test_editing_dt_in_the_header_is_refused(tmp_path, model):
    path = save_model(model, tmp_path / "m.npz")
    np.savez(tmp_path / "edited.npz", **with_header(members(path), dt=0.01))
    with pytest.raises(ValueError, match=r"header changed after it was written"):
        load_model(tmp_path / "edited.npz")
    # the same edit with arrays_sha256 recomputed: still refused (the file digest covers the header)
    np.savez(tmp_path / "edited2.npz", **with_header(members(path), vehicle="crazyflie"))
    with pytest.raises(ValueError, match=r"header changed"):
        load_model(tmp_path / "edited2.npz")


def test_a_changed_weight_is_named_as_such(tmp_path, model):
    path = save_model(model, tmp_path / "m.npz")
    arrays = members(path)
    arrays["b1"][2] = np.nextafter(arrays["b1"][2], 1.0)  # one ulp
    np.savez(tmp_path / "w.npz", **arrays)
    with pytest.raises(ValueError, match=r"corrupted weights"):
        load_model(tmp_path / "w.npz")


def test_missing_digest_and_extra_or_float32_arrays_are_refused(tmp_path, model):
    path = save_model(model, tmp_path / "m.npz")
    arrays = members(path)
    np.savez(tmp_path / "nodigest.npz", **{k: v for k, v in arrays.items() if k != "sha256"})
    with pytest.raises(ValueError, match="no sha256 digest"):
        load_model(tmp_path / "nodigest.npz")
    header, contents = read_model_file(path)
    files._write_model_file(tmp_path / "extra.npz", header, contents | {"W9": np.zeros(3)})
    with pytest.raises(ValueError, match=r"unexpected arrays \['W9'\]"):
        load_model(tmp_path / "extra.npz")
    f32 = contents | {"W0": contents["W0"].astype(np.float32)}
    files._write_model_file(tmp_path / "f32.npz", header, f32)
    with pytest.raises(ValueError, match="array W0 has dtype float32, expected float64"):
        load_model(tmp_path / "f32.npz")
    files._write_model_file(tmp_path / "hash.npz", header | {"arrays_sha256": "0" * 64}, contents)
    with pytest.raises(ValueError, match="header arrays_sha256 does not match the arrays"):
        load_model(tmp_path / "hash.npz")
    files._write_model_file(tmp_path / "dt.npz", header | {"dt": -0.01}, contents)
    with pytest.raises(ValueError, match=r"dt -0.01, expected a finite step > 0 s"):
        load_model(tmp_path / "dt.npz")


# --- weights are finite -------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_weights_are_refused_naming_the_array(tmp_path, model, bad):
    header, contents = read_model_file(save_model(model, tmp_path / "m.npz"))
    contents["W1"] = contents["W1"].copy()
    contents["W1"][0, 0] = bad
    # a consistent file (its digest recomputed), as in the issue: the load still refuses it
    files._write_model_file(tmp_path / "nan.npz", header | {"arrays_sha256": files.arrays_digest(contents)},
                            contents)
    with pytest.raises(ValueError, match=r"array W1 has 1 non-finite values .*expected finite weights"):
        load_model(tmp_path / "nan.npz")
    broken = DiscreteTimeMLP(model.weights[:1] + (contents["W1"],) + model.weights[2:], model.biases,
                             model.input_mean, model.input_std, model.output_mean, model.output_std, model.dt)
    with pytest.raises(ValueError, match=r"array W1 has 1 non-finite"):
        save_model(broken, tmp_path / "never.npz")
    assert not (tmp_path / "never.npz").exists()


# --- the model against the flight ---------------------------------------------------------------
def test_a_pwm_crazyflie_model_is_refused_on_paper250_naming_both_sides(tmp_path):
    cf = random_discrete_mlp(np.random.default_rng(1), (8,), dt=0.01, vehicle="crazyflie", input_kind="pwm")
    path = save_model(cf, tmp_path / "cf.npz")
    for subject in (cf, read_header(path)):
        with pytest.raises(ValueError) as info:
            check_model_fits(subject, PAPER_QUADROTOR, control_dt=0.01)
        msg = str(info.value)
        assert "\n" not in msg
        for part in ("vehicle: model 'crazyflie', flight 'paper250'", "input_kind: model 'pwm'",
                     "flight 'thrust'"):
            assert part in msg, msg
    # the same through load_model's keyword arguments
    with pytest.raises(ValueError, match=r"vehicle: model 'crazyflie', flight 'paper250'.*input_kind"):
        load_model(path, vehicle="paper250", input_kind="thrust")
    # on its own vehicle the PWM model is still not a thrust-commanding controller's model
    with pytest.raises(ValueError, match=r"input_kind: model 'pwm' .*flight 'thrust'") as info:
        check_model_fits(cf, CRAZYFLIE)
    assert "vehicle" not in str(info.value)
    check_model_fits(cf, "crazyflie", input_kind="pwm", control_dt=0.01)  # fits: no error


@pytest.mark.parametrize(("model_dt", "control_dt", "fits"),
                         [(0.05, 0.01, True), (0.02, 0.01, True), (0.01, 0.01, True), (0.015, 0.01, False),
                          (0.005, 0.01, False)])
def test_model_step_must_be_a_whole_multiple_of_the_control_period(model_dt, control_dt, fits):
    m = random_discrete_mlp(np.random.default_rng(2), (4,), dt=model_dt)
    if fits:
        check_model_fits(m, PAPER_QUADROTOR, control_dt=control_dt)
    else:
        expected = rf"dt: model {model_dt} s, flight control period {control_dt} s"
        with pytest.raises(ValueError, match=expected):
            check_model_fits(m, PAPER_QUADROTOR, control_dt=control_dt)


def test_a_continuous_model_is_not_the_mpc_model():
    m = random_continuous_mlp(np.random.default_rng(3), (4,), dt=0.01)
    with pytest.raises(ValueError, match=r"kind: model 'continuous', flight 'discrete'"):
        check_model_fits(m, PAPER_QUADROTOR)
    check_model_fits(m, PAPER_QUADROTOR, kind=None)


# --- schema 1 and the shipped files -------------------------------------------------------------
# arrays_sha256 of the shipped files' arrays before they were re-stamped as schema 2 (git 62c02bd):
# the same SHA-256 over the float64 bytes, so the weights are bitwise those that were trained.
# crazyflie_discrete and crazyflie_continuous were retrained on rotor thrusts (the identified PWM map,
# docs/models.md) and written as schema 2 directly: their digests are the ones their training wrote,
# and they were never re-stamped.
SHIPPED_ARRAYS_SHA256 = {
    "crazyflie_continuous": "bcd53a3eed932e4155435aa49ed760faf4ec99c4380c00e456a6f02598ec4abf",
    "crazyflie_discrete": "436bb93636d75e6b7ac14b30707e8ec9c14ab4f9157dfdc224b23cb45a4d47ba",
    "paper250_continuous": "1712177d64a5de7c45ee1c43f947e0b90b9ba2301d0078e3398449c7103845d2",
    "paper250_discrete": "448b223cd41f4c91dad52fe977faaba69c53149f0f8a53b0f0b5a88d4eabf2f4",
}


@pytest.mark.parametrize("name", sorted(SHIPPED_ARRAYS_SHA256))
def test_shipped_files_are_schema_2_with_their_weights_bitwise_unchanged(name):
    header, arrays = read_model_file(SHIPPED_DIR / f"{name}.npz")
    assert header["schema_version"] == files.SCHEMA_VERSION == 2
    assert files.arrays_digest(arrays) == SHIPPED_ARRAYS_SHA256[name] == header["arrays_sha256"]
    if name.startswith("crazyflie"):
        assert "restamped" not in header["provenance"] and header["input_map"]["kind"] == "pwm_to_thrust"
    else:
        assert header["provenance"]["restamped"]["from_schema_version"] == 1


def schema1_file(model, path):
    """A file as almpc wrote it before schema 2: no digest member, schema_version 1."""
    header = files.make_header(model, {"seed": 1}) | {"schema_version": 1}
    arrays = files.model_arrays(model)
    np.savez(path, header=np.frombuffer(json.dumps(header, indent=1).encode(), np.uint8), **arrays)
    return path


def test_schema_1_is_refused_with_a_pointer_and_restamped_bitwise(tmp_path, model):
    old = schema1_file(model, tmp_path / "old.npz")
    with pytest.raises(ValueError, match=r"schema_version 1 .*restamp_model_file"):
        load_model(old)
    before = members(old)
    new = restamp_model_file(old, tmp_path / "new.npz")
    after = members(new)
    for name in files.model_arrays(model):
        assert after[name].tobytes() == before[name].tobytes() and after[name].dtype == np.float64
    assert header_of(after)["provenance"]["seed"] == 1
    assert_bit_equal(model, load_model(new))
    # a tampered schema-1 file is not blessed by re-stamping
    arrays = before | {"W0": before["W0"] + 1e-9}
    np.savez(tmp_path / "bad1.npz", **arrays)
    with pytest.raises(ValueError, match="not re-stamped"):
        restamp_model_file(tmp_path / "bad1.npz", tmp_path / "bad2.npz")
    assert not (tmp_path / "bad2.npz").exists()


# --- Hypothesis: round trips to the bit, byte flips refused ------------------------------------
def assert_bit_equal(a, b):
    assert type(a) is type(b)
    for wa, wb in zip(a.weights + a.biases, b.weights + b.biases, strict=True):
        assert wa.dtype == wb.dtype == np.float64 and wa.shape == wb.shape and wa.tobytes() == wb.tobytes()
    for name in ("input_mean", "input_std", "output_mean", "output_std"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert (a.dt, a.vehicle, a.input_kind) == (b.dt, b.vehicle, b.input_kind)
    if isinstance(a, DiscreteTimeMLP):
        assert (a.residual, a.position_update, a.frame) == (b.residual, b.position_update, b.frame)


FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)
POSITIVE = st.floats(min_value=1e-300, max_value=1e300, allow_nan=False, allow_infinity=False)


@st.composite
def small_models(draw):
    discrete = draw(st.booleans())
    hidden = draw(st.lists(st.integers(1, 6), min_size=1, max_size=3))
    n_out = NY if discrete else NA
    widths = (NZ, *hidden, n_out)
    ws = tuple(draw(hnp.arrays(np.float64, (o, i), elements=FINITE))
               for i, o in zip(widths[:-1], widths[1:], strict=True))
    bs = tuple(draw(hnp.arrays(np.float64, (o,), elements=FINITE)) for o in widths[1:])
    norm = dict(input_mean=draw(hnp.arrays(np.float64, (NZ,), elements=FINITE)),
                input_std=draw(hnp.arrays(np.float64, (NZ,), elements=POSITIVE)),
                output_mean=draw(hnp.arrays(np.float64, (n_out,), elements=FINITE)),
                output_std=draw(hnp.arrays(np.float64, (n_out,), elements=POSITIVE)))
    common = dict(dt=draw(st.floats(1e-4, 1.0)), vehicle=draw(st.sampled_from(["paper250", "crazyflie"])),
                  input_kind=draw(st.sampled_from(["thrust", "pwm"])))
    if discrete:
        return DiscreteTimeMLP(ws, bs, **norm, **common, residual=draw(st.booleans()),
                               position_update=draw(st.sampled_from(["euler", "trapezoid"])),
                               frame=draw(st.sampled_from(["world", "heading"])))
    return ContinuousTimeMLP(ws, bs, **norm, **common)


HYPOTHESIS = settings(max_examples=40, deadline=None,
                      suppress_health_check=[HealthCheck.function_scoped_fixture])


@HYPOTHESIS
@given(model=small_models(), seed=st.integers(0, 2**32 - 1))
def test_save_load_round_trip_is_bit_exact(tmp_path, model, seed):
    path = save_model(model, tmp_path / "m.npz", provenance={"seed": seed, "note": "ü ∆"})
    assert_bit_equal(model, load_model(path))
    assert read_header(path)["provenance"] == {"seed": seed, "note": "ü ∆"}


def rezip(arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@HYPOTHESIS
@given(model=small_models(), data=st.data())
def test_any_flipped_content_byte_is_refused(tmp_path, model, data):
    """A changed byte of the header or of any array, in an otherwise valid zip: always refused."""
    arrays = members(save_model(model, tmp_path / "m.npz"))
    name = data.draw(st.sampled_from(sorted(k for k in arrays if k != "sha256")))
    raw = bytearray(arrays[name].tobytes())
    pos = data.draw(st.integers(0, len(raw) - 1))
    raw[pos] ^= data.draw(st.integers(1, 255))
    arrays[name] = np.frombuffer(bytes(raw), arrays[name].dtype).reshape(arrays[name].shape)
    (tmp_path / "flipped.npz").write_bytes(rezip(arrays))
    with pytest.raises(ValueError, match=r"model file .*flipped\.npz: "):
        load_model(tmp_path / "flipped.npz")


@HYPOTHESIS
@given(model=small_models(), data=st.data())
def test_a_flipped_file_byte_is_refused_or_changes_nothing(tmp_path, model, data):
    """Anywhere in the file (zip structure included): a one-line ValueError, or (bytes the zip
    does not read, e.g. time stamps) exactly the same model; never a traceback or another model."""
    raw = bytearray(save_model(model, tmp_path / "m.npz").read_bytes())
    pos = data.draw(st.integers(0, len(raw) - 1))
    raw[pos] ^= data.draw(st.integers(1, 255))
    (tmp_path / "flipped.npz").write_bytes(bytes(raw))
    try:
        loaded = load_model(tmp_path / "flipped.npz")
    except ValueError as err:
        assert "\n" not in str(err) and "flipped.npz" in str(err)
    else:
        assert_bit_equal(model, loaded)


def test_byte_flips_inside_the_members_are_all_refused(tmp_path, model):
    """Deterministic sweep over every member's data: each flip is refused (zip CRC or digest)."""
    path = save_model(model, tmp_path / "m.npz")
    raw = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        spans = []
        for info in z.infolist():
            local = raw[info.header_offset:info.header_offset + 30]  # local header: name, extra lengths
            start = info.header_offset + 30 + int.from_bytes(local[26:28], "little") + \
                int.from_bytes(local[28:30], "little")
            spans.append((start, start + info.compress_size))
    rng = np.random.default_rng(5)
    positions = np.concatenate([rng.integers(a, b, 6) for a, b in spans])
    for pos in positions:
        flipped = bytearray(raw)
        flipped[pos] ^= 0x10
        (tmp_path / "f.npz").write_bytes(bytes(flipped))
        with pytest.raises(ValueError):
            load_model(tmp_path / "f.npz")
