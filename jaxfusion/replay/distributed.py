"""Replay of many logs on several processes or hosts, with JAX's multi-process runtime.

:func:`replay_logs_distributed` is :func:`jaxfusion.replay.replay_logs_to_folder` split over
the processes of one ``jax.distributed`` job: process ``i`` of ``n`` maps the logs
``logs[i::n]`` (each log whole, on its own grid, exactly as one process maps it) and writes their
maps and recordings into the output folder; process 0 then gathers every log's summary entry and
writes ``replay_summary.json``, the same file (logs in the order given) as one process writes.

How the results travel:

* maps and recordings: through the output folder, which every process must see (on a cluster a
  shared file system).  Each file is written whole to a temporary name and renamed
  (:mod:`jaxfusion.io.atomic`), so no process ever sees half of one; a map is the size of its
  grid and a recording can be large, too much to push through the coordinator.
* summary entries: through ``jax.distributed``'s key-value store (a few hundred bytes per log).
  Its blocking get is the barrier (process 0 waits there until every process has reported, with
  no polling of a shared file system whose directory listings may lag), and it works even
  where only the maps' folder is shared.  Process 0 checks that the maps the others report are
  in its view of the folder, and says so when they are not (a folder that is not shared).

No collective operations run (each process's JAX computations are its own), so the CPU backend
needs no collectives implementation.  What scales is the number of logs: ``n`` processes map
up to ``n`` logs at once.  One log is not split: its chunks depend on each other in time, so
one log takes as long on ``n`` processes as on one.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import socket
import subprocess
import sys
from collections.abc import Callable, Sequence

from jaxfusion.replay.jobs import SUMMARY_FILE, FolderReplay, LogReplay, _map_logs, _summary

_KEY = "jaxfusion/replay"
#: how long process 0 waits for the others' results by default (s): replays can take hours
DEFAULT_TIMEOUT_S = 7 * 24 * 3600.0


def _run_to_json(run: LogReplay) -> str:
    d = dataclasses.asdict(run)
    for k in ("path", "map", "recording", "inverse_map"):
        d[k] = None if d[k] is None else str(d[k])
    return json.dumps(d)


def _run_from_json(s: str) -> LogReplay:
    d = json.loads(s)
    for k in ("path", "map", "recording", "inverse_map"):
        d[k] = None if d[k] is None else pathlib.Path(d[k])
    return LogReplay(**d)


def shard(logs: Sequence, process_id: int, num_processes: int) -> list[int]:
    """Indices of the logs process ``process_id`` of ``num_processes`` maps: every
    ``num_processes``-th log from ``process_id`` (so processes get equal counts, +-1)."""
    return list(range(process_id, len(logs), num_processes))


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> tuple[int, int]:
    """Join (or, as process 0, start) a ``jax.distributed`` job; returns ``(process_id,
    num_processes)``.

    Args:
        coordinator: ``HOST:PORT`` of process 0 (every process gives the same), or None to let
            ``jax.distributed.initialize`` find the job in the environment (SLURM, Open MPI, ...).
        num_processes, process_id: the job's size and this process's index (None with
            ``coordinator=None``).

    Raises:
        ValueError: for a ``process_id`` outside ``[0, num_processes)`` or a ``coordinator``
            without a port.
    """
    import jax

    if coordinator is not None:
        host, _, port = coordinator.rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"coordinator must be HOST:PORT, got {coordinator!r}")
        if num_processes is None or num_processes < 1:
            raise ValueError(f"num_processes must be a positive int, got {num_processes!r}")
        if process_id is None or not 0 <= process_id < num_processes:
            raise ValueError(f"process_id must lie in [0, {num_processes}), got {process_id!r}")
    jax.distributed.initialize(coordinator, num_processes, process_id)
    jax.devices()  # every process creates its backend here, as the multi-process CPU client needs
    return jax.process_index(), jax.process_count()


def _client():
    from jax._src import distributed

    client = distributed.global_state.client
    if client is None:
        raise RuntimeError("replay_logs_distributed needs jax.distributed.initialize first "
                           "(jaxfusion.replay.distributed.initialize)")
    return client


def replay_logs_distributed(logs: Sequence, params, out, *, workers: int | None = None,
                            on_done: Callable[[LogReplay], None] | None = None,
                            timeout_s: float = DEFAULT_TIMEOUT_S, **kw) -> FolderReplay:
    """This process's share of :func:`jaxfusion.replay.replay_logs_to_folder`, in a
    ``jax.distributed`` job started with :func:`initialize` (see the module docs).

    Every process passes the same ``logs``, ``params``, ``out`` and keywords; each maps its
    :func:`shard` (``workers`` of its logs at once in host threads), process 0 writes the
    summary, and every process returns the same :class:`FolderReplay`, that of all the logs.

    Args:
        logs, params, out, workers, on_done: as :func:`replay_logs_to_folder`; ``on_done`` is
            called for this process's logs only.
        timeout_s: how long to wait for the other processes (s).
        **kw: ``dt``, ``chunk_s``, ``rolling``, ``record_every``, ``resume``, ``progress``.

    Raises:
        RuntimeError: without ``jax.distributed``, or when a map another process reports is not
            in this process's output folder (the folder is not shared).
    """
    import jax

    client = _client()
    pid, n = jax.process_index(), jax.process_count()
    paths = [pathlib.Path(p) for p in logs]
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mine = shard(paths, pid, n)
    runs = _map_logs([paths[i] for i in mine], params, out, workers=workers, on_done=on_done, **kw)
    for i, run in zip(mine, runs):
        client.key_value_set(f"{_KEY}/log/{i}", _run_to_json(run))
    ms = int(timeout_s * 1000)
    if pid == 0:
        all_runs = [_run_from_json(client.blocking_key_value_get(f"{_KEY}/log/{i}", ms))
                    for i in range(len(paths))]
        missing = [str(r.map) for r in all_runs if r.map is not None and not r.map.exists()]
        if missing:
            raise RuntimeError(f"maps written by other processes are not in {out} as process 0 sees "
                               f"it (is the output folder shared?): {', '.join(missing)}")
        summary, summary_path = _summary(paths, all_runs, out)
        client.key_value_set(f"{_KEY}/summary", json.dumps(summary))
        return FolderReplay(runs=all_runs, summary=summary, summary_path=summary_path)
    summary = json.loads(client.blocking_key_value_get(f"{_KEY}/summary", ms))
    all_runs = [_run_from_json(client.blocking_key_value_get(f"{_KEY}/log/{i}", ms))
                for i in range(len(paths))]
    return FolderReplay(runs=all_runs, summary=summary, summary_path=out / SUMMARY_FILE)


def free_port() -> int:
    """A TCP port on localhost that was free a moment ago (for a local coordinator)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn_local(argv: Sequence[str], processes: int) -> int:
    """Run ``python -m jaxfusion *argv --coordinator 127.0.0.1:PORT --num-processes N
    --process-id I`` for ``I`` in ``0..N-1`` on this host and wait for all of them.

    Returns:
        Process 0's exit status, or the first non-zero one of the others where process 0's is 0
        (each process prints its own logs' lines; process 0 prints nothing of the others').
    """
    coordinator = f"127.0.0.1:{free_port()}"
    env = dict(os.environ)
    children = [subprocess.Popen([sys.executable, "-m", "jaxfusion", *argv, "--coordinator", coordinator,
                                  "--num-processes", str(processes), "--process-id", str(i)], env=env)
                for i in range(processes)]
    codes = [c.wait() for c in children]
    return codes[0] or next((c for c in codes if c), 0)


__all__ = ["replay_logs_distributed", "initialize", "shard", "spawn_local", "DEFAULT_TIMEOUT_S"]
