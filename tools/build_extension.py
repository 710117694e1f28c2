"""Build the SSMC terrain extension zips with Blender's own extension tool (`./ssmc build`).

    ./ssmc build [--series current|lts|both] [--platform linux-x64 ...] [--validate] [--offline]

For each Blender series (one wheel set per Python version, because compiled wheels are tied to it):

    series   Blender          Python  bundle list                     zip name
    lts      4.2.0 .. 5.0.x   3.11    requirements/bundle-lts.txt     ssmc_terrain-V-blender4.2_5.0-PLATFORM.zip
    current  5.1.0 and later  3.13    requirements/bundle-current.txt ssmc_terrain-V-blender5.1_up-PLATFORM.zip

1. download the runtime wheels Blender does not ship (never numpy) for every platform with
   `pip download --only-binary=:all: --no-deps --python-version X.Y --platform TAG`, cached under
   build/wheels/<pyXY>/<platform>/ (a re-run with a full cache needs no network; `--offline` makes
   that a requirement);
2. stage the extension in a private folder of this run, build/.stage-<series>.~<pid>-<host>~*.tmp/
   (core.files.atomic.private_tempdir: two builds at once never share it, and it is removed on
   every exit path; nothing else in build/ is touched): root __init__.py, ssmc_addon/, nodes/,
   materials_library/, scenes/ (files <= 2 MiB), wheels/, and the manifest with
   blender_version_min/max, platforms and wheels filled in (the source manifest has none of them);
3. run `<bpy LOCAL>/scripts/addons_core/bl_pkg/cli/blender_ext.py build --split-platforms`
   (one zip per platform) into a private folder of this run inside the output folder (dist/),
   then `validate` on each zip with --validate, then move each zip to its name in the output folder
   (os.replace: atomic). A zip name there that is taken by anything but an earlier zip of this
   extension (a folder, a file that is not a zip with this manifest id) is refused before the build.

Exit status: 0 success, 2 bad arguments / missing input, 1 a tool failed.
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ssmc_addon.core.files.atomic import private_tempdir  # noqa: E402

#: Blender platform -> pip platform tags, most specific first (notes §1: the tags projects publish:
#: scipy macOS 14.0, openexr macOS 11.0 arm64 / 10.15 x86_64, Linux manylinux_2_28 (Blender's glibc
#: floor), older manylinux wheels are fine too).
PLATFORM_TAGS: dict[str, list[str]] = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64",
                  "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_14_0_arm64", "macosx_13_0_arm64", "macosx_12_0_arm64",
                    "macosx_11_0_arm64", "macosx_10_13_universal2", "macosx_10_9_universal2"],
    "macos-x64": ["macosx_14_0_x86_64", "macosx_13_0_x86_64", "macosx_12_0_x86_64",
                  "macosx_11_0_x86_64", "macosx_10_15_x86_64", "macosx_10_13_x86_64",
                  "macosx_10_9_x86_64", "macosx_10_13_universal2", "macosx_10_9_universal2"],
}

#: series -> (python version, blender_version_min, blender_version_max (exclusive) or None, zip tag)
#: Blender 4.2-5.0 embed Python 3.11, 5.1+ embed 3.13 (the pip bpy 5.0.x needs 3.11, 5.1.0+ 3.13).
SERIES: dict[str, tuple[str, str, str | None, str]] = {
    "lts": ("3.11", "4.2.0", "5.1.0", "blender4.2_5.0"),
    "current": ("3.13", "5.1.0", None, "blender5.1_up"),
}

#: Never bundled: Blender ships these (a bundled numpy overrides Blender's and breaks it).
BLENDER_SHIPS = {"numpy", "requests", "certifi", "charset-normalizer", "idna", "urllib3",
                 "zstandard", "cython", "attrs", "cattrs"}

#: What the zip holds besides the generated manifest and wheels/.
STAGE_ITEMS = ["__init__.py", "ssmc_addon", "nodes", "materials_library", "scenes"]
MAX_SCENE_FILE = 2 * 1024 * 1024
_IGNORE_RE = re.compile(r"(^|/)(__pycache__|\.DS_Store)(/|$)|\.(pyc|pyo|blend1)$")


class BuildError(Exception):
    """A failure with a one-line message; `code` is the exit status (2 bad input, 1 tool failed)."""

    def __init__(self, msg: str, code: int = 1):
        super().__init__(msg)
        self.code = code


def log(msg: str) -> None:
    print(f"build: {msg}", flush=True)


def normalise(name: str) -> str:
    """PEP 503 project-name normalisation (OpenEXR -> openexr, python_dateutil -> python-dateutil)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_bundle(series: str) -> list[tuple[str, str]]:
    """requirements/bundle-<series>.txt -> [(name, version)]; only `name==version` lines."""
    path = ROOT / "requirements" / f"bundle-{series}.txt"
    if not path.is_file():
        raise BuildError(f"{path}: bundle list not found", 2)
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9_.\-]*)==([A-Za-z0-9_.+\-]+)", line)
        if not m:
            raise BuildError(f"{path}: line {n}: expected 'name==version', got {line!r}", 2)
        if normalise(m.group(1)) in BLENDER_SHIPS:
            raise BuildError(f"{path}: line {n}: {m.group(1)} is shipped by Blender, never bundle it", 2)
        out.append((m.group(1), m.group(2)))
    return out


def wheel_matches(filename: str, name: str, version: str) -> bool:
    """True when a wheel file name is `name`-`version`-... (names compared normalised)."""
    parts = filename[:-4].split("-") if filename.endswith(".whl") else []
    return len(parts) >= 5 and normalise(parts[0]) == normalise(name) and parts[1] == version


def fetch_wheels(series: str, platform: str, offline: bool) -> list[Path]:
    """Return one cached wheel per bundled package for (series, platform), downloading missing ones."""
    pyver = SERIES[series][0]
    cache = ROOT / "build" / "wheels" / f"py{pyver.replace('.', '')}" / platform
    cache.mkdir(parents=True, exist_ok=True)
    wanted = read_bundle(series)
    found: list[Path] = []
    missing = []
    for name, version in wanted:
        hits = sorted(p for p in cache.glob("*.whl") if wheel_matches(p.name, name, version))
        if hits:
            found.append(hits[-1])
        else:
            missing.append((name, version))
    if missing:
        if offline:
            raise BuildError(f"--offline: wheels not cached in {cache}: "
                             + ", ".join(f"{n}=={v}" for n, v in missing), 2)
        log(f"{series}/{platform}: downloading {len(missing)} wheel(s) into {cache.relative_to(ROOT)}")
        cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check", "--quiet",
               "--only-binary=:all:", "--no-deps", "--python-version", pyver,
               "--implementation", "cp", "--dest", str(cache)]
        for tag in PLATFORM_TAGS[platform]:
            cmd += ["--platform", tag]
        cmd += [f"{n}=={v}" for n, v in missing]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise BuildError(f"pip download failed for {series}/{platform} "
                             f"({', '.join(f'{n}=={v}' for n, v in missing)}):\n{res.stderr.strip()}")
        for name, version in missing:
            hits = sorted(p for p in cache.glob("*.whl") if wheel_matches(p.name, name, version))
            if not hits:
                raise BuildError(f"pip download gave no wheel for {name}=={version} ({platform}, "
                                 f"Python {pyver}) in {cache}")
            found.append(hits[-1])
    else:
        log(f"{series}/{platform}: {len(found)} wheels cached")
    return found


def dedupe_universal2(per_platform: dict[str, list[Path]]) -> dict[str, list[Path]]:
    """A `universal2` wheel serves both macOS platforms, so blender_ext.py puts it into both zips:
    where one macOS platform got a universal2 wheel for a package, use that wheel for the other one
    too (otherwise the macos-x64 zip would hold two wheels of the same package)."""
    def project(w: Path) -> str:
        return normalise(w.name.split("-")[0])
    macs = [p for p in per_platform if p.startswith("macos-")]
    universal = {project(w): w for p in macs for w in per_platform[p] if "universal2" in w.name}
    out = dict(per_platform)
    for p in macs:
        out[p] = [universal.get(project(w), w) for w in per_platform[p]]
    return out


def blender_ext_tool() -> Path:
    """Blender's extension tool shipped in the bpy wheel of this interpreter (no bpy import)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("the bpy module is not installed in this Python (run ./ssmc build)", 2)
    hits = glob.glob(os.path.join(list(spec.submodule_search_locations)[0], "*", "scripts",
                                  "addons_core", "bl_pkg", "cli", "blender_ext.py"))
    if not hits:
        raise BuildError("blender_ext.py not found inside the bpy package", 2)
    return Path(sorted(hits)[-1])


def staged_manifest(series: str, platforms: list[str], wheels: list[str]) -> str:
    """The source manifest with blender_version_min/max, platforms and wheels set for `series`."""
    src = (ROOT / "blender_manifest.toml").read_text()
    tomllib.loads(src)  # fail early on a broken source manifest
    _, vmin, vmax, _ = SERIES[series]
    generated_keys = ("blender_version_min", "blender_version_max", "platforms", "wheels")
    lines = [ln for ln in src.splitlines()
             if not re.match(r"\s*(%s)\s*=" % "|".join(generated_keys), ln)]
    first_table = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("[")), len(lines))
    gen = [f"# generated by tools/build_extension.py for series '{series}'",
           f'blender_version_min = "{vmin}"']
    if vmax:
        gen.append(f'blender_version_max = "{vmax}"')
    gen.append("platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]")
    gen.append("wheels = [\n" + "".join(f'  "./wheels/{w}",\n' for w in wheels) + "]")
    text = "\n".join(lines[:first_table] + gen + [""] + lines[first_table:]) + "\n"
    data = tomllib.loads(text)
    assert data["blender_version_min"] == vmin and data["platforms"] == platforms
    return text


def source_files() -> list[str]:
    """Files of the working tree that git does not ignore (tracked or not), relative, '/'-separated;
    without git (an unpacked source archive), every file. So the zip holds what a clean clone plus
    your uncommitted, non-ignored edits hold: never venvs, build outputs or caches."""
    try:
        res = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others",
                              "--exclude-standard"], capture_output=True, check=True)
        files = [f for f in res.stdout.decode().split("\0") if f]
        return sorted(f for f in files if (ROOT / f).is_file())  # tracked but deleted: skipped
    except (OSError, subprocess.CalledProcessError):
        return sorted(p.relative_to(ROOT).as_posix() for p in ROOT.rglob("*") if p.is_file())


def stage(series: str, platforms: list[str], wheels: list[Path], dest: Path) -> Path:
    """Fill the empty folder `dest` (this run's own, `build_series`) with exactly what the zip should
    contain."""
    for rel in source_files():
        if rel.split("/", 1)[0] not in STAGE_ITEMS or _IGNORE_RE.search(rel):
            continue
        src = ROOT / rel
        if rel.startswith("scenes/") and src.stat().st_size > MAX_SCENE_FILE:
            log(f"{series}: leaving out {rel} ({src.stat().st_size / 2**20:.1f} MiB > 2 MiB)")
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest / rel)
    (dest / "wheels").mkdir()
    names = sorted({w.name for w in wheels})
    for w in wheels:
        shutil.copy2(w, dest / "wheels" / w.name)
    (dest / "blender_manifest.toml").write_text(staged_manifest(series, platforms, names))
    return dest


def run_tool(args: list[str]) -> str:
    res = subprocess.run([sys.executable, str(blender_ext_tool()), *args], capture_output=True, text=True)
    out = (res.stdout + res.stderr).strip()
    if res.returncode != 0:
        raise BuildError(f"blender_ext.py {args[0]} failed (exit {res.returncode}):\n{out}")
    return out


def _is_our_zip(path: Path, ext_id: str) -> bool:
    """True if `path` is a regular file that is a zip of this extension (its blender_manifest.toml
    has id `ext_id`): an earlier build's zip, which a new build may replace."""
    import zipfile
    if path.is_symlink() or not path.is_file():
        return False
    try:
        with zipfile.ZipFile(path) as zf:
            names = [n for n in zf.namelist() if n.rsplit("/", 1)[-1] == "blender_manifest.toml"]
            info = zf.getinfo(names[0]) if names else None
            if info is None or info.file_size > 1 << 20:
                return False
            return tomllib.loads(zf.read(info).decode("utf-8")).get("id") == ext_id
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return False


def build_series(series: str, platforms: list[str], out_dir: Path, validate: bool, offline: bool) -> list[Path]:
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    version, ext_id = manifest["version"], manifest["id"]
    tag = SERIES[series][3]
    names = [f"ssmc_terrain-{version}-{tag}-{p.replace('-', '_')}.zip" for p in platforms]
    for n in names:   # before any work: a name taken by something this tool did not make is refused
        z = out_dir / n
        if os.path.lexists(z) and not _is_our_zip(z, ext_id):
            raise BuildError(f"{z} exists and is not a zip of {ext_id} (an earlier build's): refusing to "
                             "replace it; move it away or choose another --out", 2)
    per_platform = {p: fetch_wheels(series, p, offline) for p in platforms}
    wheels = sorted({w for ws in dedupe_universal2(per_platform).values() for w in ws})
    (ROOT / "build").mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    # this run's own staging and zip folders (pid-tagged, removed on every exit path): a second
    # build at the same time has its own, and nothing this run did not create is removed
    with private_tempdir(prefix=f".stage-{series}.", dir=ROOT / "build") as src, \
            private_tempdir(prefix=f".zips-{series}.", dir=out_dir) as tmp_out:
        stage(series, platforms, wheels, src)
        log(f"{series}: staged {src.relative_to(ROOT)} ({len({w.name for w in wheels})} wheels)")
        base = tmp_out / f"ssmc_terrain-{version}-{tag}.zip"
        run_tool(["build", "--source-dir", str(src), "--output-filepath", str(base), "--split-platforms"])
        for n in names:
            if not (tmp_out / n).is_file():
                raise BuildError(f"blender_ext.py build did not write {n}")
            if validate:
                run_tool(["validate", str(tmp_out / n)])
                log(f"{series}: validated {n}")
        zips = []
        for n in names:
            z = out_dir / n
            os.replace(tmp_out / n, z)      # atomic: the name holds the old zip or the new one
            zips.append(z)
            log(f"{series}: wrote {z.relative_to(ROOT) if z.is_relative_to(ROOT) else z} "
                f"({z.stat().st_size / 2**20:.1f} MiB)")
    return zips


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="./ssmc build", description=__doc__.split("\n\n")[0])
    p.add_argument("--series", choices=["current", "lts", "both"], default="both",
                   help="Blender series to build for (default: both)")
    p.add_argument("--platform", action="append", choices=sorted(PLATFORM_TAGS), dest="platforms",
                   help="platform to build (repeatable; default: all four)")
    p.add_argument("--validate", action="store_true", help="run blender_ext.py validate on each zip")
    p.add_argument("--offline", action="store_true", help="fail instead of downloading missing wheels")
    p.add_argument("--out", type=Path, default=ROOT / "dist", help="output directory (default: dist/)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    platforms = [p for p in PLATFORM_TAGS if p in (args.platforms or PLATFORM_TAGS)]
    series = ["current", "lts"] if args.series == "both" else [args.series]
    t0 = time.time()
    try:
        zips = [z for s in series for z in build_series(s, platforms, args.out.resolve(), args.validate,
                                                         args.offline)]
    except BuildError as exc:
        print(f"build: error: {exc}", file=sys.stderr)
        return exc.code
    log(f"{len(zips)} zip(s) in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
