"""``--config`` of ``jaxfusion replay`` / ``sweep``: every pipeline setting, checked, with exit 3."""

import argparse
import json

import pytest

from jaxfusion import cli


def _args(tmp_path, cfg):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(cfg))
    return argparse.Namespace(config=str(path), params=None)


def test_config_sets_every_preprocessing_stage(tmp_path):
    p = cli._params_from(_args(tmp_path, {"frame_every": 3, "voxel_grid": False, "leaf_size": 0.05,
                                          "max_voxels": 4096, "outlier_removal": True, "mean_k": 20,
                                          "std_mul": 2.0, "threshold": 0.8}))
    pp = p.preprocess
    assert (pp.frame_every, pp.voxel_grid, pp.leaf_size, pp.max_voxels, pp.outlier_removal, pp.mean_k,
            pp.std_mul) == (3, False, 0.05, 4096, True, 20, 2.0)
    assert float(p.threshold) == pytest.approx(0.8)


@pytest.mark.parametrize("cfg, match", [
    ({"mean_k": 0}, "mean_k must be an int >= 1"),
    ({"frame_every": 2.5}, "frame_every must be an int >= 1"),
    ({"leaf_size": -0.1}, "leaf_size must be > 0"),
    ({"std_mul": -1}, "std_mul must be a finite number >= 0"),
    ({"max_voxels": 0}, "max_voxels must be an int >= 1"),
    ({"voxel_grid": "no"}, "voxel_grid must be true or false"),
    ({"threshold": 1.5}, "threshold"),
    ({"leaf": 0.03}, r"unknown setting\(s\) \['leaf'\]"),
])
def test_bad_config_values_name_the_key_and_range_and_exit_3(tmp_path, cfg, match, capsys):
    with pytest.raises(cli.InputError, match=match):
        cli._params_from(_args(tmp_path, cfg))
    log = tmp_path / "missing-log"
    log.mkdir()
    assert cli.main(["replay", str(log), "--config", str(tmp_path / "c.json"), "--out", str(tmp_path / "o")]) == \
        cli.EXIT_INPUT
    assert "c.json" in capsys.readouterr().err


def test_help_states_the_defaults_and_where_replay_differs(capsys):
    from jaxfusion.indoor import defaults as D

    with pytest.raises(SystemExit):
        cli.main(["replay", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert f"threshold {D.THRESHOLD}" in out and "frame_every" in out and "mean_k" in out
    assert "rolling window (the pipeline's default map)" in out and "fixed grid" in out
