"""``jaxfusion replay --processes 2``: the logs shared out over a two-process ``jax.distributed``
job on localhost (CPU) give the maps and the summary one process gives."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxfusion.cache import cache_dir
from jaxfusion.io.maps import load_map
from jaxfusion.replay.distributed import shard
from jaxfusion.sim.scenarios import run_scenario
from jaxfusion.sim.to_log import write_simlog


def _cli(*argv, cwd):
    # one compilation cache for both runs: the two processes load what the single run compiled
    # (the test run's own cache, tests/conftest.py, where it has one, so what other tests
    # compiled at these shapes serves too)
    cache = cache_dir()
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXFUSION_CACHE_DIR=str(cache or cwd / "cache"))
    return subprocess.run([sys.executable, "-m", "jaxfusion", *map(str, argv)], capture_output=True,
                          text=True, timeout=240, env=env, cwd=cwd)


def _without_folder(summary, out):
    """The summary with the output folder taken out of the file names in it."""
    return json.loads(json.dumps(summary).replace(str(out), "OUT"))


def test_two_processes_give_the_maps_and_summary_of_one(tmp_path):
    logs = []
    for i, (scenario, seconds) in enumerate([("scenario1", 1.0), ("scenario2", 1.0), ("scenario1", 0.6)]):
        logs.append(tmp_path / f"log{i}.jflog")
        write_simlog(run_scenario(scenario, i, duration=seconds), logs[-1])
    # the rolling window: one map shape for every log, so one compilation
    common = ["--chunk-s", "1.0", "--record-every", "0", "--workers", "1", "--rolling"]
    one, two = tmp_path / "one", tmp_path / "two"
    r1 = _cli("replay", *logs, "--out", one, *common, cwd=tmp_path)
    assert r1.returncode == 0, r1.stderr
    r2 = _cli("replay", *logs, "--out", two, *common, "--processes", "2", cwd=tmp_path)
    assert r2.returncode == 0, r2.stderr
    s1 = json.loads((one / "replay_summary.json").read_text())
    s2 = json.loads((two / "replay_summary.json").read_text())
    assert list(s2["logs"]) == [str(p) for p in logs]  # the order given, not the processes'
    assert _without_folder(s1, one) == _without_folder(s2, two)
    for p in logs:
        a, b = load_map(s1["logs"][str(p)]["map"]), load_map(s2["logs"][str(p)]["map"])
        for key in ("costmap", "us_prob", "origin"):
            np.testing.assert_array_equal(a[key], b[key])
    # every log was mapped once, by the process its shard puts it on: one line each
    lines = lambda r, out: sorted(r.stdout.replace(str(out), "OUT").splitlines())  # noqa: E731
    assert lines(r2, two) == lines(r1, one)


def test_logs_are_dealt_out_round_robin():
    assert [shard(range(5), i, 2) for i in range(2)] == [[0, 2, 4], [1, 3]]
    assert shard(range(1), 1, 2) == []  # a process without logs still takes part


@pytest.mark.parametrize("argv, match", [
    (["--processes", "2", "--coordinator", "127.0.0.1:1"], "does not go with"),
    (["--num-processes", "2"], "need --coordinator"),
    (["--coordinator", "127.0.0.1:1234"], "needs --num-processes"),
    (["--coordinator", "nohostport", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"], "process_id"),
])
def test_bad_process_options_are_usage_errors_naming_them(tmp_path, argv, match, capsys):
    from jaxfusion import cli

    assert cli.main(["replay", str(tmp_path / "x.jflog"), "--out", str(tmp_path / "o"), *argv]) == cli.EXIT_USAGE
    assert match in capsys.readouterr().err
