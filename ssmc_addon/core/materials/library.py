"""The SSMC materials library: loading, layering, validation, writing, and the w <- r_h inversion.

An SSMC code is a pointer to a list of intrinsic parameter values (paper Sections 1 and 3.1.3). One
TOML file per entry (schema v1: `core.materials.library_schema`, docs/library.md). Layers, highest first:

1. ``paths`` given to `load_library` (directories, searched recursively for ``*.toml``, or files);
2. the directories in the environment variable ``SSMC_LIBRARY_PATH`` (``os.pathsep``-separated);
3. the bundled ``materials_library/`` (`core.files.paths.LIBRARY_DIR`).

The same code twice in one layer is always an error (naming both files). A code in a higher layer
that also exists in a lower one is an error ("shadowing") unless ``allow_shadow=True``, when the
higher layer wins and `Library.shadowed` records it.

Public API (docs/architecture.md):
- ``load_library(paths=None, allow_shadow=False, *, include_bundled=True, env=True, strict=True) -> Library``
  (``strict=False``: an invalid file blocks only its own code, `Library.blocked`)
- ``Library.get(code) -> Entry`` (``SSMCInputError`` for an unknown code), ``.codes()``, iteration
  in code order, ``len``, ``in``, ``.by_name(name)``.
- ``Entry.code, .name, .klass, .description, .provenance, .source_file, .layer, .data`` and
  ``Entry.params(bands=None) -> HapkeParams`` (w and b0 resampled to a `spectral.BandSet`).
- ``validate_files(paths) -> (entries, errors)`` and ``collect_library(layers) -> (Library, errors)``
  for ``library validate`` (every error, not the first).
- ``check_document(doc, file=None) -> (data, errors)``: the one verdict on an entry (schema v1 and
  core.physics.params), used by reading, validating, adding, fitting and writing.
- ``write_entry(entry_or_dict, path, overwrite=False, *, bundled=False) -> Path`` (validated,
  atomic; the bundled library is refused unless ``bundled=True``, for tools/derive_library.py).
- ``r_h(w, mu0)`` and ``invert_w(r_h, mu0)`` (exact H; notes section 2).
"""
from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ...errors import SSMCInputError
from . import library_schema as schema
from ..physics import paramspec
from ..files.atomic import atomic_write_text
from ..files.paths import LIBRARY_DIR
from ..files.textread import parse_toml, read_bytes_bounded

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Blender 4.5+ ships Python 3.11+
    raise ImportError("ssmc_addon needs Python 3.11+ (tomllib)")

__all__ = ["Entry", "Library", "load_library", "validate_files", "read_entry_file", "check_document",
           "write_entry", "refuse_bundled", "entry_filename", "r_h", "invert_w", "cached_library",
           "ENV_VAR", "MU0_LAB_DEFAULT"]

ENV_VAR = "SSMC_LIBRARY_PATH"
MAX_FILE_BYTES = 4 << 20   # an entry is a few kB; refuse absurd files before parsing
#: mu0 assumed for a lab/field reflectance spectrum when inverting it to w (docs/library.md,
#: "Which mu0"): cos 45 deg, the sun elevation of the paper's own field measurements (Section 3.2.1)
#: and the middle of the solar zeniths of daylight field spectrometry.
MU0_LAB_DEFAULT = float(np.cos(np.radians(45.0)))


# ----------------------------------------------------------------------------- reading a file
def _toml_error_field(text: str, lineno: int | None):
    if not lineno:
        return "(syntax)"
    lines = text.splitlines()
    if 1 <= lineno <= len(lines):
        m = re.match(r"\s*([A-Za-z0-9_.\"-]+)\s*=", lines[lineno - 1])
        if m:
            return m.group(1).strip('"')
        m = re.match(r"\s*\[+\s*([^\]]+)\]", lines[lineno - 1])
        if m:
            return m.group(1).strip()
    return f"line {lineno}"


def read_entry_file(path) -> tuple[dict | None, list[SSMCInputError]]:
    """Parse and validate one entry file (TOML, never executed). Returns (entry dict, errors)."""
    path = Path(path)

    def fail(msg, field=None, code=None):
        return None, [SSMCInputError(msg, file=path, entry=code if code is not None else "?", field=field)]

    try:   # regular files of bounded size only (a FIFO or /dev/zero behind an entry name)
        raw = read_bytes_bounded(path, max_bytes=MAX_FILE_BYTES, entry="?", what="library entry file")
    except SSMCInputError as exc:
        return None, [exc]
    if not raw.strip():
        return fail("empty file (an entry needs schema_version, code, name, class, params, provenance)",
                    "(file)")
    if b"\x00" in raw:
        return fail("binary data (NUL bytes): not a TOML text file", "(file)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        return fail(f"not UTF-8 text (byte {exc.start}): binary or wrongly encoded file", "(file)",
                    schema.guess_code(raw.decode("utf-8", errors="replace")))
    try:
        doc = parse_toml(text, file=path, entry=schema.guess_code(text))
    except SSMCInputError as exc:   # nested too deeply for the parser
        return fail(exc.message, exc.field, exc.entry)
    except tomllib.TOMLDecodeError as exc:
        lineno = getattr(exc, "lineno", None)
        if lineno is None:
            m = re.search(r"line (\d+)", str(exc))
            lineno = int(m.group(1)) if m else None
        msg = getattr(exc, "msg", None) or str(exc)
        where = f" at line {lineno}" if lineno else ""
        return fail(f"malformed TOML{where}: {msg}", _toml_error_field(text, lineno),
                    schema.guess_code(text))
    return check_document(doc, path)


def check_document(doc, file=None) -> tuple[dict | None, list[SSMCInputError]]:
    """The one verdict on a parsed entry document: schema v1 (`library_schema.check_entry`) and
    the physics module's own bounds (e.g. theta_bar <= 60 deg for Hapke 1984), so that a validated
    entry always renders. ``library validate``, ``library add`` (and ``--dry-run``), ``fit``,
    `load_library` and `write_entry` all decide through this function. Returns (normalised dict
    or None, every problem found); checking the normalised dict again gives the same dict."""
    data, errs = schema.check_entry(doc, file)
    if data is not None:
        try:
            Entry(data, None if file is None else Path(file)).params()
        except SSMCInputError as exc:
            spec = paramspec.PARAMS.get(paramspec.aliases().get(exc.field))
            f = f"{spec.library_table}.{spec.name}" if spec is not None else f"params.{exc.field}"
            return None, [SSMCInputError(f"rejected by core.physics.params: {exc.message}", file=file,
                                         entry=data["code"], field=f if exc.field else "params")]
    return data, errs


# ----------------------------------------------------------------------------- entries
@dataclass(frozen=True)
class Entry:
    """One validated library entry. ``data`` is the normalised document (what `write_entry` writes)."""

    data: dict = field(repr=False)
    source_file: Path | None = None
    layer: str = "user"

    @property
    def code(self) -> int:
        return self.data["code"]

    @property
    def name(self) -> str:
        return self.data["name"]

    @property
    def klass(self) -> str:
        return self.data["class"]

    @property
    def description(self) -> str:
        return self.data.get("description", "")

    @property
    def provenance(self) -> dict:
        return self.data["provenance"]

    @property
    def raw_params(self) -> dict:
        return self.data["params"]

    @property
    def thermal(self) -> dict:
        return self.data.get("thermal", {})

    @property
    def metadata(self) -> dict:
        return self.data.get("metadata", {})

    @property
    def w_kind(self) -> str:
        """'constant', 'spectral' or 'bands'."""
        return _kind(self.raw_params["w"])

    @property
    def wavelengths_um(self) -> np.ndarray | None:
        w = self.raw_params["w"]
        return np.array(w["wavelength_um"]) if _kind(w) == "spectral" else None

    def band_names(self) -> list[str] | None:
        w = self.raw_params["w"]
        return list(w["bands"]) if _kind(w) == "bands" else None

    def spectral_values(self, key: str, bands=None, average: str = "w") -> np.ndarray | None:
        """``w`` or ``b0`` as an array over ``bands`` (a `spectral.BandSet`), or over the entry's own
        samples when ``bands`` is None (spectral: its wavelengths; named bands: their order;
        constant: one value). None if the parameter is absent (b0 -> paper default)."""
        v = self.raw_params.get(key)
        if v is None:
            return None
        kind = _kind(v)
        if bands is None:
            if kind == "constant":
                # a constant b0 beside a spectral w is broadcast to w's samples
                wk = self.w_kind
                n = (len(self.raw_params["w"]["value"]) if wk == "spectral"
                     else len(self.raw_params["w"]["bands"]) if wk == "bands" else 1)
                return np.full(n, float(v))
            if kind == "spectral":
                return np.array(v["value"], dtype=float)
            return np.array(list(v["bands"].values()), dtype=float)
        if kind == "constant":
            return np.full(len(bands), float(v))
        if kind == "bands":
            missing = [b.name for b in bands if b.name not in v["bands"]]
            if missing:
                raise SSMCInputError(
                    f"{key} is given for bands {list(v['bands'])}; requested band(s) {missing} are not "
                    f"among them (named-band entries are not resampled)", file=self.source_file,
                    entry=self.code, field=f"params.{key}.bands")
            return np.array([v["bands"][b.name] for b in bands], dtype=float)
        from ..physics.spectral import resample
        if average not in ("w", "albedo"):
            raise SSMCInputError(f"average must be 'w' or 'albedo', got {average!r}", field="average")
        try:
            if key == "w" and average == "albedo":
                # energy-consistent: average r_h(lambda) at the reference mu0, then invert per band
                rh = resample(v["wavelength_um"], r_h(np.array(v["value"]), MU0_LAB_DEFAULT), bands)
                return np.asarray(invert_w(np.clip(rh, 0.0, 1.0), MU0_LAB_DEFAULT))
            out = resample(v["wavelength_um"], v["value"], bands)
        except SSMCInputError as exc:
            raise SSMCInputError(f"cannot resample {key}: {exc.message}", file=self.source_file,
                                 entry=self.code, field=f"params.{key}") from None
        return np.clip(out, 0.0, 1.0) if key == "w" else out

    def params_dict(self, bands=None, average: str = "w") -> dict:
        """The HapkeParams fields as a plain dict (w, b0 arrays over the bands)."""
        p = self.raw_params
        d = {"w": self.spectral_values("w", bands, average), "b0": self.spectral_values("b0", bands),
             "h": p["h"], "phase": p["phase"], "theta_bar_deg": p.get("theta_bar_deg", 0.0)}
        if "theta_bar_band_deg" in p:       # a mean slope per band, resampled like w
            d["theta_bar_band_deg"] = self.spectral_values("theta_bar_band_deg", bands)
        for k in paramspec.phase_params(p["phase"]):   # xi, or b and c
            d[k] = p[k]
        if "n" in p:
            d["n"] = p["n"]
        d["s"] = p.get("s")
        if "s" in p:
            d["specular_norm"] = p.get("specular_norm", "paper")
            if "specular_masking" in p:
                d["specular_masking"] = p["specular_masking"]
        d["temperature_k"] = self.thermal.get("temperature_k")
        return d

    def params(self, bands=None, average: str = "w"):
        """`core.physics.params.HapkeParams` for this entry; w (and b0) resampled to ``bands`` (a
        `spectral.BandSet`) by response-weighted averaging (core.physics.spectral), or the entry's own
        samples when ``bands`` is None. ``average="w"`` (default) averages w(lambda) itself;
        ``average="albedo"`` averages r_h(lambda) at MU0_LAB_DEFAULT and inverts it per band
        (energy-consistent; differs by up to 0.037 in w at the vegetation red edge, see
        benchmarks/results/bench_library.json)."""
        from ..physics.params import HapkeParams
        d = self.params_dict(bands, average)
        if d["b0"] is None:
            del d["b0"]
        if d.get("s") is None:
            d.pop("s", None)
        if d.get("temperature_k") is None:
            d.pop("temperature_k", None)
        return HapkeParams.from_dict(d, nbands=len(d["w"]), file=self.source_file, entry=self.code)

    def summary(self) -> dict:
        """A JSON-able one-line summary (what `library list --json` prints per entry)."""
        w = self.spectral_values("w")
        nominal = sorted(k for k, p in self.provenance.items() if p.get("nominal"))
        return {"code": self.code, "name": self.name, "class": self.klass, "w_kind": self.w_kind,
                "w_range": [float(w.min()), float(w.max())],
                "wavelength_um": ([float(self.wavelengths_um[0]), float(self.wavelengths_um[-1])]
                                  if self.w_kind == "spectral" else None),
                "specular": "s" in self.raw_params, "nominal": nominal, "layer": self.layer,
                "source_file": None if self.source_file is None else str(self.source_file)}


def _kind(v) -> str:
    if isinstance(v, dict):
        return "bands" if "bands" in v else "spectral"
    return "constant"


# ----------------------------------------------------------------------------- the library
class Library:
    """The layered library: code -> Entry."""

    def __init__(self, entries: Iterable[Entry] = (), layers: list[tuple[str, list[Path]]] | None = None,
                 shadowed: list[tuple[int, str, str]] | None = None, *,
                 blocked: dict | None = None, unattributed: list | None = None):
        self._entries: dict[int, Entry] = {}
        for e in entries:
            self._entries[e.code] = e
        self.layers = layers or []
        self.shadowed = shadowed or []
        #: code -> the SSMCInputError of the invalid file that defines it (load_library(strict=False)):
        #: asking for that code raises it; every other code stays usable
        self.blocked: dict[int, SSMCInputError] = dict(blocked or {})
        #: problems that name no code (an empty or binary file, a missing folder): said when a code
        #: is not found, since such a file may have been meant to define it
        self.unattributed: list[SSMCInputError] = list(unattributed or [])

    def get(self, code) -> Entry:
        c = _as_code(code)
        if c in self.blocked:
            raise self.blocked[c]
        try:
            return self._entries[c]
        except KeyError:
            known = ", ".join(str(k) for k in self.codes()[:40])
            more = ""
            if self.unattributed:
                more = (f"; {len(self.unattributed)} library file(s) could not be read and may define it, "
                        f"first: {self.unattributed[0]}")
            raise SSMCInputError(f"unknown SSMC code {c} (known: {known or 'none'}){more}", entry=c,
                                 field="code") from None

    def by_name(self, name: str) -> Entry:
        for e in self:
            if e.name.lower() == str(name).lower():
                return e
        raise SSMCInputError(f"no entry named {name!r}", entry=name, field="name")

    def codes(self) -> list[int]:
        return sorted(self._entries)

    def __iter__(self) -> Iterator[Entry]:
        return (self._entries[c] for c in self.codes())

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, code) -> bool:
        try:
            return _as_code(code) in self._entries
        except SSMCInputError:
            return False


def _as_code(code) -> int:
    if isinstance(code, bool):
        raise SSMCInputError(f"an SSMC code is an integer, got {code!r}", entry=code, field="code")
    if isinstance(code, (int, np.integer)):
        return int(code)
    if isinstance(code, str) and code.strip().lstrip("+").isdigit():
        return int(code)
    raise SSMCInputError(f"an SSMC code is an integer, got {code!r}", entry=code, field="code")


def _files_in(p: Path) -> list[Path]:
    if p.is_dir():
        return sorted(q for q in p.rglob("*.toml")
                      if not any(part.startswith(".") for part in q.relative_to(p).parts))
    return [p]


def _env_paths() -> list[Path]:
    raw = os.environ.get(ENV_VAR, "")
    return [Path(s).expanduser() for s in raw.split(os.pathsep) if s.strip()]


def library_layers(paths=None, *, include_bundled=True, env=True) -> list[tuple[str, list[Path]]]:
    """The library layers, highest precedence first: (layer name, [paths]). Each ``paths``
    argument and each ``SSMC_LIBRARY_PATH`` directory is a layer of its own."""
    out: list[tuple[str, list[Path]]] = []
    if paths is not None:
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        out += [("user", [Path(p).expanduser()]) for p in paths]
    if env:
        out += [("env", [p]) for p in _env_paths()]
    if include_bundled:
        out.append(("bundled", [LIBRARY_DIR]))
    # the same folder (or file) twice -- e.g. in --path and in SSMC_LIBRARY_PATH, or the bundled
    # folder named again -- is one layer, at its highest place: otherwise its entries would be
    # reported as shadowing themselves
    seen: set = set()
    unique = []
    for name, ps in out:
        key = _same_key(ps[0])
        if key in seen:
            continue
        seen.add(key)
        unique.append((name, ps))
    return unique


def _same_key(p: Path):
    """What makes two library paths the same: the resolved path (symlinks and '..' followed)."""
    try:
        return str(Path(p).resolve())
    except (OSError, RuntimeError):   # a symlink loop: compare the spelling
        return str(Path(p).absolute())


def validate_files(paths: Iterable, layer: str = "user", *, listed: bool = False
                   ) -> tuple[list[Entry], list[SSMCInputError]]:
    """Read and validate every entry file under ``paths`` (one layer). Returns all entries that
    validated and every error (including duplicate codes within the layer). ``listed``: the paths
    are entry files already listed from their folders (`collect_library`), each read as a file:
    a folder, FIFO or link to one named ``*.toml`` in a library folder is an error naming it
    (it was expanded as a folder and skipped when empty)."""
    entries: list[Entry] = []
    errors: list[SSMCInputError] = []
    for p in paths:
        p = Path(p)
        if not p.exists():
            why = (f"is a symbolic link to {os.readlink(p)!r}, which does not exist" if p.is_symlink()
                   else "no such file or directory")
            errors.append(SSMCInputError(why, file=p, entry="?", field="(path)"))
            continue
        for f in ([p] if listed else _files_in(p)):
            data, errs = read_entry_file(f)
            errors += errs
            if data is not None:
                entries.append(Entry(data, f, layer))
    seen: dict[int, Entry] = {}
    unique = []
    for e in entries:
        if e.code in seen:
            errors.append(SSMCInputError(f"duplicate code {e.code}: also defined in {seen[e.code].source_file}",
                                         file=e.source_file, entry=e.code, field="code"))
        else:
            seen[e.code] = e
            unique.append(e)
    return unique, errors


def collect_library(layers: list[tuple[str, list[Path]]], allow_shadow: bool = False
                    ) -> tuple[Library, list[SSMCInputError]]:
    """Merge ``layers`` (highest precedence first, as `library_layers` gives them) into a Library,
    returning it with every problem found (`library validate` reports them all)."""
    merged: dict[int, Entry] = {}
    shadowed: list[tuple[int, str, str]] = []
    errors: list[SSMCInputError] = []
    # a file reached through two layers (a folder and a file inside it, or a symlink) is read once,
    # in the highest layer that reaches it
    seen: set = set()
    files_of = []
    for name, paths in layers:
        files = []
        for p in paths:
            p = Path(p)
            for f in (_files_in(p) if p.exists() else [p]):   # a missing path: validate_files says so
                key = _same_key(f)
                if key not in seen:
                    seen.add(key)
                    files.append(f)
        files_of.append((name, files))
    for name, paths in reversed(files_of):  # lowest layer first, so higher layers shadow lower ones
        entries, errs = validate_files(paths, layer=name, listed=True)
        errors += errs
        for e in entries:
            if e.code in merged:
                lower = merged[e.code]
                if not allow_shadow:
                    errors.append(SSMCInputError(
                        f"code {e.code} ('{e.name}') shadows the {lower.layer} entry '{lower.name}' in "
                        f"{lower.source_file}; use another code, or allow shadowing explicitly "
                        f"(--allow-shadow / allow_shadow=True)", file=e.source_file, entry=e.code,
                        field="code"))
                    continue
                shadowed.append((e.code, str(lower.source_file), str(e.source_file)))
            merged[e.code] = e
    return Library(merged.values(), layers, shadowed), errors


def _code_of(err: SSMCInputError):
    """The SSMC code an entry file's error is about: its entry when that is a code, else the
    number that starts the file name (``00951_name.toml``, `entry_filename`), else None."""
    if isinstance(err.entry, int) and not isinstance(err.entry, bool):
        return err.entry
    if err.file:
        m = re.match(r"(\d{1,5})_", Path(err.file).name)
        if m:
            return int(m.group(1))
    return None


def load_library(paths=None, allow_shadow: bool = False, *, include_bundled: bool = True,
                 env: bool = True, strict: bool = True) -> Library:
    """Load the layered library (see the module docstring). Raises the first `SSMCInputError`
    (with a count of the others; `library validate` lists them all).

    ``strict=False`` (eval, realtime: commands that use one code): an invalid file blocks only
    the code it defines -- `Library.get` of that code raises the file's own error (file, entry,
    field), every other code loads; a problem that names no code (an empty or binary file, a
    missing folder) blocks nothing and is said when a code is not found (`Library.unattributed`)."""
    lib, errors = collect_library(library_layers(paths, include_bundled=include_bundled, env=env),
                                  allow_shadow)
    if errors and not strict:
        blocked: dict[int, SSMCInputError] = {}
        unattributed = []
        for err in errors:
            code = _code_of(err)
            if code is None:
                unattributed.append(err)
            else:
                blocked.setdefault(code, err)
        return Library(lib, lib.layers, lib.shadowed, blocked=blocked, unattributed=unattributed)
    if errors:
        first = errors[0]
        if len(errors) > 1:
            raise SSMCInputError(f"{first.message} (and {len(errors) - 1} more problem(s); run "
                                 f"'python -m ssmc_addon library validate' to list them)",
                                 file=first.file, entry=first.entry, field=first.field)
        raise first
    return lib


_LIBRARY_CACHE: dict = {}


def cached_library():
    """`load_library()` (bundled + SSMC_LIBRARY_PATH), cached on the files' paths, sizes and
    modification times (a changed, added or removed entry file reloads it). A library that fails to
    load raises its own SSMCInputError. (Moved here from core.terrain.dem.)"""
    key = []
    for _name, paths in library_layers():
        for root in paths:
            root = Path(root)
            files = sorted(root.rglob("*.toml")) if root.is_dir() else [root]
            for f in files:
                try:
                    st = f.stat()
                    key.append((str(f), st.st_size, st.st_mtime_ns))
                except OSError:
                    key.append((str(f), None, None))
    key = tuple(key)
    lib = _LIBRARY_CACHE.get(key)
    if lib is None:
        lib = load_library()
        _LIBRARY_CACHE.clear()
        _LIBRARY_CACHE[key] = lib
    return lib


# ----------------------------------------------------------------------------- writing
_SLUG = re.compile(r"[^a-z0-9]+")


def entry_filename(data: dict) -> str:
    """``<code:05d>_<slug of name>.toml`` (sorts by code, readable)."""
    slug = _SLUG.sub("_", data["name"].lower()).strip("_")[:48] or "entry"
    return f"{int(data['code']):05d}_{slug}.toml"


HEADER = ("SSMC materials library entry, schema v{v}. Format: docs/library.md.\n"
          "Parameters: Hapke-Shepard model (Baer et al. 2000, Eq. 2). Units: w, b0, h, xi, b, c, n, s\n"
          "unitless; theta_bar_deg degrees; wavelength_um micrometres; temperature_k kelvin.")


def _as_data(entry_or_dict) -> dict:
    if isinstance(entry_or_dict, Entry):
        return entry_or_dict.data
    if isinstance(entry_or_dict, dict):
        return entry_or_dict
    raise TypeError(f"write_entry needs an Entry or a dict, got {type(entry_or_dict).__name__}")


def _plain(obj):
    """numpy arrays/scalars -> lists/floats, so the writer and validator see TOML-able values."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [_plain(v) for v in obj.tolist()]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def render_entry(entry_or_dict, *, target: Path | None = None) -> tuple[dict, str]:
    """Validate an entry and serialise it: returns (normalised dict, TOML text). The text is parsed
    back and re-validated, so what is written is exactly what will be read."""
    doc = _plain(_as_data(entry_or_dict))
    data, errs = check_document(doc, target)
    if errs:
        raise errs[0]
    text = schema.dumps_toml(data, header=HEADER.format(v=schema.SCHEMA_VERSION))
    back, errs = check_document(tomllib.loads(text), target)
    if errs or back != data:  # pragma: no cover - writer bug guard
        raise RuntimeError(f"TOML writer round trip failed for code {data.get('code')}")
    return data, text


def is_bundled(path) -> bool:
    """True if ``path`` (a file or a directory, existing or not) lies in the bundled library,
    after resolving symbolic links and relative parts."""
    bundled = Path(LIBRARY_DIR).resolve()
    p = Path(path).expanduser().resolve()
    return p == bundled or bundled in p.parents


def refuse_bundled(path, *, field="(path)", entry=None):
    """SSMCInputError if ``path`` is in the bundled library (written only by tools/derive_library.py)."""
    if is_bundled(path):
        raise SSMCInputError(f"is the bundled library ({Path(LIBRARY_DIR).resolve()}), which only "
                             f"tools/derive_library.py writes; write user entries to a folder of "
                             f"your own (--to DIR / SSMC_LIBRARY_PATH)", file=path, entry=entry,
                             field=field)


def _file_with_code(folder: Path, code: int) -> Path | None:
    """The entry file in `folder` that holds `code` (first in `_files_in` order), or None."""
    for f in _files_in(folder):
        d, _ = read_entry_file(f)
        try:
            c = d["code"] if d else schema.guess_code(
                read_bytes_bounded(f, max_bytes=MAX_FILE_BYTES).decode("utf-8", errors="replace"))
        except SSMCInputError:   # not a regular file of bounded size: holds no code
            c = None
        if c == code:
            return f
    return None


def entry_target(entry_or_dict, path) -> Path:
    """The file `write_entry(entry, path)` writes (or would refuse to replace): `path` itself, or
    in a library directory the file that already holds the entry's code, else
    `entry_filename(data)` there. Writes nothing (callers check it against their inputs)."""
    data = _as_data(entry_or_dict)
    path = Path(path)
    if path.is_dir():
        return _file_with_code(path, int(data["code"])) or path / entry_filename(data)
    return path


def write_entry(entry_or_dict, path, overwrite: bool = False, *, bundled: bool = False) -> Path:
    """Validate and atomically write one entry (temporary file + os.replace, core.files.atomic).

    ``path`` is a file or a library directory (then the file is ``entry_filename(data)`` inside,
    or the existing file that holds the same code). An existing file, or an existing entry with the
    same code anywhere in that directory, is replaced only with ``overwrite=True``; otherwise
    ``SSMCInputError`` and nothing is written. A path in the bundled library (symbolic links
    resolved) is refused unless ``bundled=True`` (tools/derive_library.py only). Returns the path
    written.
    """
    path = Path(path)
    data, text = render_entry(entry_or_dict, target=path)
    if not bundled:
        refuse_bundled(path, entry=data["code"])
    code = data["code"]
    if path.is_dir():
        existing = _file_with_code(path, code)
        if existing is not None:
            if not overwrite:
                raise SSMCInputError(f"code {code} already exists in {existing}; refusing to overwrite "
                                     f"(use overwrite=True / --overwrite)", file=existing, entry=code,
                                     field="code")
            target = existing
        else:
            target = path / entry_filename(data)
    else:
        target = path
        if target.suffix != ".toml":
            raise SSMCInputError("library entry files end in .toml", file=target, entry=code,
                                 field="(path)")
        if target.exists() and not overwrite:
            raise SSMCInputError("file exists; refusing to overwrite (use overwrite=True / --overwrite)",
                                 file=target, entry=code, field="(path)")
    atomic_write_text(target, text)
    return target


# ----------------------------------------------------------------------------- inversion
def _H(x, w):
    # exact H pointwise: invert_w bisects on w, so every step brings new albedos (hfunc.H_pointwise)
    from ..physics.hfunc import H_pointwise
    return H_pointwise(x, w)


_GL_X, _GL_W = np.polynomial.legendre.leggauss(48)
_GL_MU = 0.5 * (_GL_X + 1.0)
_GL_WT = 0.5 * _GL_W


def r_h(w, mu0):
    """Directional-hemispherical reflectance ``r_h(mu0) = 1 - gamma H(mu0)`` (unitless), exact H
    (notes section 2; isotropic scatterers, Hapke 1981 Eq. 38 form). ``mu0 = "hemispherical"``
    gives the bihemispherical (spherical) albedo ``2 Int_0^1 r_h(mu0) mu0 dmu0`` (48-point
    Gauss-Legendre). Broadcasts."""
    w = np.asarray(w, dtype=float)
    gamma = np.sqrt(np.clip(1.0 - w, 0.0, 1.0))
    if isinstance(mu0, str):
        if mu0 != "hemispherical":
            raise SSMCInputError(f"mu0 must be a number in (0, 1] or 'hemispherical', got {mu0!r}",
                                 field="mu0")
        Hm = _H(_GL_MU, w[..., None])                              # (..., 48)
        return 1.0 - gamma * 2.0 * np.sum(Hm * _GL_MU * _GL_WT, axis=-1)
    mu0 = np.asarray(mu0, dtype=float)
    if np.any(~np.isfinite(mu0)) or np.any(mu0 <= 0) or np.any(mu0 > 1):
        raise SSMCInputError(f"mu0 must be in (0, 1], got {mu0}", field="mu0")
    return 1.0 - gamma * _H(mu0, w)


def invert_w(rh, mu0=MU0_LAB_DEFAULT, *, tol: float = 2.0 ** -54):
    """Exact 1-D inversion of ``r_h(mu0) = 1 - gamma H(mu0)`` for w (unitless, notes section 2).

    Vectorised bisection on gamma = sqrt(1 - w) in [0, 1] (r_h is strictly decreasing in gamma,
    from 1 at gamma = 0 to 0 at gamma = 1). Bisecting in gamma rather than w keeps the problem well
    conditioned near w = 1, where dr_h/dw is infinite: 54 halvings fix gamma to 6e-17, hence
    r_h(w) reproduces ``rh`` to ~1e-15 and w is exact to ~1e-16 everywhere. ``rh`` outside [0, 1]
    raises ``SSMCInputError``. Broadcasts against ``mu0`` (a number or "hemispherical").
    """
    rh = np.asarray(rh, dtype=float)
    if np.any(~np.isfinite(rh)):
        raise SSMCInputError("reflectance contains NaN or Inf", field="reflectance")
    if np.any(rh < 0) or np.any(rh > 1):
        bad = rh[(rh < 0) | (rh > 1)].ravel()[0]
        raise SSMCInputError(f"a hemispherical reflectance must be in [0, 1], got {bad}",
                             field="reflectance")
    if not isinstance(mu0, str):
        rh, mu0 = np.broadcast_arrays(rh, np.asarray(mu0, dtype=float))
    lo = np.zeros(rh.shape)   # gamma = 0: w = 1, r_h = 1
    hi = np.ones(rh.shape)    # gamma = 1: w = 0, r_h = 0
    n_iter = int(np.ceil(np.log2(1.0 / tol)))
    for _ in range(n_iter):
        mid = 0.5 * (lo + hi)
        too_bright = r_h(1.0 - mid * mid, mu0) > rh   # r_h too high -> gamma must grow
        lo = np.where(too_bright, mid, lo)
        hi = np.where(too_bright, hi, mid)
    g = 0.5 * (lo + hi)
    w = 1.0 - g * g
    w = np.where(rh == 0.0, 0.0, np.where(rh == 1.0, 1.0, w))
    return w if w.ndim else float(w)
