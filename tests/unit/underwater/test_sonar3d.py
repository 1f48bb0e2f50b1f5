"""The 3D log-odds update with Lee et al.'s model: against the NumPy reference, batched, survey
and sequential paths, NaN handling, and the errors at its boundary."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxfusion as jf
from jaxfusion.reference.sonar3d_numpy import integrate_3d_numpy
from jaxfusion.underwater import sonar3d as S

RES = 0.1
GRID = jf.make_grid((0.0, 0.0, -1.6), RES, (16, 16, 20))
MODEL = jf.LeeSonarModel()
FOV, FOV_V, RMAX = math.radians(20), math.radians(6), 1.5
CFG = S.make_sonar_config(RES, RMAX, FOV, FOV_V, MODEL, chunk=4, group=8)


def _beams(rng, n, *, conf=True):
    x, y = rng.uniform(-0.2, 2.2, n), rng.uniform(-0.2, 1.8, n)
    z = rng.uniform(-1.2, 0.0, n)
    yaw, pitch = rng.uniform(-4, 4, n), rng.uniform(-np.pi / 2, np.pi / 2, n)
    r = rng.uniform(0.2, RMAX, n)
    sp = rng.integers(0, 6, n)
    r = np.where(sp == 0, np.inf, np.where(sp == 1, -np.inf, np.where(sp == 2, np.nan, r)))
    c = rng.uniform(0.2, 1.0, n) if conf else np.ones(n)
    b = jf.make_beams(x, y, yaw, r, z=z, pitch=pitch, min_range=0.05, max_range=RMAX, fov=FOV, fov_v=FOV_V,
                      confidence=c)
    dicts = [dict(x=x[i], y=y[i], z=z[i], yaw=yaw[i], pitch=pitch[i], range=r[i], min_range=0.05, max_range=RMAX,
                  fov=FOV, fov_v=FOV_V, confidence=c[i]) for i in range(n)]
    return b, dicts


@pytest.mark.parametrize("sequential", [False, True])
def test_update_matches_numpy_reference(sequential):
    b, dicts = _beams(np.random.default_rng(0), 24)
    L0 = jnp.zeros(GRID.shape, jnp.float32)
    fn = S.integrate_sequential_3d if sequential else S.integrate_batched_3d
    got, counts = fn(CFG, GRID, MODEL, b, L0)
    want = integrate_3d_numpy(np.zeros(GRID.shape), np.asarray(GRID.origin, np.float64), RES, dicts,
                              sequential=sequential)
    # float32 cells on a class boundary may fall either way: compare all but a handful
    diff = np.abs(np.asarray(got) - want)
    assert np.mean(diff > 1e-3) < 2e-3
    assert np.abs(want).sum() > 10.0
    assert sum(counts.as_dict().values()) == 24


CFG_WIDE = S.make_sonar_config(RES, RMAX, FOV, FOV_V, MODEL, clamp_min=-1e4, clamp_max=1e4, chunk=4, group=8)


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
@settings(max_examples=8, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 12))
def test_batched_equals_sequential_without_clamping(seed, n):
    b, _ = _beams(np.random.default_rng(seed), 12)
    b = jf.Beams(**{**{k: getattr(b, k) for k in b.__dataclass_fields__},
                    "range": jnp.where(jnp.arange(12) < n, b.range, jnp.nan)})  # n live beams, one shape
    cfg = CFG_WIDE
    L0 = jnp.zeros(GRID.shape, jnp.float32)
    a, _ = S.integrate_batched_3d(cfg, GRID, MODEL, b, L0)
    s, _ = S.integrate_sequential_3d(cfg, GRID, MODEL, b, L0)
    np.testing.assert_allclose(np.asarray(a), np.asarray(s), atol=1e-4)


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
@pytest.mark.parametrize("n, batch", [(36, 24), (24, 40)])
def test_survey_in_one_call_equals_batched_calls_one_after_another(n, batch):
    # pings with NaN and +-inf readings; 36 in batches of 24 leave a short last batch, 24 in
    # batches of 40 are one batch (24-ping batches: the compile of the tests above)
    b, _ = _beams(np.random.default_rng(4), n)
    L0 = jnp.asarray(np.random.default_rng(5).uniform(-3.0, 4.0, GRID.shape), jnp.float32)  # clamps on the way
    want, total = L0, jf.ReadingCounts.zeros()
    for s in range(0, n, batch):
        part = jf.Beams(**{k: getattr(b, k)[s:s + batch] for k in b.__dataclass_fields__})
        want, c = S.integrate_batched_3d(CFG, GRID, MODEL, part, want)
        total = total + c
    got, counts = S.integrate_survey_3d(CFG, GRID, MODEL, b, L0, batch=batch)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert counts.as_dict() == total.as_dict() and sum(counts.as_dict().values()) == n


def test_nan_and_inf_readings_never_reach_the_map():
    b, _ = _beams(np.random.default_rng(1), 24)
    r = np.full(24, np.nan)
    r[1], r[2] = 5.0, 0.01
    bad = jf.make_beams(np.full(24, 1.0), np.full(24, 0.8), np.zeros(24), r, z=np.full(24, -0.2),
                        pitch=np.full(24, -1.5), min_range=0.05, max_range=RMAX, fov=FOV, fov_v=FOV_V)
    L0 = jnp.zeros(GRID.shape, jnp.float32)
    out, counts = S.integrate_batched_3d(CFG, GRID, MODEL, bad, L0)
    assert counts.ignored == 24 and float(jnp.abs(out).max()) == 0.0
    # a traced NaN pose (make_beams refuses it on the host) is ignored, never indexes the map
    nan_pose = jf.Beams(**{**{k: getattr(b, k) for k in b.__dataclass_fields__}, "x": b.x.at[0].set(jnp.nan),
                           "pitch": b.pitch.at[1].set(jnp.inf)})
    for fn in (S.integrate_batched_3d, S.integrate_sequential_3d):
        out, counts = fn(CFG, GRID, MODEL, nan_pose, L0)
        assert bool(jnp.all(jnp.isfinite(out)))
        assert float(out.min()) >= CFG.clamp_min and float(out.max()) <= CFG.clamp_max
        assert counts.ignored >= 2


def test_errors_name_the_argument():
    b, _ = _beams(np.random.default_rng(2), 3)
    L0 = jnp.zeros(GRID.shape, jnp.float32)
    with pytest.raises(ValueError, match="logodds must have shape"):
        S.integrate_batched_3d(CFG, GRID, MODEL, b, jnp.zeros((2, 2, 2), jnp.float32))
    with pytest.raises(ValueError, match="logodds must be float32"):
        S.integrate_batched_3d(CFG, GRID, MODEL, b, np.zeros(GRID.shape))
    with pytest.raises(ValueError, match="grid must be a 3D Grid"):
        S.integrate_batched_3d(CFG, jf.make_grid((0.0, 0.0), RES, (4, 4)), MODEL, b, L0)
    with pytest.raises(ValueError, match="differs from the config"):
        S.integrate_batched_3d(CFG, jf.make_grid((0.0, 0.0, 0.0), 0.2, GRID.shape), MODEL, b, L0)
    with pytest.raises(ValueError, match="model must be a SensorModel"):
        S.integrate_batched_3d(CFG, GRID, object(), b, L0)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="batch must be a positive int"):
            S.integrate_survey_3d(CFG, GRID, MODEL, b, L0, batch=bad)
    with pytest.raises(ValueError, match="logodds must have shape"):
        S.integrate_survey_3d(CFG, GRID, MODEL, b, jnp.zeros((2, 2, 2), jnp.float32))
    far = jf.make_beams([0.0], [0.0], [0.0], [1.0], z=[0.0], pitch=[0.0], min_range=0.0, max_range=5.0, fov=FOV,
                        fov_v=FOV_V)
    with pytest.raises(ValueError, match="exceeds the window's reach"):
        S.integrate_batched_3d(CFG, GRID, MODEL, far, L0)
    wide = jf.make_beams([0.0], [0.0], [0.0], [1.0], z=[0.0], pitch=[0.0], min_range=0.0, max_range=1.0, fov=0.9,
                         fov_v=FOV_V)
    with pytest.raises(ValueError, match="beams.fov "):
        S.integrate_batched_3d(CFG, GRID, MODEL, wide, L0)
    tall = jf.make_beams([0.0], [0.0], [0.0], [1.0], z=[0.0], pitch=[0.0], min_range=0.0, max_range=1.0, fov=FOV,
                         fov_v=0.5)
    with pytest.raises(ValueError, match="beams.fov_v"):
        S.integrate_batched_3d(CFG, GRID, MODEL, tall, L0)
    cfg_t = S.make_sonar_config(RES, RMAX, FOV, FOV_V, MODEL, max_tilt=math.radians(10))
    tilted = jf.make_beams([0.0], [0.0], [0.0], [1.0], z=[0.0], pitch=[-1.0], min_range=0.0, max_range=1.0, fov=FOV,
                           fov_v=FOV_V)
    with pytest.raises(ValueError, match="exceed the window's max_tilt"):
        S.integrate_batched_3d(cfg_t, GRID, MODEL, tilted, L0)
    for kw, match in ((dict(prior=1.5), "prior"), (dict(clamp_min=1.0, clamp_max=0.0), "clamp_min"),
                      (dict(prior=0.99), "outside the clamp"), (dict(chunk=0), "chunk"), (dict(group=6), "group"),
                      (dict(block=0), "block must be a positive int"), (dict(block=2.5), "block must be")):
        with pytest.raises(ValueError, match=match):
            S.make_sonar_config(RES, RMAX, FOV, FOV_V, MODEL, **{"chunk": 4, **kw})


# two of benchmarks/bench_sonar3d.py's 10 m pings (seed 10, pings 4800 and 7598), each twice:
# a column of each enters the cone within an ulp of a cell boundary, where XLA's two fusions of
# the batched update (the cells' values and the runs' addresses) once rounded the run's first
# cell apart and wrote its values one cell off along v (0.80 log-odds a cell on the bench)
_EDGE_PINGS = [dict(x=9.504847994774487, y=17.511914000608407, z=-0.2, yaw=-0.4529568939398594,
                    pitch=-1.0471975511965979, range=9.9, confidence=0.8986515820389727),
               dict(x=3.517134005394725, y=2.2220597809649725, z=-0.2, yaw=4.4887065534969,
                    pitch=-1.1309733552923256, range=6.305838831106638, confidence=0.5517259544114654)] * 2


def test_10m_pings_whose_run_starts_on_a_cell_boundary_match_the_reference_cell_by_cell():
    from jaxfusion.reference.sonar3d_numpy import classify_cells_3d_np
    from jaxfusion.reference.update_numpy import classify_readings_np

    fov, fov_v = math.radians(20), math.radians(1.8)
    grid = jf.make_grid((0.0, 0.0, -10.0), RES, (60, 200, 200))  # the bench's grid, its lower 6 m
    cfg = S.make_sonar_config(RES, 10.0, fov, fov_v, MODEL, max_tilt=math.pi / 6 + 1e-3, clamp_min=-1e4,
                              clamp_max=1e4)
    dicts = [dict(p, min_range=0.3, max_range=10.0, fov=fov, fov_v=fov_v) for p in _EDGE_PINGS]
    col = {k: np.array([p[k] for p in _EDGE_PINGS]) for k in _EDGE_PINGS[0]}
    b = jf.make_beams(col["x"], col["y"], col["yaw"], col["range"], z=col["z"], pitch=col["pitch"], min_range=0.3,
                      max_range=10.0, fov=fov, fov_v=fov_v, confidence=col["confidence"])
    got, _ = S.integrate_batched_3d(cfg, grid, MODEL, b, jnp.zeros(grid.shape, jnp.float32))
    origin = np.asarray(grid.origin, np.float64)
    want = integrate_3d_numpy(np.zeros(grid.shape), origin, RES, dicts, clamp=(-1e4, 1e4))
    assert np.abs(want).sum() > 1e3
    # every cell off by more than float32 noise must lie on a class boundary of some ping
    bad = np.argwhere(np.abs(np.asarray(got) - want) > 1e-3)
    c = origin[::-1] + (bad + 0.5) * RES  # (z, y, x) centres
    margin = np.full(len(bad), np.inf)
    for p in dicts:
        kind, R = classify_readings_np(np.array([p["range"]]), 0.3, 10.0)
        cls, *_, m = classify_cells_3d_np(c[:, 2], c[:, 1], c[:, 0], p["x"], p["y"], p["z"], p["yaw"], p["pitch"],
                                          fov / 2, fov_v / 2, float(R[0]), float(MODEL.eps), int(kind[0]), 10.0)
        margin = np.minimum(margin, m)
    assert np.all(margin < 1e-4), bad[margin >= 1e-4].tolist()
