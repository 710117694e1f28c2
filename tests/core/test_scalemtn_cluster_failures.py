"""Issue #30 item 5, through the command line where tests/core/test_hardening3_render.py checks the
probe in-process (core.scale.scaleout.probe_scheduler: a silent port, an HTTP reply, a closing
peer, each refused within CONNECT_TIMEOUT_S) and the command line only for `render` with an HTTP
listener and `render --local-workers 0`:

- a silent port (accepts, never sends: what hung past 90 s) as `render --tiles --scheduler` and as
  `classify --tiles --scheduler`: exit 2, one line naming --scheduler, within the stated time:
  CONNECT_TIMEOUT_S (5 s) for the handshake + the process's own start-up (imports, scene load:
  ~3-6 s here; allowed 25 s on this loaded 2-core machine), nothing written;
- an HTTP listener (the dashboard) as `classify --tiles --scheduler`: exit 2 naming --scheduler;
- `classify --tiles --local-workers 0`: refused (exit 2 naming --local-workers), not made 2.

Failed attempts counted and the progress history kept per run are asserted on a real tiled job in
tests/render/test_scaleout_tiles.py (a SIGKILLed worker's tile has 2 attempts, failed_attempts >= 1;
a re-run adds run-0002 and leaves run-0001 byte for byte), tests/core/test_raster30_attempts.py
and tests/core/test_raster30_classify_progress.py."""
from __future__ import annotations

import time

import pytest

from ssmc_addon.core.scale import scaleout
from tests.core.test_hardening3_render import (_listener, _Quiet, cli, one_line_exit_2, snapshot,  # noqa: F401
                                               write_scene)

#: the process's start-up allowed on top of the 5 s handshake deadline (s)
STARTUP_ALLOWANCE_S = 25.0


@pytest.fixture
def silent():
    srv, conns, address = _listener(None)
    yield address
    srv.close()
    for c in conns:
        c.close()


@pytest.fixture
def http_address():
    import http.server
    import threading
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Quiet)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"tcp://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _refused_in_time(tmp_path, args, *must_name):
    (tmp_path / "work").mkdir(exist_ok=True)
    (tmp_path / "systmp").mkdir(exist_ok=True)
    before = snapshot(tmp_path)
    t0 = time.monotonic()
    p = cli(tmp_path, *args, timeout=120)
    took = time.monotonic() - t0
    line = one_line_exit_2(p, *must_name)
    assert took < scaleout.CONNECT_TIMEOUT_S + STARTUP_ALLOWANCE_S, took
    assert snapshot(tmp_path) == before                   # nothing written
    assert list((tmp_path / "systmp").iterdir()) == []
    return line, took


def test_render_tiles_with_a_silent_scheduler_exits_2_in_time(tmp_path, silent):
    scene = write_scene(tmp_path)
    line, took = _refused_in_time(tmp_path, ["render", scene, "--out", tmp_path / "work" / "out", "--tiles", "2x2",
                                             "--scheduler", silent], "'--scheduler'", "no Dask handshake")
    assert took >= scaleout.CONNECT_TIMEOUT_S - 0.5        # it waited for the handshake, then gave up


def test_classify_tiles_with_a_silent_scheduler_exits_2_in_time(tmp_path, silent):
    line, took = _refused_in_time(tmp_path, ["classify", tmp_path / "radiance.exr", "--out", tmp_path / "work" / "c",
                                             "--tiles", "2x2", "--scheduler", silent], "'--scheduler'",
                                  "no Dask handshake")
    assert took >= scaleout.CONNECT_TIMEOUT_S - 0.5


def test_classify_tiles_with_an_http_scheduler_exits_2(tmp_path, http_address):
    _refused_in_time(tmp_path, ["classify", tmp_path / "radiance.exr", "--out", tmp_path / "work" / "c", "--tiles",
                                "2x2", "--scheduler", http_address], "'--scheduler'", "not a Dask scheduler")


@pytest.mark.parametrize("k", ["0", "-1"])
def test_classify_tiles_local_workers_out_of_range_refused(tmp_path, k):
    _refused_in_time(tmp_path, ["classify", tmp_path / "radiance.exr", "--out", tmp_path / "work" / "c", "--tiles",
                                "2x2", "--local-workers", k], "'--local-workers'", k)
