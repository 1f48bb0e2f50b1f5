"""Batched replay: logs x configurations, chunked streaming, resume, failures, sharding."""

import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.replay.driver import FileLogSource, ObservationSource, replay, simlog_source, sweep_params
from jaxfusion.sim.scenarios import get_scenario, run_scenario
from jaxfusion.sim.to_log import write_simlog


@pytest.fixture(scope="module")
def logs():
    return [run_scenario("scenario2", 0, duration=3.0), run_scenario("scenario2", 1, duration=2.0)]


@pytest.fixture(scope="module")
def params():
    return jf.fusion_params()


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_batched_replay_equals_each_log_alone(logs, params):
    both = replay(logs, params, chunk_s=1.0, workers=1)  # one group: both logs stepped together
    for i, log in enumerate(logs):
        alone = replay([log], params, chunk_s=1.0)
        np.testing.assert_array_equal(np.asarray(both.merged(params, i).costmap), np.asarray(alone.merged(params).costmap))
        n = alone.step_metrics["hit"].shape[2]
        np.testing.assert_array_equal(both.step_metrics["gate_C"][i, 0, :n], alone.step_metrics["gate_C"][0, 0])
    # the shorter log was padded with steps that change nothing
    n1 = simlog_source(logs[1]).n_steps
    assert both.step_metrics["hit"].shape[2] > n1 and both.step_metrics["hit"][1, 0, n1:].sum() == 0
    assert both.step_metrics["ignored"][1, 0, n1:].sum() == 0  # padded readings are not counted


def test_worker_threads_give_the_result_of_one_group(logs, params):
    one = replay(logs, params, chunk_s=1.0, workers=1)
    two = replay(logs, params, chunk_s=1.0, workers=2)  # one log per thread
    assert two.states.us_logodds.shape == one.states.us_logodds.shape
    for i in range(len(logs)):
        np.testing.assert_array_equal(np.asarray(two.merged(params, i).costmap), np.asarray(one.merged(params, i).costmap))
    for k, v in one.step_metrics.items():
        np.testing.assert_array_equal(two.step_metrics[k], v, err_msg=k)
    np.testing.assert_allclose(np.asarray(two.states.us_logodds), np.asarray(one.states.us_logodds), atol=1e-5)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers must be a positive int"):
            replay(logs, params, chunk_s=1.0, workers=bad)


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_chunking_does_not_change_the_result(logs, params):
    a = replay(logs[:1], params, chunk_s=1.0)
    b = replay(logs[:1], params, chunk_s=3.0)
    np.testing.assert_allclose(np.asarray(a.states.us_logodds), np.asarray(b.states.us_logodds), atol=1e-6)
    assert a.chunks_done > b.chunks_done


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_sweep_over_configurations_equals_separate_runs(logs, params):
    # the prior too: an array leaf, so each configuration starts its map at its own
    ps = sweep_params(params, threshold=[0.55, 0.7], model__sigma_r=[0.03, 0.05], update__prior=[0.5, 0.3])
    r = replay(logs[:1], ps, chunk_s=1.0)
    assert r.n_configs == 2
    for c, (thr, sig, prior) in enumerate([(0.55, 0.03, 0.5), (0.7, 0.05, 0.3)]):
        single = jf.fusion_params(threshold=thr, model=jf.ForouherGaussian(sigma_r=sig), prior=prior)
        one = replay(logs[:1], single, chunk_s=1.0)
        a, b = r.merged(ps, 0, c), one.merged(single)
        np.testing.assert_array_equal(np.asarray(a.costmap), np.asarray(b.costmap))
        np.testing.assert_allclose(np.asarray(a.us_prob), np.asarray(b.us_prob), atol=1e-6)
    assert np.isclose(float(np.asarray(r.merged(ps, 0, 1).us_prob)[~np.asarray(r.states.us_observed[0, 1])][0]), 0.3)


def test_sweep_params_rejects_unknown_fields_and_ragged_lists(params):
    with pytest.raises(ValueError, match="unknown parameter 'model__nope'"):
        sweep_params(params, model__nope=[1.0])
    with pytest.raises(ValueError, match="same length"):
        sweep_params(params, threshold=[0.5, 0.6], model__sigma_r=[0.03])
    with pytest.raises(ValueError, match=r"prior must be a probability in \(0, 1\), got 1.5"):
        sweep_params(params, update__prior=[0.5, 1.5])


def test_interrupted_replay_resumes_from_its_last_chunk(logs, params, tmp_path):
    full = replay(logs[:1], params, chunk_s=1.0)

    class Stop(Exception):
        pass

    def stop_after_two(ci, states, m):
        # on_chunk runs before its chunk's state is saved: failing in chunk 2 leaves chunks 0, 1
        if ci == 2:
            raise Stop

    with pytest.raises(Stop):
        replay(logs[:1], params, chunk_s=1.0, out_dir=tmp_path, on_chunk=stop_after_two)
    assert (tmp_path / "replay_state.npz").exists()
    seen = []
    resumed = replay(logs[:1], params, chunk_s=1.0, out_dir=tmp_path, resume=True, on_chunk=lambda ci, s, m: seen.append(ci))
    assert seen[0] == 2  # chunks 0 and 1 were not run again
    np.testing.assert_array_equal(np.asarray(resumed.states.us_logodds), np.asarray(full.states.us_logodds))
    np.testing.assert_array_equal(resumed.step_metrics["hit"], full.step_metrics["hit"])
    # the metrics of the chunks done are in the state file itself, saved with the state
    assert not (tmp_path / "replay_metrics.npz").exists()


def test_resume_refuses_a_state_from_another_run(logs, params, tmp_path):
    replay(logs[:1], params, chunk_s=1.0, out_dir=tmp_path)
    with pytest.raises(ValueError, match="belongs to another run"):
        replay(logs[1:], params, chunk_s=1.0, out_dir=tmp_path, resume=True)


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_a_corrupt_log_fails_alone_and_is_named(logs, params, tmp_path):
    good = tmp_path / "good.jflog"
    write_simlog(logs[0], good)
    bad = tmp_path / "bad.jflog"
    write_simlog(logs[1], bad)
    part = next(bad.glob("ranges-*.parquet"))
    part.write_bytes(part.read_bytes()[:100])  # truncated
    r = replay([good, bad], params, chunk_s=1.0)
    assert r.names == ["good.jflog"]
    assert len(r.failed) == 1 and "bad.jflog" in r.failed[0][0] and "ranges" in r.failed[0][1]


def test_replay_from_disk_matches_replay_in_memory(logs, params, tmp_path):
    path = tmp_path / "run.jflog"
    write_simlog(logs[0], path)
    disk = replay([path], params, chunk_s=1.0)
    mem = replay([logs[0]], params, chunk_s=1.0)
    a, b = np.asarray(disk.merged(params).occupied), np.asarray(mem.merged(params).occupied)
    assert a.sum() > 50 and (a ^ b).sum() <= 0.02 * b.sum()  # pose interpolation may move a cell or two


SHARD_SCRIPT = r"""
import numpy as np, jax, jaxfusion as jf
from jaxfusion.replay.driver import replay
from jaxfusion.sim.scenarios import run_scenario
assert len(jax.devices()) == 2, jax.devices()
logs = [run_scenario("scenario2", s, duration=1.0) for s in (0, 1)]
p = jf.fusion_params()
a = replay(logs, p, chunk_s=1.0, shard=True)
b = replay(logs, p, chunk_s=1.0, shard=False)
assert a.sharded and not b.sharded
np.testing.assert_array_equal(np.asarray(a.states.us_logodds), np.asarray(b.states.us_logodds))
np.testing.assert_array_equal(np.asarray(a.states.voxels), np.asarray(b.states.voxels))
print("SHARDED-OK")
"""


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_sharded_replay_over_two_devices_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], env=env, capture_output=True, text=True, timeout=600,
                         cwd=pathlib.Path(__file__).resolve().parents[3])
    assert "SHARDED-OK" in out.stdout, out.stderr[-3000:]


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
@pytest.mark.parametrize("fixed", [True, False])
def test_the_prior_reaches_the_map_of_a_log_replayed_from_disk(logs, tmp_path, fixed):
    # every path that builds a state starts from logit(prior) (jaxfusion.init_state): a fixed
    # grid once started from log-odds 0 whatever the prior
    path = tmp_path / "run.jflog"
    write_simlog(logs[1], path)
    src = FileLogSource(path, dt=0.1, chunk_s=1.0)
    p = jf.fusion_params(prior=0.3, rolling=not fixed)
    grid = get_scenario("scenario2").grid(0.03) if fixed else None
    r = replay([src], p, chunk_s=1.0, grid=grid)
    st = jax.tree_util.tree_map(lambda a: a[0, 0], r.states)
    if fixed:
        assert st.grid.shape == grid.shape
    seen = np.asarray(st.us_observed)
    assert 100 < seen.sum() < seen.size
    np.testing.assert_allclose(np.asarray(st.us_logodds)[~seen], -0.84729785, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(r.merged(p).us_prob)[~seen], 0.3, rtol=1e-5)


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
def test_run_chunked_carries_the_state_to_the_result_of_one_scan(logs):
    from jaxfusion.replay import run_chunked
    from jaxfusion.replay.timeline import observations_from_simlog

    obs, _ = observations_from_simlog(logs[1], dt=0.1)
    T = int(obs.robot.shape[0])
    p = jf.fusion_params(rolling=False)
    grid = get_scenario("scenario2").grid(0.03)
    whole, whole_info = jf.run(p, jf.init_state(p, grid=grid), obs)
    chunks = list(run_chunked(p, jf.init_state(p, grid=grid), obs, 7))  # T is not a multiple of 7: the last is padded
    assert T % 7 and [c[0] for c in chunks] == list(range(7, T, 7)) + [T]
    assert sum(int(c[2].gate.shape[0]) for c in chunks) == T  # the real rows only
    np.testing.assert_array_equal(np.concatenate([np.asarray(c[2].gate) for c in chunks]), np.asarray(whole_info.gate))
    final = chunks[-1][1]
    np.testing.assert_allclose(np.asarray(final.us_logodds), np.asarray(whole.us_logodds), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(final.us_observed), np.asarray(whole.us_observed))
    np.testing.assert_array_equal(np.asarray(final.voxels), np.asarray(whole.voxels))
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="every must be a positive int"):
            next(run_chunked(p, final, obs, bad))


@pytest.mark.slow  # over 5 s on 2 cores: out of the fast subset
@pytest.mark.parametrize("use_camera", [False, True])
def test_a_log_stamped_in_unix_epoch_maps_as_the_same_log_stamped_from_zero(logs, tmp_path, use_camera):
    # real logs carry stamps near 1.7e9 s, where doubles are 2.4e-7 s apart: `b - 1e-9 == b` there,
    # and a 1 s chunk at dt 0.1 once needed 11 bins for 10 (a "more camera frames than cameras"
    # error for a log with no camera). Times since the log's start bin the same at any epoch.
    import dataclasses

    log = logs[1] if use_camera else dataclasses.replace(logs[1], camera=None, cam_time=logs[1].cam_time[:0])
    epoch = 1.7e9
    shifted = dataclasses.replace(log, pose_time=log.pose_time + epoch, us_time=log.us_time + epoch,
                                  cam_time=log.cam_time + epoch)
    a, b = tmp_path / "zero.jflog", tmp_path / "epoch.jflog"
    write_simlog(log, a)
    write_simlog(shifted, b)
    p = jf.fusion_params(rolling=False)
    grid = get_scenario("scenario2").grid(0.03)
    ra = replay([FileLogSource(a, dt=0.1, chunk_s=1.0)], p, chunk_s=1.0, grid=grid)
    rb = replay([FileLogSource(b, dt=0.1, chunk_s=1.0)], p, chunk_s=1.0, grid=grid)
    assert ra.failed == [] and rb.failed == [] and len(ra.names) == len(rb.names) == 1
    ma, mb = ra.merged(p), rb.merged(p)
    assert np.asarray(ma.occupied).sum() > 20
    np.testing.assert_array_equal(np.asarray(ma.occupied), np.asarray(mb.occupied))
    np.testing.assert_array_equal(np.asarray(ma.known), np.asarray(mb.known))
    # stamps at 1.7e9 s hold the times to 1.2e-7 s: poses interpolated there move by < 1e-7 m
    np.testing.assert_allclose(np.asarray(rb.states.us_logodds), np.asarray(ra.states.us_logodds), atol=1e-4)
    # every reading and frame is counted once at either epoch; a frame stamped exactly on a step
    # boundary (the simulator's 0.2 s frames) may land a step earlier at 1.7e9 s, where its
    # stamp is stored 1e-7 s early: that is the stamps' own precision, so compare totals
    for k, v in ra.step_metrics.items():
        w = rb.step_metrics[k]
        if k == "observed_cells":  # a level, not a count: the final maps observe the same cells
            assert int(np.asarray(v)[..., -1].sum()) == int(np.asarray(w)[..., -1].sum()), k
        else:
            assert int(np.sum(v)) == int(np.sum(w)), k


def _log_of_ten_readings(path):
    """A log whose 10 readings are 4 hits, 2 no-echoes, 1 too close and 3 ignored, 1 to 3 in a
    0.1 s step (so every step pads its beams)."""
    from jaxfusion.io.log import LogWriter

    t = [0.01, 0.02, 0.03, 0.15, 0.25, 0.26, 0.45, 0.55, 0.56, 0.57]
    r = [1.0, 1.2, np.nan, np.inf, -np.inf, 5.0, 0.01, 2.0, 3.9, 4.0]
    with LogWriter(path) as w:
        w.add_sensor("us0", "ultrasound", x=0.1, y=0.0, yaw=0.0)
        w.write_ranges(t, "us0", r, min_range=0.05, max_range=4.0, fov=0.5)
        w.write_poses([0.0, 0.3, 0.6], [0.0, 0.1, 0.2], [0.0, 0.0, 0.0], 0.0)
    return path, {"hit": 4, "no_echo": 2, "too_close": 1, "ignored": 3}


def test_replay_counts_readings_not_the_padding_of_a_steps_beams(params, tmp_path):
    path, kinds = _log_of_ten_readings(tmp_path / "ten.jflog")
    src = FileLogSource(path, dt=0.1, chunk_s=0.4)
    assert src.max_beams > 3  # a step holds at most 3 readings: the rest of its beams is padding
    widths = []
    r = replay([src], params, chunk_s=0.4, on_steps=lambda ci, steps, gate: widths.append(gate.shape[-1]))
    # and the step's beams are padded further, to a static size shared with similar logs
    from jaxfusion.replay.driver import static_size

    assert src.max_beams != static_size(src.max_beams) and set(widths) == {static_size(src.max_beams)}
    assert {k: int(r.step_metrics[k].sum()) for k in kinds} == kinds
    # and per step: the readings of each 0.1 s bin, whatever the padding
    per_step = sum(r.step_metrics[k][0, 0] for k in kinds)
    assert per_step[:6].tolist() == [3, 1, 2, 0, 1, 3]


def test_an_observation_source_counts_the_readings_it_is_given(logs, params):
    from jaxfusion.replay.timeline import observations_from_simlog

    obs, info = observations_from_simlog(logs[1])
    r = replay([ObservationSource("s", obs, readings=info.readings_per_step)], params, chunk_s=1.0)
    kinds = ("hit", "no_echo", "too_close", "ignored")
    assert sum(int(r.step_metrics[k].sum()) for k in kinds) == info.n_readings == len(logs[1].us_time)
    with pytest.raises(ValueError, match=r"readings must be \(\d+,\) ints"):
        ObservationSource("s", obs, readings=np.zeros(3))


def test_file_source_keeps_every_kth_frame_of_each_camera_across_chunks(tmp_path):
    log = run_scenario("scenario1", 0, duration=2.0)
    path = tmp_path / "run.jflog"
    write_simlog(log, path)

    def frames(src, order):
        got = {}
        for i in order:
            o = src.chunk(i, src.steps_per_chunk, src.max_beams, src.max_points)
            got[i] = np.asarray(o.has_frame).sum()
        return got

    every = FileLogSource(path, dt=0.1, chunk_s=0.5)
    third = FileLogSource(path, dt=0.1, chunk_s=0.5, frame_every=3)
    n_all = sum(frames(every, range(every.n_chunks)).values())
    in_order = frames(third, range(third.n_chunks))
    per_cam = np.bincount(log.cam_camera)
    assert n_all == len(log.cam_time)
    assert sum(in_order.values()) == int(sum((n + 2) // 3 for n in per_cam)) < n_all
    assert third.frames_skipped == n_all - sum(in_order.values())
    # a resumed replay reads from a later chunk first: the frame count is carried over
    resumed = FileLogSource(path, dt=0.1, chunk_s=0.5, frame_every=3)
    assert frames(resumed, range(2, resumed.n_chunks)) == {i: in_order[i] for i in range(2, third.n_chunks)}


def test_a_replays_merged_map_is_one_compiled_program(params, caplog):
    # the map at the end of every replay: op by op the camera layer, the filter and the merge
    # were about 20 programs, each compiled afresh by every process that maps
    import logging

    from jaxfusion.replay.driver import ReplayResult

    st = jf.init_state(params, grid=jf.make_grid((0.0, 0.0), 0.03, (37, 41)))  # a shape no other test maps
    states = jax.tree_util.tree_map(lambda a: np.stack([np.asarray(a)] * 2)[:, None], st)  # 2 logs, 1 config
    res = ReplayResult(names=["x", "y"], states=states, step_metrics={}, failed=[], chunks_done=1, n_configs=1,
                       sharded=False)
    with jax.log_compiles(), caplog.at_level(logging.WARNING, logger="jax"):
        maps = [res.merged(params, i) for i in range(2)]  # one program for every log
        jax.block_until_ready(maps[-1].costmap)
    compiles = [r.getMessage() for r in caplog.records if "Finished XLA compilation" in r.getMessage()]
    assert len(compiles) == 1 and "_merged_at" in compiles[0], compiles
    for m in maps:
        np.testing.assert_array_equal(np.asarray(m.costmap), np.asarray(jf.merged(params, st).costmap))
