"""Sonar confidence physics of Lee et al.: absorption, reflection, echo evidence."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfusion.underwater import acoustics as A

# Francois & Garrison (1982) check values (dB/km, surface, pH 8) as tabulated in the header of
# seawaterAbsorption_FrancoisGarrison1982.m, G. Jimenez Arranz, github.com/Guille340/
# SEAWATER_PROPERTIES (2017), quoted to 3 significant figures; columns T (deg C), S (ppt), f (kHz).
FG_CHECK = [
    (0.0, 30.0, 1.0, 6.10e-02), (0.0, 35.0, 1.0, 6.40e-02), (10.0, 35.0, 1.0, 6.00e-02),
    (0.0, 30.0, 10.0, 1.12), (0.0, 35.0, 10.0, 1.29), (10.0, 35.0, 10.0, 9.63e-01),
    (0.0, 30.0, 100.0, 21.0), (0.0, 35.0, 100.0, 23.4), (10.0, 35.0, 100.0, 33.6),
]


@pytest.mark.parametrize("t, s, f_khz, expected", FG_CHECK)
def test_francois_garrison_matches_published_check_values(t, s, f_khz, expected):
    m = A.FrancoisGarrison(f_khz * 1e3, temperature_c=t, salinity_ppt=s, depth_m=0.0, ph=8.0)
    assert float(m.db_per_km()) == pytest.approx(expected, rel=0.01)
    assert float(m.db_per_m()) == pytest.approx(expected / 1000.0, rel=0.01)


def test_francois_garrison_components_sum_and_pure_water_dominates_at_1mhz():
    m = A.FrancoisGarrison(1e6, 10.0, 35.0, 0.0, 8.0)
    b, g, w = m.components_db_per_km()
    assert float(b + g + w) == pytest.approx(float(m.db_per_km()), rel=1e-6)
    assert float(w) > float(b)


def test_francois_garrison_is_vectorised_and_differentiable_in_temperature():
    m = A.FrancoisGarrison(jnp.array([10e3, 100e3, 675e3]), 10.0, 35.0, 0.0, 8.0)
    assert m.db_per_m().shape == (3,)
    assert np.all(np.diff(np.asarray(m.db_per_m())) > 0)
    grad = jax.grad(lambda t: A.FrancoisGarrison(100e3, t, 35.0, 0.0, 8.0).db_per_km())(10.0)
    assert np.isfinite(float(grad))


def test_two_way_absorption_equals_ten_to_minus_0_04_r_at_675_khz():
    r = np.linspace(0.0, 100.0, 11)
    got = np.asarray(A.paper_absorption(675e3).two_way_factor(r))
    np.testing.assert_allclose(got, 10.0 ** (-0.04 * r), rtol=1e-5)


def test_two_way_absorption_equals_ten_to_minus_0_12_r_at_1000_khz():
    r = np.linspace(0.0, 10.0, 11)
    got = np.asarray(A.paper_absorption(1000e3).two_way_factor(r))
    np.testing.assert_allclose(got, 10.0 ** (-0.12 * r), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(A.ConstantAbsorption(0.6).one_way_factor(r)),
                               10.0 ** (-0.06 * r), rtol=1e-5)


def test_reflection_table_has_all_fourteen_rows_of_table_2():
    assert len(A.REFLECTION_TABLE) == 14
    assert A.material("granite") == A.Material("Granite", 16_000_000.0, 0.82)
    assert A.material("Air").c == -1.0


def test_reflection_table_agrees_with_impedance_formula_against_salt_water():
    # the paper's coefficients were taken against salt water (1.54 MRayl); the fresh-water row
    # (printed 0.04) matches neither medium and is excluded; Quartz, Sandstone and Brass are
    # truncated rather than rounded, hence 0.01
    for row in A.REFLECTION_TABLE:
        if row.name == "Fresh water":
            continue
        c = float(A.reflection_coefficient(row.impedance_rayl, A.SALT_WATER_IMPEDANCE))
        assert c == pytest.approx(row.c, abs=0.01), row.name


def test_reflection_against_fresh_water_default_differs_for_soft_materials():
    c = float(A.reflection_coefficient(A.material("Rubber").impedance_rayl))
    assert c == pytest.approx(0.1003, abs=1e-3)
    assert float(A.reflection_coefficient(A.FRESH_WATER_IMPEDANCE)) == 0.0


def _profiles(seed, p=16, n=64):
    rng = np.random.default_rng(seed)
    prof = rng.uniform(-5.0, 100.0, size=(p, n)).astype(np.float32)
    prof[0, 3] = np.nan
    prof[1, :] = 0.0
    r = rng.uniform(-0.5, n * 0.05 + 0.5, size=p).astype(np.float32)
    r[2] = np.nan
    return prof, r


KW = dict(spacing_m=0.05, reflection_c=0.67, source_level=500.0, alpha_m=0.1, beta_m=0.15)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_confidence_under_jit_and_vmap_equals_numpy_reference(seed):
    prof, r = _profiles(seed)
    model = A.paper_absorption(675e3)
    ref_c, ref_v = A.sonar_confidence_reference(prof, r, absorption_db_per_m=0.2, **KW)

    @jax.jit
    def one(p, rr):
        return A.sonar_confidence(p, rr, absorption=model, **KW)

    c, v = jax.vmap(one)(jnp.asarray(prof), jnp.asarray(r))
    np.testing.assert_allclose(np.asarray(c), ref_c, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(v), ref_v)
    cb, vb = A.sonar_confidence(prof, r, absorption=model, **KW)  # batched directly
    np.testing.assert_allclose(np.asarray(cb), ref_c, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(vb), ref_v)


def test_confidence_is_clipped_to_unit_interval_and_nan_free():
    prof, r = _profiles(7, p=64)
    c, v = A.sonar_confidence(prof * 1e3, r, absorption=A.paper_absorption(675e3),
                              **{**KW, "source_level": 1.0})
    c = np.asarray(c)
    assert np.all(np.isfinite(c)) and c.min() >= 0.0 and c.max() <= 1.0
    assert np.any(c == 1.0)


def test_range_outside_profile_gives_zero_confidence_and_false_mask():
    prof = np.ones((3, 20), np.float32)
    c, v = A.sonar_confidence(prof, np.array([-1.0, 5.0, np.nan], np.float32),
                              absorption=A.paper_absorption(675e3), **KW)
    np.testing.assert_array_equal(np.asarray(v), [False, False, False])
    np.testing.assert_array_equal(np.asarray(c), [0.0, 0.0, 0.0])


def test_zero_reflection_gives_zero_confidence_and_finite_gradient():
    prof = np.ones(20, np.float32)
    model = A.paper_absorption(675e3)

    def f(cc, sl):
        return A.sonar_confidence(prof, 0.5, absorption=model, **{**KW, "reflection_c": cc,
                                                                   "source_level": sl})[0]
    c = f(0.0, 500.0)
    assert float(c) == 0.0
    g = jax.grad(f, argnums=(0, 1))(0.0, 500.0)
    assert all(np.isfinite(float(x)) for x in g)
    g2 = jax.grad(f, argnums=1)(0.67, 500.0)
    assert np.isfinite(float(g2)) and float(g2) < 0.0


def test_evidence_sums_exactly_the_window_samples():
    prof = np.arange(10, dtype=np.float32)  # sample i at 0.1 * i m
    ev, ok = A.echo_evidence(prof, 0.5, spacing_m=0.1, alpha_m=0.1, beta_m=0.2)
    assert bool(ok) and float(ev) == pytest.approx(4 + 5 + 6 + 7)


def test_absorption_model_is_a_swappable_module():
    for m in (A.ConstantAbsorption(0.2), A.FrancoisGarrison(675e3, 10.0, 0.0, 1.0, 7.0)):
        assert isinstance(m, eqx.Module) and isinstance(m, A.AbsorptionModel)
        c, _ = A.sonar_confidence(np.ones(20, np.float32), 0.5, absorption=m, **KW)
        assert 0.0 <= float(c) <= 1.0
    g = jax.grad(lambda a: A.ConstantAbsorption(a).two_way_factor(10.0))(0.2)
    assert float(g) == pytest.approx(-2.0 * 10.0 / 10.0 * np.log(10.0) * 10 ** (-0.4), rel=1e-4)


def test_error_paths_name_the_argument():
    with pytest.raises(ValueError, match="db_per_m must be >= 0"):
        A.ConstantAbsorption(-0.1)
    with pytest.raises(ValueError, match="db_per_m must be finite"):
        A.ConstantAbsorption(np.nan)
    with pytest.raises(ValueError, match="frequency_hz must be 675e3 or 1000e3"):
        A.paper_absorption(200e3)
    with pytest.raises(ValueError, match="frequency_hz must be > 0"):
        A.paper_absorption(-1.0)
    with pytest.raises(ValueError, match="frequency_hz must be > 0"):
        A.FrancoisGarrison(0.0)
    with pytest.raises(ValueError, match="salinity_ppt must be >= 0"):
        A.FrancoisGarrison(1e5, salinity_ppt=-1.0)
    with pytest.raises(ValueError, match="depth_m must be >= 0"):
        A.FrancoisGarrison(1e5, depth_m=-1.0)
    with pytest.raises(ValueError, match="temperature_c must be finite"):
        A.FrancoisGarrison(1e5, temperature_c=np.inf)
    with pytest.raises(ValueError, match="z_material must be > 0"):
        A.reflection_coefficient(0.0)
    with pytest.raises(ValueError, match="z_medium must be > 0"):
        A.reflection_coefficient(1e6, -1.0)
    with pytest.raises(ValueError, match="name must be one of the Table 2 materials"):
        A.material("mud")
