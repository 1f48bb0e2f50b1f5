"""Tests of the boundary checks (jaxfusion._validate): each helper returns the clean value or
raises a ValueError that names the argument, and leaves traced values alone."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxfusion import _validate as V

# ------------------------------------------------------------------------------ is_concrete


@pytest.mark.parametrize("value", [1.0, 3, np.zeros(2), jnp.ones(3), [1.0, 2.0]])
def test_is_concrete_is_true_for_host_values(value):
    assert V.is_concrete(value)


def test_is_concrete_is_false_for_a_tracer_inside_jit():
    seen = []
    jax.jit(lambda x: seen.append(V.is_concrete(x)) or x)(jnp.float32(1.0))
    assert seen == [False]


# ------------------------------------------------------------------------------ positive


@settings(max_examples=25)
@given(st.floats(min_value=1e-300, max_value=1e300))
def test_positive_returns_any_finite_positive_value_as_a_float(v):
    got = V.positive("x", v)
    assert type(got) is float and got == v


def test_positive_accepts_numpy_and_jax_scalars():
    assert V.positive("x", np.float32(0.5)) == 0.5
    assert V.positive("x", jnp.float32(2.0)) == 2.0
    assert V.positive("x", 3) == 3.0


@pytest.mark.parametrize("value, match", [
    (0.0, "resolution must be > 0, got 0.0"),
    (-0.1, r"resolution must be > 0, got -0.1"),
    (math.inf, "resolution must be > 0, got inf"),
    (math.nan, "resolution must be > 0, got nan"),
    ("fast", "resolution must be a positive number, got 'fast'"),
    (None, "resolution must be a positive number, got None"),
    (np.array([1.0, 2.0]), "resolution must be a positive number"),
])
def test_positive_rejects_values_naming_the_argument(value, match):
    with pytest.raises(ValueError, match=match):
        V.positive("resolution", value)


# ------------------------------------------------------------------------------ probability(ies)


@settings(max_examples=25)
@given(st.floats(min_value=0.0, max_value=1.0, exclude_min=True, exclude_max=True))
def test_probability_returns_any_value_strictly_inside_zero_one_that_float32_holds(v):
    if 0.0 < np.float32(v) < 1.0:
        assert V.probability("p", v) == v
    else:
        with pytest.raises(ValueError, match="float32 can hold"):
            V.probability("p", v)


@pytest.mark.parametrize("value", [0.0, 1.0, -0.2, 1.5, math.nan, math.inf, "half", None])
def test_probability_rejects_values_outside_the_open_interval(value):
    with pytest.raises(ValueError, match=r"prior must be a probability in \(0, 1\), got "):
        V.probability("prior", value)


def test_probabilities_accepts_an_array_inside_zero_one():
    assert V.probabilities("p", np.array([[0.01, 0.5], [0.7, 0.99]])) is None


@pytest.mark.parametrize("bad", [0.0, 1.0, -1.0, 2.0, math.nan])
def test_probabilities_names_the_first_bad_entry(bad):
    a = np.array([0.3, bad, 0.4, 5.0])
    # the value is printed with repr (NumPy 2 writes np.float64(0.0))
    with pytest.raises(ValueError, match=rf"thresholds must lie in \(0, 1\), got (np\.float64\()?{bad!r}"):
        V.probabilities("thresholds", a)


def test_probabilities_skips_traced_values():
    out = jax.jit(lambda p: (V.probabilities("p", p), p)[1])(jnp.float32(7.0))  # not checked under trace
    assert float(out) == 7.0


# ------------------------------------------------------------------------------ shape_tuple


@settings(max_examples=20)
@given(st.lists(st.integers(min_value=1, max_value=10_000), min_size=1, max_size=4))
def test_shape_tuple_returns_positive_ints_as_a_tuple(dims):
    got = V.shape_tuple("shape", dims, len(dims))
    assert got == tuple(dims) and all(type(d) is int for d in got)


def test_shape_tuple_accepts_numpy_ints_and_integral_floats():
    assert V.shape_tuple("shape", (np.int64(3), 4.0), 2) == (3, 4)


@pytest.mark.parametrize("shape, match", [
    ((3,), r"shape must be 2 positive ints, got \(3,\)"),
    ((3, 4, 5), r"shape must be 2 positive ints, got \(3, 4, 5\)"),
    ((0, 4), r"shape must be 2 positive ints, got \(0, 4\)"),
    ((-1, 4), r"shape must be 2 positive ints, got \(-1, 4\)"),
    ((2.5, 4), r"shape must be 2 positive ints, got \(2.5, 4\)"),
    (5, r"shape must be a tuple of 2 ints, got 5"),
    (("a", "b"), r"shape must be a tuple of 2 ints, got \('a', 'b'\)"),
    (None, r"shape must be a tuple of 2 ints, got None"),
])
def test_shape_tuple_rejects_bad_shapes_naming_the_argument(shape, match):
    with pytest.raises(ValueError, match=match):
        V.shape_tuple("shape", shape, 2)


# ------------------------------------------------------------------------------ array


def test_array_returns_a_numpy_array_and_accepts_integers_for_floats():
    a = V.array("x", [1, 2, 3], ndim=1)
    assert isinstance(a, np.ndarray) and a.dtype.kind == "i"
    np.testing.assert_array_equal(a, [1, 2, 3])
    b = V.array("x", jnp.zeros((2, 3), jnp.float32), shape=(None, 3), finite=True)
    assert isinstance(b, np.ndarray) and b.shape == (2, 3) and b.dtype == np.float32


def test_array_integer_mode_accepts_unsigned_and_signed_ints():
    assert V.array("idx", np.arange(4, dtype=np.uint8), floating=False).dtype == np.uint8
    assert V.array("idx", np.arange(4), floating=False).dtype.kind == "i"


def test_array_finite_check_accepts_an_empty_array():
    assert V.array("x", np.zeros((0, 3)), shape=(None, 3), finite=True).shape == (0, 3)


def test_array_passes_traced_values_through_unchecked():
    out = jax.jit(lambda x: V.array("x", x, shape=(5,), floating=False))(jnp.ones(2, jnp.float32))
    assert out.shape == (2,)


@pytest.mark.parametrize("value, kw, match", [
    (np.array([True, False]), {}, "x must be a floating-point array, got dtype bool"),
    (np.array(["a"]), {}, "x must be a floating-point array, got dtype <U1"),
    (np.array([1 + 2j]), {}, "x must be a floating-point array, got dtype complex128"),
    (np.array([object()]), {}, "x must be a floating-point array, got dtype object"),
    (np.array([1.5]), dict(floating=False), "x must be a integer array, got dtype float64"),
    (np.zeros((2, 3)), dict(ndim=1), r"x must have 1 dimensions, got shape \(2, 3\)"),
    (np.zeros((2, 3)), dict(shape=(None, 4)), r"x must have shape \('?\*'?, 4\), got \(2, 3\)"),
    (np.zeros((2, 3)), dict(shape=(2, 3, 1)), r"x must have shape \(2, 3, 1\), got \(2, 3\)"),
    (np.array([0.0, np.inf, np.nan]), dict(finite=True), "x must be finite, got inf"),
    (np.array([[1.0], [np.nan]]), dict(finite=True), "x must be finite, got nan"),
])
def test_array_rejects_bad_arrays_naming_the_argument(value, kw, match):
    with pytest.raises(ValueError, match=match):
        V.array("x", value, **kw)


def test_prior_in_clamp_returns_the_checked_floats():
    assert V.prior_in_clamp(0.5, -2, 3.5) == (0.5, -2.0, 3.5)


@pytest.mark.parametrize(("prior", "lo", "hi", "match"), [
    (0.0, -2.0, 2.0, "prior must be a probability"),
    (1.5, -2.0, 2.0, "prior must be a probability"),
    (0.5, 2.0, 2.0, "clamp_min must be < clamp_max"),
    (0.5, -np.inf, 2.0, "clamp_min must be < clamp_max"),
    (0.99, -2.0, 2.0, r"prior 0.99 has log-odds 4.595 outside the clamp \[-2.0, 2.0\]"),
])
def test_prior_in_clamp_names_what_is_wrong(prior, lo, hi, match):
    with pytest.raises(ValueError, match=match):
        V.prior_in_clamp(prior, lo, hi)


@pytest.mark.parametrize("content, match", [
    (b'{"threshold": "\xe9"}', r"c\.json: line 1: not UTF-8 text \(byte 0xe9 at offset 15\)"),
    (b"[1, 2]", r"c\.json: must hold a JSON object of settings, got list"),
    (b"7", r"c\.json: must hold a JSON object of settings, got int"),
    (b'{"a": }', r"c\.json: line 1 column 7: Expecting value"),
])
def test_read_json_object_names_the_file_and_the_place(tmp_path, content, match):
    from jaxfusion._validate import read_json_object

    (tmp_path / "c.json").write_bytes(content)
    with pytest.raises(ValueError, match=match):
        read_json_object(tmp_path / "c.json")


def test_read_json_object_refuses_a_directory_and_a_missing_file(tmp_path):
    from jaxfusion._validate import read_json_object

    with pytest.raises(ValueError, match=r": is a directory, not a settings file"):
        read_json_object(tmp_path)
    with pytest.raises(ValueError, match=r"nope\.json: no such settings file"):
        read_json_object(tmp_path / "nope.json")


SCHEMA = {"gate": ("bool", None, None), "threshold": ("float", 0.0, 1.0), "mean_k": ("int", 1, 64)}


@pytest.mark.parametrize("doc, match", [
    ({"gate": "false"}, r"c\.json: at gate: must be true or false, got 'false'"),
    ({"threshold": True}, r"at threshold: must be a number, got True"),
    ({"threshold": "high"}, r"at threshold: must be a number, got 'high'"),
    ({"threshold": [1]}, r"at threshold: must be a number, got \[1\]"),
    ({"threshold": 10**400}, r"at threshold: must be finite"),
    ({"threshold": 2}, r"at threshold: must lie in \[0, 1\], got 2"),
    ({"mean_k": 2.5}, r"at mean_k: must be a whole number, got 2\.5"),
    ({"speed": 1}, r"c\.json: unknown setting 'speed'; known: gate, mean_k, threshold"),
])
def test_typed_settings_refuse_wrong_types_and_ranges_naming_the_key(doc, match):
    from jaxfusion._validate import typed_settings

    with pytest.raises(ValueError, match=match):
        typed_settings(doc, SCHEMA, "c.json")


def test_typed_settings_convert_what_they_accept():
    from jaxfusion._validate import typed_settings

    assert typed_settings({"gate": False, "threshold": 1, "mean_k": 8.0}, SCHEMA, "c") == \
        {"gate": False, "threshold": 1.0, "mean_k": 8}


@pytest.mark.parametrize("v", [1e-320, 1 - 1e-12])
def test_a_probability_that_float32_rounds_to_0_or_1_is_refused(v):
    # found by fuzzing: a config threshold of 1e-320 passed and became 0.0 in the float32 map
    from jaxfusion._validate import probability

    with pytest.raises(ValueError, match="float32 can hold"):
        probability("threshold", v)
