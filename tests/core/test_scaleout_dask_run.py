"""core.scale.scaleout.dask_run / connect close the Dask client and the local cluster on every path (a
LocalCluster left behind kept the bpy 4.5 test process alive at exit: tests/conftest.py). A fake
`distributed` module records what is made and closed: no cluster is started here."""
from __future__ import annotations

import io
import time

import pytest

from ssmc_addon.core.scale import scaleout


class _Fake:
    def __init__(self, log, fail_client=False, fail_client_close=False):
        self.log, self.fail_client, self.fail_client_close = log, fail_client, fail_client_close
        fake = self

        class LocalCluster:
            def __init__(self, **kw):
                fake.log.append("cluster")

            def close(self):
                fake.log.append("cluster.close")

        class Client:
            dashboard_link = "http://127.0.0.1:0/status"

            def __init__(self, target, **kw):
                if fake.fail_client:
                    raise OSError("no client")
                fake.log.append("client")

            def scheduler_info(self):
                return {"workers": {"w1": {}}}

            def close(self):
                fake.log.append("client.close")
                if fake.fail_client_close:
                    raise RuntimeError("close failed")

        self.LocalCluster, self.Client = LocalCluster, Client


@pytest.fixture
def fake(monkeypatch):
    def make(**kw):
        f = _Fake([], **kw)
        monkeypatch.setattr(scaleout, "require_distributed", lambda: f)
        # the fake scheduler has no socket: the probe of a real address (probe_scheduler, tested in
        # tests/core/test_hardening3_render.py) is not what these tests are about
        monkeypatch.setattr(scaleout, "probe_scheduler", lambda address, **kw: None)
        return f
    return make


def test_success_closes_both_and_prints_the_written_files(fake):
    f = fake()
    err = io.StringIO()
    with scaleout.dask_run(None, 2, label="ssmc test", t0=time.perf_counter(), stream=err) as (client, written):
        assert f.log == ["cluster", "client"]
        written.update({"a": "out/a.exr", "b": "out/b.json"})
    assert f.log == ["cluster", "client", "client.close", "cluster.close"]
    assert err.getvalue().splitlines()[-1].startswith("ssmc test: wrote out/a.exr, out/b.json in ")


@pytest.mark.parametrize("exc", [RuntimeError("tile failed"), KeyboardInterrupt()])
def test_error_in_the_body_closes_both_and_prints_no_wrote_line(fake, exc):
    f = fake()
    err = io.StringIO()
    with pytest.raises(type(exc)):
        with scaleout.dask_run(None, 2, label="ssmc test", t0=0.0, stream=err):
            raise exc
    assert f.log[-2:] == ["client.close", "cluster.close"]
    assert "wrote" not in err.getvalue()


def test_cluster_closed_when_closing_the_client_fails(fake):
    f = fake(fail_client_close=True)
    with pytest.raises(RuntimeError, match="close failed"):
        with scaleout.dask_run(None, 1, label="ssmc test", t0=0.0, stream=io.StringIO()):
            pass
    assert f.log[-2:] == ["client.close", "cluster.close"]


def test_cluster_closed_when_the_client_cannot_be_made(fake):
    f = fake(fail_client=True)
    with pytest.raises(OSError):
        with scaleout.dask_run(None, 1, label="ssmc test", t0=0.0, stream=io.StringIO()):
            pytest.fail("the body must not run")
    assert f.log == ["cluster", "cluster.close"]


def test_external_scheduler_closes_the_client_only(fake):
    f = fake()
    with scaleout.dask_run("tcp://127.0.0.1:8786", None, label="ssmc test", t0=0.0, stream=io.StringIO()):
        pass
    assert f.log == ["client", "client.close"]
