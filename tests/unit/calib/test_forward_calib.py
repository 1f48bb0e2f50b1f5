"""The calibrated forward model of ``experiments.calibrate_sensors --forward``."""

from __future__ import annotations

import numpy as np
import pytest

import calib


class _Fit:
    """A range fit of three sensors (the one method the forward model reads)."""

    vals = {"sigma": [0.02, 0.03, 0.025], "lambda_short": [0.5, 2.0, 1.0], "w_hit": [0.7, 0.8, 0.9],
            "w_short": [0.1, 0.05, 0.02], "w_max": [0.1, 0.1, 0.05], "w_rand": [0.1, 0.05, 0.03]}

    def value(self, name):
        return np.asarray(self.vals[name])


def test_forward_model_from_fit_takes_the_median_beam_mixture_over_sensors():
    m = calib.forward_model_from_fit(_Fit(), max_range=3.0)
    assert float(m.sigma) == pytest.approx(0.025) and float(m.lambda_short) == pytest.approx(1.0)
    w = np.array([0.8, 0.05, 0.1, 0.05])
    np.testing.assert_allclose([float(m.w_hit), float(m.w_short), float(m.w_max), float(m.w_rand)], w / w.sum(),
                               rtol=1e-6)
    assert m.n_samples == 100  # 3 m at the default 0.03 m step


def test_forward_model_from_fit_keeps_the_models_checks():
    with pytest.raises(ValueError, match="max_range"):
        calib.forward_model_from_fit(_Fit(), max_range=0.0)


def test_check_seeds_accepts_distinct_non_negative_ints_in_order():
    assert calib.check_seeds([0, 3, 1]) == (0, 3, 1)
    assert calib.check_seeds((np.int64(2),)) == (2,)


@pytest.mark.parametrize("bad", [[], [-1], [0, 0], [1.5], [True], 3, None])
def test_check_seeds_names_seeds_for_a_bad_value(bad):
    with pytest.raises(ValueError, match="seeds must be"):
        calib.check_seeds(bad)


def test_seed_keys_keep_seed_zeros_old_names_and_name_the_others():
    from calib._pipelines import _seed_key
    assert _seed_key("scenario1", 0) == "scenario1"
    assert _seed_key("scenario2", 3) == "scenario2/seed3"


def test_calibrate_sensors_refuses_a_repeated_seed_as_a_usage_error_before_fitting(capsys):
    from experiments import calibrate_sensors
    with pytest.raises(SystemExit) as e:
        calibrate_sensors.main(["--seeds", "1", "1", "--out", "/nonexistent/never-written"])
    assert e.value.code == 2
    assert "seeds must be" in capsys.readouterr().err
