"""``jaxfusion replay --mapper forward``: the forward-model map of a logged run, as a user types it."""

import json

import numpy as np
import pytest

from jaxfusion import cli
from jaxfusion.io.maps import load_map
from jaxfusion.sim.scenarios import run_scenario
from jaxfusion.sim.to_log import write_simlog


@pytest.fixture(scope="module")
def scenario_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("fwd")
    log = d / "s2.jflog"
    write_simlog(run_scenario("scenario2", 0, duration=3.0), log)
    return d, log


def test_replay_with_the_forward_mapper_writes_the_fitted_map_and_keeps_the_inverse_one(scenario_log, capsys):
    d, log = scenario_log
    common = [str(log), "--chunk-s", "1.5", "--record-every", "0"]
    assert cli.main(["replay", *common, "--out", str(d / "inv")]) == cli.EXIT_OK
    assert cli.main(["replay", *common, "--out", str(d / "fwd"), "--mapper", "forward"]) == cli.EXIT_OK
    out = capsys.readouterr().out
    assert "forward map of" in out and "L-BFGS steps" in out
    entry = json.loads((d / "fwd" / "replay_summary.json").read_text())["logs"][str(log)]
    f = entry["forward"]
    assert entry["mapper"] == "forward" and f["fused"] is True
    # with the camera's cells fixed the unsettled cells take the inverse map only within its band
    assert f["fallback"] == "band" and "to the prior from the inverse map within its range band of a decided surface" in out
    assert "with the camera fixed" in out
    assert f["readings"] == entry["readings"]["hit"] + entry["readings"]["no_echo"] + \
        entry["readings"]["too_close"] + entry["readings"]["ignored"]
    # every round raised what it maximises (3 s of readings against thousands of cells: the
    # prior's share is large, so the readings' likelihood alone need not rise)
    assert all(after > before for before, after in f["log_posterior"])
    assert isinstance(f["converged"], bool) and len(f["result"]) == len(f["steps"]) >= 1
    # the inverse map that started the fit is the plain replay's map, bit for bit
    inv = load_map(json.loads((d / "inv" / "replay_summary.json").read_text())["logs"][str(log)]["map"])
    kept = load_map(entry["inverse_map"])
    np.testing.assert_array_equal(kept["costmap"], inv["costmap"])
    fwd = load_map(entry["map"])
    assert fwd["costmap"].shape == inv["costmap"].shape
    assert set(np.unique(fwd["costmap"])) <= {0, 254, 255}
    assert int((fwd["costmap"] == 254).sum()) == entry["occupied_cells"] == f["occupied_cells"] > 0
    assert np.all(np.isfinite(fwd["us_prob"]))


def test_the_forward_mapper_in_the_rolling_window_is_a_usage_error(scenario_log, capsys):
    d, log = scenario_log
    rc = cli.main(["replay", str(log), "--out", str(d / "roll"), "--mapper", "forward", "--rolling"])
    assert rc == cli.EXIT_USAGE
    assert "cannot map in the rolling window" in capsys.readouterr().err
    assert not (d / "roll").exists()


def test_a_forward_replay_without_a_camera_takes_the_inverse_map_in_every_unsettled_cell(scenario_log, capsys):
    d, log = scenario_log
    cfg = d / "no_camera.json"
    cfg.write_text(json.dumps({"use_camera": False}))
    rc = cli.main(["replay", str(log), "--chunk-s", "1.5", "--record-every", "0", "--out", str(d / "nocam"),
                   "--mapper", "forward", "--config", str(cfg)])
    assert rc == cli.EXIT_OK
    out = capsys.readouterr().out
    f = json.loads((d / "nocam" / "replay_summary.json").read_text())["logs"][str(log)]["forward"]
    assert f["fused"] is False and f["fallback"] == "inverse"
    assert "to the prior from the inverse map in every such cell" in out and "with the camera fixed" not in out
