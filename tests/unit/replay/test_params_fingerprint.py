"""The replay key of a params file with a model per sensor, and a sweep over such a file: the
sensors it names and their opening angles are part of the key, and a swept model value is
every sensor's."""

import dataclasses

import numpy as np

import jaxfusion as jf
from jaxfusion.core.update import stack_models
from jaxfusion.replay.driver import params_fingerprint, sweep_params


def _per_sensor(ids=("us0",), fov=(0.3,)):
    model = stack_models([jf.ForouherGaussian(sigma_r=0.02)] * len(ids) + [jf.ForouherGaussian()])
    return dataclasses.replace(jf.fusion_params(model=model), sensor_ids=ids, sensor_fov=fov)


def test_the_sensors_and_their_opening_angles_are_part_of_the_key():
    a = _per_sensor()
    assert params_fingerprint(a) == params_fingerprint(_per_sensor())
    assert params_fingerprint(a) != params_fingerprint(_per_sensor(fov=(0.9,)))  # the same arrays
    assert params_fingerprint(a) != params_fingerprint(_per_sensor(ids=("us1",)))
    assert params_fingerprint(a) != params_fingerprint(_per_sensor(fov=(None,)))


def test_every_static_setting_is_part_of_the_key():
    # switches, prior and clamps are static fields, not arrays: a resume with another --config
    # once matched the first run's key and continued from its map
    base = params_fingerprint(jf.fusion_params())
    assert base == params_fingerprint(jf.fusion_params())
    for kw in (dict(gate=False), dict(use_camera=False), dict(prior=0.3), dict(clamp_max=3.0),
               dict(voxel_grid=False), dict(outlier_removal=True), dict(rolling=False)):
        assert params_fingerprint(jf.fusion_params(**kw)) != base, kw
    assert params_fingerprint(jf.fusion_params(threshold=0.6)) != base  # an array, as before


def test_a_swept_model_value_is_every_sensors_and_the_others_stay_per_sensor():
    p = _per_sensor(ids=("us0", "us1"), fov=(0.3, 0.4))
    s = sweep_params(p, threshold=[0.6, 0.7], model__sigma_r=[0.03, 0.05])
    np.testing.assert_allclose(np.asarray(s.model.sigma_r), [[0.03] * 3, [0.05] * 3])
    amp = np.asarray(p.model.amp_occ)
    np.testing.assert_array_equal(np.asarray(s.model.amp_occ), np.stack([amp, amp]))
    assert s.sensor_ids == ("us0", "us1") and s.sensor_fov == (0.3, 0.4)
