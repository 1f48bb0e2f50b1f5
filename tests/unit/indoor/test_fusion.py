"""The fusion step of Forouher et al. (initial state, gate in the step, merge, rolling window), on
hand-made geometries."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.codes import VOXEL_FREE, VOXEL_MARKED, VOXEL_UNKNOWN
from jaxfusion.core import update as core_update

FOV = np.radians(35)


def _params(**kw):
    kw.setdefault("rolling", False)
    return jf.fusion_params(**kw)


def _state_with_camera(params, obstacles_xy=(), free=True):
    """A 6 m window on [0, 6]^2 whose camera layer holds the given obstacle points."""
    st = jf.init_state(params, centre=(3.0, 3.0))
    vox = np.asarray(st.voxels).copy()
    if free:
        vox[:] = VOXEL_FREE
    for x, y in obstacles_xy:
        vox[0, int(y / 0.03), int(x / 0.03)] = VOXEL_MARKED
    return jf.FusionState(grid=st.grid, us_logodds=st.us_logodds, us_observed=st.us_observed,
                          voxels=jnp.asarray(vox))


# The hand-made steps below share one observation shape, so each params compiles the step once
# for the file: clouds padded (masked) to CLOUD points and beams to BEAMS with NaN readings,
# which the step ignores (REP-117) and counts as ignored.
CLOUD, BEAMS = 16, 2


def _beams(x, y, yaw, r):
    x, y, yaw, r = (np.atleast_1d(np.asarray(a, np.float64)) for a in (x, y, yaw, r))
    pad = BEAMS - len(r)
    x, y, yaw, r = (np.concatenate([a, np.full(pad, fill)]) for a, fill in ((x, 0.0), (y, 0.0), (yaw, 0.0),
                                                                             (r, np.nan)))
    return jf.make_beams(x, y, yaw, r, min_range=0.02, max_range=3.0, fov=FOV)


def _obs(x, y, yaw, r, robot=None, **frame):
    return jf.make_observation(robot if robot is not None else (3.0, 3.0, 0.0), _beams(x, y, yaw, r),
                               max_points=CLOUD, **frame)


def _areas(params, st, x, y, yaw, r):
    upd = core_update.beam_updates(params.update, st.grid, params.model,
                          jf.make_beams([x], [y], [yaw], [r], min_range=0.02, max_range=3.0, fov=FOV))
    H, W = st.grid.shape
    flat, mark, clear = (np.asarray(a[0]).ravel() for a in (upd.flat, upd.marking, upd.clearing))
    ok = flat < H * W
    return flat[ok & mark], flat[ok & clear]


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_gate_case_c_applies_marking_when_the_camera_saw_nothing():
    p = _params()
    st = _state_with_camera(p)
    st2, info = jf.step_jit(p, st, _obs(1.0, 3.0, 0.0, 1.5))
    assert int(info.gate[0]) == jf.GATE_C
    mark, clear = _areas(p, st, 1.0, 3.0, 0.0, 1.5)
    L = np.asarray(st2.us_logodds).ravel()
    assert L[mark].max() > 0.3 and L[clear].max() < 0


def test_gate_case_a_skips_marking_when_the_camera_sees_the_echo():
    p = _params()
    st = _state_with_camera(p, [(2.505, 3.005)])
    st2, info = jf.step_jit(p, st, _obs(1.0, 3.0, 0.0, 1.5))
    assert int(info.gate[0]) == jf.GATE_A
    mark, clear = _areas(p, st, 1.0, 3.0, 0.0, 1.5)
    L = np.asarray(st2.us_logodds).ravel()
    assert np.all(L[mark] <= 0) and L[clear].max() < 0  # clearing still applied


def test_gate_case_b_suppresses_marking():
    p = _params()
    st = _state_with_camera(p, [(1.8, 3.005)])
    st2, info = jf.step_jit(p, st, _obs(1.0, 3.0, 0.0, 1.5))
    assert int(info.gate[0]) == jf.GATE_B
    mark, clear = _areas(p, st, 1.0, 3.0, 0.0, 1.5)
    L = np.asarray(st2.us_logodds).ravel()
    assert np.all(L[mark] <= 0) and L[clear].max() < 0


def test_gate_off_marks_regardless_of_the_camera():
    p = _params(gate=False)
    st = _state_with_camera(p, [(1.8, 3.005)])
    st2, _ = jf.step_jit(p, st, _obs(1.0, 3.0, 0.0, 1.5))
    mark, _ = _areas(p, st, 1.0, 3.0, 0.0, 1.5)
    assert np.asarray(st2.us_logodds).ravel()[mark].max() > 0.3


def _drive_at_pane(p, st, pane_x=2.5, n=6):
    for i in range(n):
        y = 2.8 + 0.08 * i
        st, _ = jf.step_jit(p, st, _obs([1.0, 1.0], [y, y + 0.04], [0.0, 0.05], [pane_x - 1.0, pane_x - 1.0 + 0.002]))
    return st


def test_glass_pane_seen_only_by_ultrasound_ends_up_in_the_fused_map():
    p = _params()
    st = _drive_at_pane(p, _state_with_camera(p))  # the camera sees free space through the glass
    m = jf.merged_jit(p, st)
    pane_cells = np.asarray(m.occupied)[95:105, 82:85]  # y 2.85..3.15, x ~2.46..2.55
    assert pane_cells.any(axis=1).mean() >= 0.9
    assert not np.asarray(m.camera_occupied).any()


def test_box_seen_by_both_is_not_doubled_or_widened():
    p = _params()
    box = [(2.5, 2.85 + 0.03 * i) for i in range(11)]
    st = _drive_at_pane(p, _state_with_camera(p, box))
    m = jf.merged_jit(p, st)
    np.testing.assert_array_equal(np.asarray(m.occupied), np.asarray(m.camera_occupied))


def test_ultrasound_clearing_never_removes_a_camera_obstacle_from_the_merge():
    p = _params()
    st = _state_with_camera(p, [(1.8, 3.005)])
    for _ in range(5):
        st, _ = jf.step_jit(p, st, _obs(1.0, 3.0, 0.0, 1.5))
    iy, ix = int(3.005 / 0.03), int(1.8 / 0.03)
    assert float(st.us_logodds[iy, ix]) < 0  # ultrasound says free there ...
    m = jf.merged_jit(p, st)
    assert bool(m.occupied[iy, ix]) and int(m.costmap[iy, ix]) == jf.LETHAL  # ... the camera wins


def test_merge_conventions_free_lethal_unknown():
    p = _params()
    st = _state_with_camera(p, [(1.8, 3.005)], free=False)
    st, _ = jf.step_jit(p, st, _obs(1.0, 3.0, 0.0, 1.5))
    m = jf.merged_jit(p, st)
    cm, og = np.asarray(m.costmap), np.asarray(m.occupancy)
    assert set(np.unique(cm)) <= {0, 254, 255} and set(np.unique(og)) <= {-1, 0, 100}
    np.testing.assert_array_equal(cm == 255, og == -1)
    np.testing.assert_array_equal(cm == 254, og == 100)
    assert cm[0, 0] == 255 and cm[100, 40] == 0  # never seen; cleared by the beam


@pytest.mark.parametrize("move", [(0.5, 0.0), (-0.5, 0.0), (0.0, 0.5), (0.0, -0.5), (0.37, -0.41), (-0.9, 0.8)])
def test_rolling_window_keeps_world_fixed_obstacles_in_place(move):
    p = _params(rolling=True)
    obst = [(3.31, 3.31), (2.0, 4.4), (4.1, 1.9)]
    st = _state_with_camera(p, obst)
    st = jf.FusionState(grid=st.grid, us_logodds=st.us_logodds.at[110, 60].set(2.0),
                        us_observed=st.us_observed.at[110, 60].set(True), voxels=st.voxels)
    robot = (3.0 + move[0], 3.0 + move[1], 0.0)
    st2, _ = jf.step_jit(p, st, _obs(0.0, 0.0, 0.0, np.nan, robot=robot))
    m = jf.merged_jit(p, st2)
    idx, ok = jf.world_to_cell(st2.grid, jnp.asarray(obst, jnp.float32))
    for (ix, iy), inside in zip(np.asarray(idx), np.asarray(ok)):
        if inside:
            assert bool(m.camera_occupied[iy, ix])
    assert int(np.asarray(m.camera_occupied).sum()) == int(np.asarray(ok).sum())
    # the ultrasound layer moved with it
    (ix, iy), inside = jf.world_to_cell(st2.grid, jnp.asarray([60.5 * 0.03, 110.5 * 0.03], jnp.float32))
    if bool(inside):
        assert float(st2.us_logodds[int(iy), int(ix)]) == 2.0
    # the window is centred on the robot, snapped to whole cells
    np.testing.assert_allclose(np.asarray(st2.grid.origin) + 3.0, robot[:2], atol=0.031)


L_PRIOR_03 = -0.84729785  # logit(0.3) in float32


@pytest.mark.parametrize("fixed", [False, True])
def test_init_state_starts_every_cell_at_the_prior_on_a_rolling_window_and_a_fixed_grid(fixed):
    grid = jf.make_grid((-1.0, 2.0), 0.03, (50, 70)) if fixed else None
    st = jf.init_state(_params(prior=0.3, rolling=not fixed), grid=grid)
    assert st.grid.shape == ((50, 70) if fixed else (200, 200))
    if fixed:
        np.testing.assert_array_equal(np.asarray(st.grid.origin), np.asarray(grid.origin))
    L = np.asarray(st.us_logodds)
    assert L.dtype == np.float32
    np.testing.assert_allclose(L, L_PRIOR_03, rtol=1e-6)
    assert not np.asarray(st.us_observed).any()
    assert (np.asarray(st.voxels) == VOXEL_UNKNOWN).all()
    # the default prior 0.5 is log-odds +0.0 exactly, as every map before the prior reached fixed grids
    L0 = np.asarray(jf.init_state(_params(rolling=not fixed), grid=grid).us_logodds)
    assert np.all(L0 == 0.0) and not np.signbit(L0).any()


@pytest.mark.parametrize("rolling", [False, True])
def test_the_prior_stays_in_the_cells_a_step_does_not_observe(rolling):
    p = _params(prior=0.3, rolling=rolling)
    grid = None if rolling else jf.make_grid((0.0, 0.0), 0.03, (200, 200))
    st = jf.init_state(p, grid=grid, centre=(3.0, 3.0))
    st2, _ = jf.step_jit(p, st, _obs(2.0, 3.0, 0.0, 1.0))
    seen = np.asarray(st2.us_observed)
    assert 0 < seen.sum() < seen.size
    np.testing.assert_allclose(np.asarray(st2.us_logodds)[~seen], L_PRIOR_03, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jf.merged_jit(p, st2).us_prob)[~seen], 0.3, rtol=1e-5)


def test_init_state_rejects_a_grid_it_cannot_map_on():
    p = _params()
    with pytest.raises(ValueError, match=r"grid must be a 2D Grid, got \(2, 3, 4\)"):
        jf.init_state(p, grid=jf.make_grid((0.0, 0.0, 0.0), 0.03, (2, 3, 4)))
    with pytest.raises(ValueError, match="grid must be a 2D Grid, got tuple"):
        jf.init_state(p, grid=(10, 10))
    with pytest.raises(ValueError, match=r"grid must have the params' resolution 0.03 m, got 0.05 m"):
        jf.init_state(p, grid=jf.make_grid((0.0, 0.0), 0.05, (10, 10)))


def test_run_over_a_log_equals_stepping():
    p = _params(rolling=True)
    st = _state_with_camera(p, [(3.3, 3.3)])
    obs = [_obs([2.0 + 0.1 * t], [3.0], [0.3 * t], [1.0 + 0.1 * t], robot=(2.9 + 0.05 * t, 3.0, 0.0)) for t in range(5)]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *obs)
    final, infos = jf.run(p, st, stacked)
    s = st
    for o in obs:
        s, _ = jf.step_jit(p, s, o)
    np.testing.assert_allclose(np.asarray(final.us_logodds), np.asarray(s.us_logodds), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(final.voxels), np.asarray(s.voxels))
    assert infos.gate.shape == (5, BEAMS)


def test_blind_frame_leaves_the_camera_layer_as_it_was():
    p = _params()
    st = _state_with_camera(p, [(3.3, 3.3)])
    o = _obs(1.0, 3.0, 0.0, np.nan, cloud=np.zeros((16, 3)), cloud_mask=np.zeros(16, bool),
             camera_pose=(3.0, 3.0, 0.5, 0.0, 0.0))
    st2, info = jf.step_jit(p, st, o)
    np.testing.assert_array_equal(np.asarray(st2.voxels), np.asarray(st.voxels))
    assert int(info.counts.ignored) == BEAMS  # its NaN reading and the padding's


def test_camera_only_map_is_the_fused_runs_camera_layer_with_the_ultrasound_at_its_start():
    # the glass-pane experiment takes its camera kind from the fused run's state on that ground
    fused, cam_only = _params(), _params(use_ultrasound=False)
    st = _state_with_camera(fused, free=False)
    rng = np.random.default_rng(7)
    pts = rng.uniform([4.0, 2.9, 0.1], [4.1, 3.1, 0.5], (16, 3)).astype(np.float32)  # a box 1 m ahead
    o = _obs(3.0, 3.0, 0.0, 1.0, cloud=pts, camera_pose=(3.0, 3.0, 0.5, 0.0, 0.0))
    s_f, _ = jf.step_jit(fused, st, o)
    s_c, _ = jf.step_jit(cam_only, st, o)
    assert np.any(np.asarray(s_f.voxels) != np.asarray(st.voxels))  # the camera saw the box
    assert np.any(np.asarray(s_f.us_logodds) != np.asarray(st.us_logodds))  # and the fused step the echo
    np.testing.assert_array_equal(np.asarray(s_c.voxels), np.asarray(s_f.voxels))
    np.testing.assert_array_equal(np.asarray(s_c.us_logodds), np.asarray(st.us_logodds))
    np.testing.assert_array_equal(np.asarray(s_c.us_observed), np.asarray(st.us_observed))
    derived = jf.FusionState(grid=s_f.grid, us_logodds=st.us_logodds, us_observed=st.us_observed, voxels=s_f.voxels)
    for a, want in zip(jax.tree_util.tree_leaves(jf.merged_jit(cam_only, derived)),
                       jax.tree_util.tree_leaves(jf.merged_jit(cam_only, s_c))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(want))


def test_nan_points_are_dropped_and_counted():
    p = _params()
    st = _state_with_camera(p)
    pts = np.array([[1.0, 0.0, 0.5], [np.nan, 0.0, 0.5], [np.inf, 1.0, 0.2]], np.float32)
    o = _obs(1.0, 3.0, 0.0, np.nan, cloud=pts, camera_pose=(3.0, 3.0, 0.5, 0.0, 0.0))
    _, info = jf.step_jit(p, st, o)
    assert int(info.camera.n_nonfinite) == 2 and int(info.camera.n_valid) == 1


@pytest.mark.parametrize("kwargs, match", [
    (dict(cloud=np.zeros((4, 2))), r"cloud must have shape \(N, 3\)"),
    (dict(cloud=np.zeros((4, 3))), "camera_pose is required"),
    (dict(cloud=np.zeros((4, 3)), camera_pose=(0, 0, np.nan, 0, 0)), "camera_pose must be finite"),
    (dict(cloud=np.zeros((4, 3)), cloud_mask=np.ones(3, bool), camera_pose=(0, 0, 0, 0, 0)), "cloud_mask must be a bool"),
    (dict(robot=(0.0, np.nan, 0.0)), "robot pose must be finite"),
    (dict(robot=(0.0, 0.0)), r"robot must have shape \(3,\)"),
])
def test_make_observation_rejects_bad_input(kwargs, match):
    b = jf.make_beams([1.0], [3.0], [0.0], [1.0], min_range=0.02, max_range=3.0, fov=FOV)
    args = dict(robot=(0.0, 0.0, 0.0), beams=b)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jf.make_observation(**args)


def test_fusion_params_rejects_bad_threshold():
    with pytest.raises(ValueError, match=r"threshold must be a probability in \(0, 1\)"):
        jf.fusion_params(threshold=1.5)


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_step_many_equals_stepping_each_run_alone():
    """Two runs stepped together (their beams as one batch) end where each ends alone: the
    camera layers exactly, the ultrasound log-odds to float rounding (a beam may be evaluated
    in another window of the set, compiled separately, as :func:`jaxfusion.step_many` says)."""
    from jaxfusion.replay.timeline import observations_from_simlog
    from jaxfusion.sim.scenarios import run_scenario

    params = jf.fusion_params()
    runs = []
    for seed in (0, 1):
        obs, _ = observations_from_simlog(run_scenario("scenario2", seed, duration=1.0), dt=0.1)
        runs.append(obs)
    T = min(int(o.robot.shape[0]) for o in runs)
    runs = [jax.tree_util.tree_map(lambda a: a[:T], o) for o in runs]
    states = [jf.init_state(params, centre=tuple(np.asarray(o.robot[0, :2]))) for o in runs]
    alone = [jf.run(params, s, o)[0] for s, o in zip(states, runs)]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    step_many = jax.jit(lambda s, o: jf.step_many(params, s, o))
    st = stack(states)
    obs = stack(runs)
    for t in range(T):
        st, info = step_many(st, jax.tree_util.tree_map(lambda a: a[:, t], obs))
    for n in range(2):
        np.testing.assert_allclose(np.asarray(st.us_logodds[n]), np.asarray(alone[n].us_logodds), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(st.voxels[n]), np.asarray(alone[n].voxels))
        np.testing.assert_array_equal(np.asarray(st.grid.origin[n]), np.asarray(alone[n].grid.origin))


@pytest.mark.parametrize("field, value, match", [
    ("robot", np.zeros(2, np.float32), r"obs.robot must have shape \(3\), got \(2,\)"),
    ("robot", np.zeros(4, np.float32), r"obs.robot must have shape \(3\), got \(4,\)"),
    ("cloud", np.zeros((8, 2), np.float32), r"obs.cloud must have shape \(\*, 3\), got \(8, 2\)"),
    ("camera_pose", np.eye(3, dtype=np.float32), r"obs.camera_pose must have shape \(4, 4\), got \(3, 3\)"),
])
def test_step_rejects_a_hand_built_observation_of_the_wrong_shape(field, value, match):
    import equinox as eqx

    p = _params(use_camera=False)
    st = jf.init_state(p, centre=(3.0, 3.0))
    obs = eqx.tree_at(lambda o: getattr(o, field), _obs(3.0, 3.0, 0.0, 1.0), jnp.asarray(value))
    with pytest.raises(ValueError, match=match):
        jf.step(p, st, obs)


def test_step_rejects_beams_whose_fields_differ_in_length():
    import equinox as eqx

    p = _params(use_camera=False)
    st = jf.init_state(p, centre=(3.0, 3.0))
    obs = _obs([3.0, 3.0], [3.0, 3.0], [0.0, 1.0], [1.0, 1.0])
    obs = eqx.tree_at(lambda o: o.beams.yaw, obs, jnp.zeros(3, jnp.float32))
    with pytest.raises(ValueError, match=r"obs.beams.yaw must have shape \(2\), got \(3,\)"):
        jf.step(p, st, obs)


# ------------------------------------------------------------------------------ Fig. 6 pre-processing, defaults


def test_step_with_preprocessing_off_feeds_the_raw_frame_to_the_voxel_layer():
    from jaxfusion.indoor import voxel_layer as cam

    params = jf.fusion_params(voxel_grid=False, outlier_removal=False)
    state = jf.init_state(params)
    rng = np.random.default_rng(4)
    cloud = np.concatenate([rng.uniform([1.0, -0.5, 0.1], [1.1, 0.5, 0.8], (200, 3))]).astype(np.float32)
    beams = jf.beams_from_mounts(np.zeros(3), np.zeros((1, 3)), np.array([np.nan]), min_range=0.02, max_range=3.0,
                                 fov=np.radians(35))
    obs = jf.make_observation(np.zeros(3), beams, cloud, camera_pose=(0.0, 0.0, 0.5, 0.0, 0.0))
    s, info = jf.step_jit(params, state, obs)
    want, _ = cam.update(state.voxels, state.grid, cloud, np.ones(200, bool), np.asarray(obs.camera_pose),
                         params.voxels)
    np.testing.assert_array_equal(np.asarray(s.voxels), np.asarray(want))
    assert int(info.preprocess.n_in) == 200 and int(info.preprocess.n_outliers) == 0
    on = jf.fusion_params(leaf_size=0.05, mean_k=10)
    _, info_on = jf.step_jit(on, jf.init_state(on), obs)
    assert int(info_on.preprocess.n_voxels) < 200  # the voxel grid ran


def test_defaults_come_from_one_place():
    import inspect

    from jaxfusion.eval import glass_panes as G
    from jaxfusion.indoor import defaults as D
    from jaxfusion.indoor.preprocess import preprocess_params

    p = jf.fusion_params()
    assert float(p.threshold) == np.float32(D.THRESHOLD) and p.rolling is D.ROLLING
    assert p.update.window.resolution == D.RESOLUTION
    assert p.preprocess == preprocess_params()
    sig = inspect.signature(jf.fusion_params).parameters
    for name, value in [("threshold", D.THRESHOLD), ("rolling", D.ROLLING), ("resolution", D.RESOLUTION),
                        ("frame_every", D.FRAME_EVERY), ("voxel_grid", D.VOXEL_GRID), ("leaf_size", D.LEAF_SIZE),
                        ("max_voxels", D.MAX_VOXELS), ("outlier_removal", D.OUTLIER_REMOVAL), ("mean_k", D.MEAN_K),
                        ("std_mul", D.STD_MUL)]:
        assert sig[name].default == value, name
    assert inspect.signature(jf.init_state).parameters["size_m"].default == D.WINDOW_M
    assert G.SETTINGS["threshold"] == D.THRESHOLD and G.SETTINGS["resolution"] == D.RESOLUTION
    for k in G.PREPROCESS_KEYS:
        assert G.SETTINGS[k] == getattr(D, k.upper()), k
    assert inspect.signature(jf.observations_from_simlog).parameters["frame_every"].default == D.FRAME_EVERY
