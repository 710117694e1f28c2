"""Issue #25 catalogue, render / noise / output folders / the Dask scheduler (items 9, 13, 15, 16).

Each bad input exits 2 through the real command line (`python -m ssmc_addon ...` in a subprocess)
with one line naming the file and the key or option, and nothing is written or left behind (the
work folder and the private system temporary folder are as they were; planted files byte-identical).
The core pieces (core.sensing.noise.check_model's bounds, core.files.atomic.check_output_dir / check_output_file,
core.scale.scaleout.probe_scheduler / check_cluster_options) are also tested in-process at their
boundaries. Every refusal here happens before bpy is imported (core tier): no render, no cluster.

The noise bounds' expected values are derived by hand from the documented model (core.sensing.noise's
module doc): electrons N = k L with k = SNR^2 / L_ref; float32 has a 24-bit significand, so its
relative step is 2^-23 and the shot noise 1/sqrt(N) is at least half a step while N <= 2^48
(SNR <= 2^24 = 16777216 at the reference); float32's largest value is 3.4028235e38."""
from __future__ import annotations

import http.server
import os
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.sensing import noise
from ssmc_addon.core.scale import scaleout
from ssmc_addon.core.files.atomic import check_output_dir, check_output_file
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.render.scene import load_scene
from ssmc_addon.errors import SSMCInputError
from tests.flat_scene import GOOD

GONIO_CSV = ROOT_DIR.parent / "shared" / "data" / "gonio" / "sp2_run1_dry_i40_extract.csv"


def cli(tmp_path, *args, timeout=120):
    """The command line in a subprocess with a private system temporary folder (tmp_path/systmp)."""
    sys_tmp = tmp_path / "systmp"
    sys_tmp.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONNOUSERSITE="1", TMPDIR=str(sys_tmp))
    return subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], cwd=ROOT_DIR,
                          capture_output=True, text=True, env=env, timeout=timeout)


def snapshot(root: Path) -> dict:
    """Every name under root (links not followed) with its bytes (files) or link target."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_file():
                out[rel] = ("file", p.read_bytes())
            else:
                out[rel] = ("dir", None)
    return out


def one_line_exit_2(p, *must_name):
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr[-2000:]
    for s in must_name:
        assert str(s) in lines[0], (s, lines[0])
    return lines[0]


def write_scene(tmp_path, extra="", name="s.toml") -> Path:
    sdir = tmp_path / "scenes"
    sdir.mkdir(exist_ok=True)
    scene = sdir / name
    scene.write_text(textwrap.dedent(GOOD) + textwrap.dedent(extra), encoding="utf-8")
    return scene


def refused_without_trace(tmp_path, args, *must_name, timeout=120):
    """Run; exit 2 with one line naming `must_name`; tmp_path (but systmp) unchanged, systmp empty."""
    (tmp_path / "systmp").mkdir(exist_ok=True)
    before = snapshot(tmp_path)
    p = cli(tmp_path, *args, timeout=timeout)
    line = one_line_exit_2(p, *must_name)
    assert snapshot(tmp_path) == before
    assert list((tmp_path / "systmp").iterdir()) == []
    return line


# --- item 9: [sensor.noise] values whose outputs are NaN / inf, or crash after the render ------------

NOISE_CASES = {      # the six values: (extra [sensor.noise] lines, the key named)
    "snr_1e-300": ("snr = 1e-300", "snr"),
    "read_noise_1e308": ("read_noise_e = 1e308", "read_noise_e"),
    "aperture_1e-300": ("model = 'photon'\naperture_diameter_m = 1e-300\nifov_urad = 20.0\n"
                        "integration_time_s = 1e-3", "aperture_diameter_m"),
    "snr_1e200": ("snr = 1e200", "snr"),
    "reference_radiance_1e-300": ("reference_radiance_w_m2_sr_um = 1e-300", "reference_radiance_w_m2_sr_um"),
    "aperture_1e300": ("model = 'photon'\naperture_diameter_m = 1e300\nifov_urad = 20.0\n"
                       "integration_time_s = 1e-3", "aperture_diameter_m"),
}


@pytest.mark.parametrize("case", sorted(NOISE_CASES))
def test_item9_noise_value_refused_before_rendering(tmp_path, case):
    extra, key = NOISE_CASES[case]
    scene = write_scene(tmp_path, "[sensor.noise]\nenabled = true\n" + extra + "\n")
    (tmp_path / "work").mkdir()
    refused_without_trace(tmp_path, ["render", scene, "--out", tmp_path / "work" / "out"],
                          scene, "[sensor.noise]", f"'{key}'")


# one band, J = 1000 pi W m^-2 um^-1, so a white Lambertian surface facing the sun is J/pi = 1000
ONE_BAND = """
    [sensor]
    bands = [{name = "b", center_um = 0.55, fwhm_um = 0.04}]
    [illumination]
    source = "table"
    direct_w_m2_um = [3141.592653589793]
    sky_w_m2_um = [0.0]
    [sensor.noise]
    enabled = true
"""


def _load(tmp_path, noise_lines, name):
    return load_scene(write_scene(tmp_path, ONE_BAND + textwrap.dedent(noise_lines), name=name))


# (noise lines, accepted?, key named when refused); boundaries by hand (module doc, B = 1000):
BOUNDARY = {
    # N at B = SNR^2 (default reference J/pi = B): accepted up to 2^24 = 16777216
    "snr_1.6e7": ("snr = 1.6e7", True, None),
    "snr_1.7e7": ("snr = 1.7e7", False, "snr"),
    # reference L with SNR 100: k = 1e4 / L, N at B = 1e7 / L <= 2^48  <=>  L >= 3.55e-8
    "lref_1e-7": ("reference_radiance_w_m2_sr_um = 1e-7", True, None),
    "lref_1e-8": ("reference_radiance_w_m2_sr_um = 1e-8", False, "reference_radiance_w_m2_sr_um"),
    # k = SNR^2 / 1000; one electron is 1000 / SNR^2, 10 of them must stay below 3.4028e38:
    # SNR >= sqrt(1e4 / 3.4028e38) = 5.4e-18
    "snr_1e-17": ("snr = 1e-17", True, None),
    "snr_1e-18": ("snr = 1e-18", False, "snr"),
    # SNR 100: k = 10; 10 read-noise sigmas r / k in float32: r <= ~3.4e38 (and 10 r finite in float64)
    "read_3e38": ("read_noise_e = 3e38", True, None),
    "read_4e38": ("read_noise_e = 4e38", False, "read_noise_e"),
    "read_1e308": ("read_noise_e = 1e308", False, "read_noise_e"),
    # photon model: a sensible aperture, and one whose area pi D^2 / 4 overflows / underflows float64
    "aperture_0.1": ("model = 'photon'\naperture_diameter_m = 0.1\nifov_urad = 20.0\nintegration_time_s = 1e-3",
                     True, None),
    "aperture_1e200": ("model = 'photon'\naperture_diameter_m = 1e200\nifov_urad = 20.0\n"
                       "integration_time_s = 1e-3", False, "aperture_diameter_m"),
    "aperture_1e-200": ("model = 'photon'\naperture_diameter_m = 1e-200\nifov_urad = 20.0\n"
                        "integration_time_s = 1e-3", False, "aperture_diameter_m"),
}


@pytest.mark.parametrize("case", sorted(BOUNDARY))
def test_item9_noise_bounds_at_their_boundaries(tmp_path, case):
    lines, ok, key = BOUNDARY[case]
    if ok:
        sc = _load(tmp_path, lines, f"{case}.toml")
        assert sc["sensor"]["noise"]["enabled"]
    else:
        with pytest.raises(SSMCInputError) as ei:
            _load(tmp_path, lines, f"{case}.toml")
        assert ei.value.field == key and ei.value.entry == "[sensor.noise]", str(ei.value)
        assert ei.value.file.endswith(f"{case}.toml")


@pytest.mark.parametrize("case", ["snr_1.6e7", "snr_1e-17", "read_3e38", "lref_1e-7"])
def test_item9_accepted_extremes_give_finite_float32_radiance(tmp_path, case):
    """At the accepted side of each bound, the noisy radiance of pixels at 0, B/2, B and 2B
    (W m^-2 sr^-1 um^-1) is finite in float32 and the Poisson draw does not fail."""
    from ssmc_addon.core.sensing.sensor import to_bandset
    sc = _load(tmp_path, BOUNDARY[case][0], f"{case}.toml")
    bands = to_bandset(sc["sensor"]["resolved_bands"])
    m = noise.model_for(sc["sensor"]["noise"], bands, [1000.0 * np.pi])
    L = np.repeat(np.array([0.0, 500.0, 1000.0, 2000.0]), 64 * 16).reshape(64, 64, 1)
    out = noise.apply(L, m).astype(np.float32)
    assert np.isfinite(out).all()


def test_item9_pixels_far_above_the_checked_brightness_do_not_crash_the_poisson_draw(tmp_path):
    """A pixel at 1e19 / k electrons (e.g. a huge path radiance; numpy's Poisson refuses > 9.2e18,
    which crashed after the render): drawn as Normal(lam, sqrt(lam)); the other pixels as before."""
    from ssmc_addon.core.sensing.sensor import to_bandset
    sc = _load(tmp_path, "snr = 100.0", "bright.toml")           # k = 10 e- per W m^-2 sr^-1 um^-1
    m = noise.model_for(sc["sensor"]["noise"], to_bandset(sc["sensor"]["resolved_bands"]), [1000.0 * np.pi])
    k = m["electrons_per_radiance"][0]
    assert k == pytest.approx(10.0, rel=1e-12)
    L = np.full((64, 64, 1), 1000.0)
    L[:32] = 1e19 / k                                             # 1e19 electrons per pixel
    with pytest.raises(ValueError):                               # what numpy's Poisson alone does
        np.random.default_rng(0).poisson(L[:32, :, 0] * k)
    out = noise.apply(L, m)
    top = out[:32, :, 0] * k                                      # electrons, expected 1e19 +- 3.16e9
    assert np.isfinite(top).all()
    n = top.size
    assert abs(top.mean() - 1e19) < 5 * np.sqrt(1e19) / np.sqrt(n)     # 5 standard errors
    assert 0.9 < top.std() / np.sqrt(1e19) < 1.1                      # n = 2048: std error of std 1.6%
    rest = out[32:, :, 0] * k                                     # the other pixels: Poisson counts
    assert np.all(np.abs(rest - np.round(rest)) < 1e-6) and 9000 < rest.mean() < 11000


# --- item 13: noise with --tiles ---------------------------------------------------------------------

# (issue #30 item 4 lifted the refusal: noise now tiles; tests/core/test_tiles30_noise.py and
# tests/render/test_tiles30_noise_tiles.py)


# --- item 15: output paths checked first -------------------------------------------------------------

def _plant(tmp_path):
    """A user's file `work/afile` (bytes kept) and a dangling link `work/dangling` -> work/nowhere."""
    work = tmp_path / "work"
    work.mkdir()
    (work / "afile").write_bytes(b"the user's own file\n")
    os.symlink(work / "nowhere", work / "dangling")
    return work


@pytest.mark.parametrize("where", ["below_a_file", "below_a_file_deeper", "dangling_link", "below_dangling"])
def test_item15_render_out_refused(tmp_path, where):
    work = _plant(tmp_path)
    out = {"below_a_file": work / "afile" / "out", "below_a_file_deeper": work / "afile" / "a" / "b",
           "dangling_link": work / "dangling", "below_dangling": work / "dangling" / "out"}[where]
    scene = write_scene(tmp_path)
    line = refused_without_trace(tmp_path, ["render", scene, "--out", out], "'--out'", out)
    assert "does not exist" in line or "not a folder" in line


def test_item15_tiled_render_out_below_a_file_refused(tmp_path):
    work = _plant(tmp_path)
    scene = write_scene(tmp_path)
    refused_without_trace(tmp_path, ["render", scene, "--out", work / "afile" / "o", "--tiles", "2x2"], "'--out'")


@pytest.mark.parametrize("tiles", [False, True])
@pytest.mark.parametrize("where", ["below_a_file", "dangling_link"])
def test_item15_classify_out_refused_before_reading_the_image(tmp_path, where, tiles):
    """The --out check is the first thing classify does: the image here does not even exist (on
    main the image was read and the whole classification ran before --out failed)."""
    work = _plant(tmp_path)
    out = work / "afile" / "k" if where == "below_a_file" else work / "dangling"
    args = ["classify", tmp_path / "missing.exr", "--out", out] + (["--tiles", "2x2"] if tiles else [])
    refused_without_trace(tmp_path, args, "'--out'", out)


def test_item15_fit_negative_seed_refused(tmp_path):
    if not GONIO_CSV.is_file():
        pytest.fail(f"goniometer data not found at {GONIO_CSV}")
    (tmp_path / "work").mkdir()
    refused_without_trace(tmp_path, ["fit", GONIO_CSV, "--code", "5001", "--name", "x", "--out",
                                     tmp_path / "work", "--seed", "-1"], "'--seed'", "-1")


@pytest.mark.parametrize("where", ["below_a_file", "dangling_link", "below_dangling"])
def test_item15_import_terrain_out_refused(tmp_path, where):
    """import-terrain: on main a dangling-link --out was replaced by the .blend (a link we did not make)."""
    work = _plant(tmp_path)
    os.symlink(work / "nowhere.blend", work / "dangling.blend")
    out = {"below_a_file": work / "afile" / "t.blend", "dangling_link": work / "dangling.blend",
           "below_dangling": work / "dangling" / "t.blend"}[where]
    refused_without_trace(tmp_path, ["import-terrain", ROOT_DIR / "scenes" / "synthetic" / "dem.asc", "--out", out],
                          "'--out'", out)


@pytest.mark.parametrize("option,where", [("--out", "below_a_file"), ("--out", "dangling_link"),
                                          ("--out", "dangling_toml"), ("--report", "dangling_link"),
                                          ("--figure", "below_a_file")])
def test_item15_fit_outputs_refused_before_the_fit(tmp_path, option, where):
    if not GONIO_CSV.is_file():
        pytest.fail(f"goniometer data not found at {GONIO_CSV}")
    work = _plant(tmp_path)
    os.symlink(work / "nowhere.toml", work / "dangling.toml")
    bad = {"below_a_file": work / "afile" / ("e.toml" if option == "--out" else "f.png"),
           "dangling_link": work / "dangling", "dangling_toml": work / "dangling.toml"}[where]
    args = ["fit", GONIO_CSV, "--code", "5001", "--name", "x", option, bad]
    if option != "--out":
        args += ["--out", work]
    refused_without_trace(tmp_path, args, f"'{option}'", bad)     # one line: no "fit: ..." progress before it


@pytest.mark.parametrize("indent", ["1000000000", "-1"])
def test_item15_eval_indent_out_of_range(tmp_path, indent):
    p = cli(tmp_path, "eval", "--code", "4", "--geometry", "30,0,0", "--indent", indent)
    one_line_exit_2(p, "'--indent'", indent)
    assert p.stdout == ""


def test_item15_eval_indent_in_range_still_works(tmp_path):
    p = cli(tmp_path, "eval", "--code", "4", "--geometry", "30,0,0", "--indent", "16")
    assert p.returncode == 0, p.stderr
    assert "\n" + " " * 16 + '"quantity"' in p.stdout


@pytest.mark.parametrize("where", ["missing_folder", "below_a_file", "dangling_link", "a_folder"])
def test_item15_realtime_table_checked_before_the_work(tmp_path, where):
    """Refused at once, before any entry is mapped (on main: after ~16 s of work)."""
    work = _plant(tmp_path)
    table = {"missing_folder": work / "nodir" / "t.md", "below_a_file": work / "afile" / "t.md",
             "dangling_link": work / "dangling", "a_folder": work}[where]
    p_line = refused_without_trace(tmp_path, ["realtime", "--table", table], "'--table'")
    assert "[1/" not in p_line


def test_item15_output_checks_in_process(tmp_path):
    work = _plant(tmp_path)
    assert check_output_dir(work / "new" / "deeper") == work / "new" / "deeper"   # creatable: fine
    assert check_output_dir(work) == work
    os.symlink(work, tmp_path / "link_to_work")
    assert check_output_dir(tmp_path / "link_to_work") == tmp_path / "link_to_work"  # a live link: fine
    for bad in (work / "afile", work / "afile" / "x", work / "dangling", work / "dangling" / "x"):
        with pytest.raises(SSMCInputError) as ei:
            check_output_dir(bad, field="--out")
        assert ei.value.field == "--out" and ei.value.file == str(bad)
    assert check_output_file(work / "t.md", field="--table") == work / "t.md"
    assert check_output_file(work / "afile", field="--table") == work / "afile"      # replaced atomically
    for bad in (work / "nodir" / "t.md", work / "afile" / "t.md", work / "dangling", work):
        with pytest.raises(SSMCInputError) as ei:
            check_output_file(bad, field="--table")
        assert ei.value.field == "--table"
    assert not (work / "new").exists() and not (work / "nowhere").exists()
    assert (work / "afile").read_bytes() == b"the user's own file\n"


# --- item 16: a scheduler address that is not Dask; --local-workers 0 --------------------------------

class _Quiet(http.server.BaseHTTPRequestHandler):
    def log_message(self, *a):
        pass

    def do_GET(self):
        self.send_response(200)
        self.end_headers()
        self.wfile.write(b"dashboard")


@pytest.fixture
def http_server():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Quiet)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield f"tcp://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _listener(send: bytes | None, close: bool = False):
    """A listening socket that accepts and then sends `send` (None: stays silent), then closes the
    connection if `close`."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    conns = []

    def serve():
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            conns.append(c)
            if send is not None:
                c.sendall(send)
            if close:
                c.close()

    threading.Thread(target=serve, daemon=True).start()
    return srv, conns, f"tcp://127.0.0.1:{srv.getsockname()[1]}"


@pytest.fixture
def listener():
    made = []

    def make(send, close=False):
        s = _listener(send, close)
        made.append(s)
        return s[2]
    yield make
    for srv, conns, _ in made:
        srv.close()
        for c in conns:
            c.close()


def _refused_fast(address):
    t0 = time.monotonic()
    with pytest.raises(SSMCInputError) as ei:
        scaleout.probe_scheduler(address)
    took = time.monotonic() - t0
    assert ei.value.field == "--scheduler"
    assert took < scaleout.CONNECT_TIMEOUT_S + 10.0, took     # the 5 s deadline (was a hang past 90 s)
    return str(ei.value)


def test_item16_http_listener_refused(http_server):
    msg = _refused_fast(http_server)
    assert "not a Dask scheduler" in msg


def test_item16_silent_port_refused(listener):
    assert "sent no Dask handshake" in _refused_fast(listener(None))


def test_item16_http_reply_is_not_read_as_a_byte_count(listener):
    """A peer answering in HTTP at once: b'HTTP/1.1' read as Dask's uint64 byte count is 3.07 EiB."""
    assert struct.unpack("<Q", b"HTTP/1.1")[0] / 2 ** 60 == pytest.approx(3.07, abs=0.005)
    msg = _refused_fast(listener(b"HTTP/1.1 400 Bad Request\r\n\r\n"))
    assert "HTTP reply" in msg


def test_item16_peer_closing_at_once_refused(listener):
    assert "closed the connection" in _refused_fast(listener(b"abc", close=True))


def test_item16_a_dask_like_handshake_frame_passes(listener):
    """distributed.comm.tcp's framing (written here from its format, not from the code under test):
    uint64 total = prelude + frames, prelude = uint64 frame count + one uint64 size per frame."""
    frames = [b"\x80", b"\x81\xa1a\x01"]
    prelude = struct.pack("=Q", len(frames)) + struct.pack(f"={len(frames)}Q", *map(len, frames))
    msg = struct.pack("=Q", len(prelude) + sum(map(len, frames))) + prelude + b"".join(frames)
    scaleout.probe_scheduler(listener(msg))          # no error


def test_item16_a_real_scheduler_passes():
    """An in-process Dask scheduler (no workers) passes the probe and the client connects."""
    import distributed
    with distributed.LocalCluster(n_workers=0, processes=False, protocol="tcp://", dashboard_address=":0") as cl:
        scaleout.probe_scheduler(cl.scheduler_address)
        dash_port = cl.dashboard_link.split("://", 1)[1].split("/")[0].rsplit(":", 1)[1]
        msg = _refused_fast(f"tcp://127.0.0.1:{dash_port}")       # its dashboard port: HTTP, silent
        assert "dashboard" in msg


def test_item16_cli_http_scheduler_exits_2(tmp_path, http_server):
    """Through the command line: a tiled render given an HTTP listener as --scheduler."""
    scene = write_scene(tmp_path)
    (tmp_path / "work").mkdir()
    refused_without_trace(tmp_path, ["render", scene, "--out", tmp_path / "work" / "out", "--tiles", "2x2",
                                     "--scheduler", http_server], "'--scheduler'", timeout=60)


@pytest.mark.parametrize("k", ["0", "-3", "100000"])
def test_item16_local_workers_out_of_range(tmp_path, k):
    scene = write_scene(tmp_path)
    (tmp_path / "work").mkdir()
    refused_without_trace(tmp_path, ["render", scene, "--out", tmp_path / "work" / "out", "--tiles", "2x2",
                                     "--local-workers", k], "'--local-workers'", k)


def test_item16_check_cluster_options_in_process():
    for bad in (0, -1, True, 2.0, scaleout.MAX_LOCAL_WORKERS + 1):
        with pytest.raises(SSMCInputError) as ei:
            scaleout.check_cluster_options(None, bad)
        assert ei.value.field == "--local-workers"
    with pytest.raises(SSMCInputError, match="not both"):
        scaleout.check_cluster_options("tcp://127.0.0.1:8786", 2)
    for bad in ("", "   "):
        with pytest.raises(SSMCInputError) as ei:
            scaleout.check_cluster_options(bad, None)
        assert ei.value.field == "--scheduler"
    scaleout.check_cluster_options(None, 1)
    scaleout.check_cluster_options(None, None)
