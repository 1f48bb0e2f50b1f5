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
    ({"mean_k": 0}, r"c\.json: at mean_k: must lie in \[1, 256\], got 0"),
    ({"frame_every": 2.5}, r"c\.json: at frame_every: must be a whole number, got 2\.5"),
    ({"leaf_size": -0.1}, r"c\.json: at leaf_size: must lie in \[0\.001, 1\], got -0\.1"),
    ({"std_mul": -1}, r"c\.json: at std_mul: must lie in \[0, 100\], got -1"),
    ({"max_voxels": 0}, r"c\.json: at max_voxels: must lie in \[1, 1e\+06\], got 0"),
    ({"voxel_grid": "no"}, r"c\.json: at voxel_grid: must be true or false, got 'no'"),
    ({"threshold": 1.5}, r"c\.json: at threshold: must lie in \[0, 1\], got 1\.5"),
    ({"threshold": 1.0}, r"c\.json: threshold must"),  # the open interval: fusion_params' check, with the file
    ({"leaf": 0.03}, r"c\.json: unknown setting 'leaf'; known: clamp_max, clamp_min, frame_every"),
    # found by fuzzing: each of these was a traceback or silently wrong
    ({"gate": "false"}, r"at gate: must be true or false, got 'false'"),
    ({"use_camera": "false"}, r"at use_camera: must be true or false"),
    ({"clamp_max": False}, r"at clamp_max: must be a number, got False"),
    ({"max_range": True}, r"at max_range: must be a number, got True"),
    ({"threshold": "high"}, r"at threshold: must be a number, got 'high'"),
    ({"clamp_min": [1]}, r"at clamp_min: must be a number, got \[1\]"),
    ({"resolution": 1e-9}, r"at resolution: must lie in \[0\.005, 1\], got 1e-09"),
    ({"threshold": 10**400}, r"at threshold: must be finite"),
])
def test_bad_config_values_name_the_key_and_range_and_exit_3(tmp_path, cfg, match, capsys):
    with pytest.raises(cli.InputError, match=match):
        cli._params_from(_args(tmp_path, cfg))
    log = tmp_path / "missing-log"
    log.mkdir()
    assert cli.main(["replay", str(log), "--config", str(tmp_path / "c.json"), "--out", str(tmp_path / "o")]) == \
        cli.EXIT_INPUT
    assert "c.json" in capsys.readouterr().err


@pytest.mark.parametrize("content, match", [
    (b"[1, 2]", r"c\.json: must hold a JSON object of settings, got list"),
    (b"null", r"c\.json: must hold a JSON object of settings, got NoneType"),
    (b'{"threshold": "\xe9"}', r"c\.json: line 1: not UTF-8 text"),
    (b'{"threshold": NaN}', r"c\.json: at threshold: must be finite, got nan"),
])
def test_a_config_file_that_is_not_an_object_of_settings_is_bad_input(tmp_path, content, match):
    (tmp_path / "c.json").write_bytes(content)
    with pytest.raises(cli.InputError, match=match):
        cli._params_from(argparse.Namespace(config=str(tmp_path / "c.json"), params=None))


def test_a_config_that_is_a_directory_is_bad_input(tmp_path):
    with pytest.raises(cli.InputError, match=r": is a directory, not a config file"):
        cli._params_from(argparse.Namespace(config=str(tmp_path), params=None))


def test_rolling_in_a_config_is_used_by_replay(tmp_path):
    # found by fuzzing: {"rolling": true} in a config was ignored by replay (its flag decided)
    args = _args(tmp_path, {"rolling": True})
    cli._params_from(args)
    assert args.config_rolling is True


def test_help_states_the_defaults_and_where_replay_differs(capsys):
    from jaxfusion.indoor import defaults as D

    with pytest.raises(SystemExit):
        cli.main(["replay", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert f"threshold {D.THRESHOLD}" in out and "frame_every" in out and "mean_k" in out
    assert "rolling window (the pipeline's default map)" in out and "fixed grid" in out


def test_a_reader_that_goes_away_ends_the_command_with_exit_1_and_no_traceback(monkeypatch, capsys):
    # `jaxfusion inspect x.rrd | head`: the pipe closes while the command still prints
    def prints_into_a_closed_pipe(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(cli, "cmd_inspect", prints_into_a_closed_pipe)
    assert cli.main(["inspect", "x.rrd"]) == cli.EXIT_FAILED
    assert "Traceback" not in capsys.readouterr().err


def test_help_texts_are_plain_text_without_rest_markup(capsys):
    # the descriptions come from docstrings: ``jaxfusion`` must print as jaxfusion
    parser = cli.build_parser()
    texts = [parser.format_help()] + [p.format_help() for p in parser._subparsers._group_actions[0].choices.values()]
    with pytest.raises(SystemExit):
        cli.main(["experiment", "lake_survey", "--help"])
    texts.append(capsys.readouterr().out)
    assert all("``" not in t and ":func:" not in t for t in texts)
    assert "The jaxfusion command." in texts[0]
