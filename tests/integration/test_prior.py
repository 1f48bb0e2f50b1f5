"""The prior (``fusion_params(prior=...)``, ``"prior"`` in ``jaxfusion replay --config``) reaches
the map on the command line, on a fixed map and in a rolling window: every cell the ultrasound
layer never observed reads the prior.  The library's paths are checked beside their code
(``tests/unit/indoor/test_fusion.py``: :func:`jaxfusion.init_state`;
``tests/unit/replay/test_replay.py``: :func:`jaxfusion.replay`;
``tests/integration/test_glass_panes.py``: the glass-pane harness)."""

import json

import numpy as np
import pytest

from jaxfusion import cli
from jaxfusion.codes import NO_INFORMATION
from jaxfusion.io.maps import load_map
from jaxfusion.sim.scenarios import run_scenario
from jaxfusion.sim.to_log import write_simlog


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("prior") / "s2.jflog"
    write_simlog(run_scenario("scenario2", 0, duration=2.0), path)
    return path


@pytest.mark.parametrize("rolling", [False, True])
@pytest.mark.parametrize("prior", [0.3, 0.5])
def test_cli_replay_config_prior_reaches_the_unobserved_cells(log, tmp_path, rolling, prior):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"prior": prior}))
    out = tmp_path / "out"
    args = ["replay", str(log), "--config", str(cfg), "--out", str(out), "--chunk-s", "1.0", "--record-every", "0"]
    assert cli.main(args + (["--rolling"] if rolling else [])) == cli.EXIT_OK
    entry = json.loads((out / "replay_summary.json").read_text())["logs"][str(log)]
    m = load_map(entry["map"])
    unknown = m["costmap"] == NO_INFORMATION
    assert 0 < unknown.sum() < unknown.size and entry["known_cells"] > 100
    np.testing.assert_allclose(m["us_prob"][unknown], prior, rtol=1e-5)
