"""A params file with a model per sensor (the ``sensors`` section ``jaxfusion calibrate`` writes)
through ``jaxfusion sweep`` and ``jaxfusion replay --resume`` as a user types them: the sweep maps
each sensor with its own model and opening angle as ``replay --params`` does (the swept
``sigma_r`` is every sensor's), and a resume with another params file is refused instead of taking
the first file's finished map (or saved state) as its own."""

import argparse
import math
import re

import numpy as np
import pytest

import calib
import jaxfusion as jf
from calib._params_io import model_to_params
from jaxfusion import cli
from jaxfusion.replay.driver import replay
from jaxfusion.sim.to_log import write_simlog

SIGMA_R, THRESHOLD = 0.03, 0.6


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """An 8 s run of the 8-sensor ring (512 readings) and two params files: ``own`` (us0-us3
    with their own model at 0.3 rad, the others with the file's one at 0.6 rad) and ``own_wide``
    (``own`` with us0-us3 at 0.9 rad: the same arrays, other opening angles)."""
    d = tmp_path_factory.mktemp("per_sensor")
    log = calib.srf08_calibration_log(fov=math.radians(35.0), range_noise=0.02, duration=8.0, seed=4)
    write_simlog(log, d / "run.jflog", true_poses=True)
    doc = {"fov": 0.6, "inverse_model": model_to_params(jf.ForouherGaussian())}
    own = lambda fov: dict(doc, sensors={f"us{i}": {"fov": fov, "inverse_model": model_to_params(  # noqa: E731
        jf.ForouherGaussian(sigma_r=0.02, amp_occ=0.45))} for i in range(4)})
    files = {"own": own(0.3), "own_wide": own(0.9)}
    for name, dd in files.items():
        calib.save_params(d / f"{name}.json", dd)
    return d / "run.jflog", {name: d / f"{name}.json" for name in files}


def _sweep(log, params, capsys) -> int:
    rc = cli.main(["sweep", str(log), "--params", str(params), "--threshold", str(THRESHOLD),
                   "--sigma-r", str(SIGMA_R), "--dt", "0.5"])
    out = capsys.readouterr().out
    assert rc == cli.EXIT_OK, out
    (m,) = re.findall(r"  occupied (\d+)  gate C \d+ beams$", out, flags=re.M)
    return int(m)


def test_sweep_maps_each_sensor_of_a_params_file_with_its_own_model_as_replay_does(logs, capsys):
    log, files = logs
    own = _sweep(log, files["own"], capsys)
    # what replay --params maps with (the CLI's reading of the file), at the sweep's threshold and sigma_r
    p = cli._params_from(argparse.Namespace(config=None, params=str(files["own"])))
    assert p.sensor_ids == ("us0", "us1", "us2", "us3") and p.sensor_fov == (0.3,) * 4
    p = _with_sigma_r(p, SIGMA_R)
    res = replay([str(log)], p, dt=0.5)
    assert not res.failed, res.failed
    assert own == int(np.asarray(res.merged(p).occupied).sum())
    # (that a sensor's own model changes the map is test_calibrate_logs' two-cone test)


def _with_sigma_r(p, value):
    import equinox as eqx
    import jax.numpy as jnp

    p = eqx.tree_at(lambda q: q.threshold, p, jnp.float32(THRESHOLD))
    return eqx.tree_at(lambda q: q.model.sigma_r, p, jnp.full(jnp.shape(p.model.sigma_r), value, jnp.float32))


def test_resume_with_another_params_file_is_refused_and_keeps_the_first_map(logs, tmp_path, capsys):
    log, files = logs
    out = tmp_path / "o"
    base = ["replay", str(log), "--out", str(out), "--record-every", "0", "--dt", "0.5"]
    assert cli.main([*base, "--params", str(files["own"])]) == cli.EXIT_OK
    with np.load(out / "run.jflog.map.npz") as z:
        first = z["costmap"].copy()
    capsys.readouterr()
    # the same model arrays, other opening angles: another run, whose state this is not
    assert cli.main([*base, "--params", str(files["own_wide"]), "--resume"]) == cli.EXIT_FAILED
    c = capsys.readouterr()
    assert "complete already" not in c.out
    assert "replay_state.npz: the saved replay state belongs to another run" in c.err and "Traceback" not in c.err
    with np.load(out / "run.jflog.map.npz") as z:
        np.testing.assert_array_equal(z["costmap"], first)
    # the first file again: complete, nothing to do
    assert cli.main([*base, "--params", str(files["own"]), "--resume"]) == cli.EXIT_OK
    assert "complete already" in capsys.readouterr().out
