"""Classification over a large image as chunked Dask arrays (issue #19 item 3). bpy-free.

`classify IMAGE --out DIR --tiles AUTO|NxM [--scheduler ADDRESS | --local-workers K]`
(cli.cmd_classify) cuts the image into N x M blocks of whole pixels (core.scale.scaleout.parse_tiles;
AUTO: per axis the fewest blocks that divide the side with at most core.scale.scaleout.AUTO_MAX_TILE_PX
px each) and runs the classifier of core.classification.classify on each block as one task of a
`dask.array.map_blocks` over the pixel arrays (`block_arrays`): the forward model per pixel, as
the untiled run (core.classification.classify.classify with the confusable groups and the sky tables decided once
on the whole image by the driver, `decide`), so every pixel gets the same code, margin and
confidence as in the untiled run. A worker holds one block's inputs and outputs plus the
classifier's bounded chunk temporaries (core.classification.classify.CHUNK_ELEMENTS).

Each finished block is saved by the driver as `DIR/classify-tiles/<key>.npy` (atomic; `key` =
SHA-256 of the block's input pixels, the candidates, the noise model and the groups: content, not
position), so a re-run skips finished blocks and a killed run never leaves a block that counts as
done; the outputs are then streamed from those files 256 x 256 px at a time (`write_channel_streamed`)
and published in one set (core.files.atomic.output_run) by the command.

The image itself is read whole by the driver (an EXR has no windowed reads here); the distributed
part is the classification, which is where the time goes (docs/scaleout.md "Classification").
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError

TILES_DIR = "classify-tiles"
#: channels of one block's result (float64: labels up to GROUP_LABEL_BASE + k are exact)
CHANNELS = ("label.hapke", "confidence.hapke", "margin.hapke", "best_code.hapke",
            "label.lambert", "confidence.lambert", "margin.lambert", "best_code.lambert",
            "mixed.hapke", "mixed.lambert", "label.sam", "margin.sam")
#: /2: the mixture model, the image's priors and the SAM baseline (issue #25 item 22)
KEY_VERSION = "ssmc-classify-block/2"
SEGMENT = 256


def plan_blocks(shape, tiles) -> tuple[tuple, tuple, tuple]:
    """((N, M), row chunks, column chunks) of an image (ny, nx) for --tiles `tiles` (text).
    A grid that does not divide the image raises SSMCInputError naming --tiles."""
    from .scaleout import _auto_grid, parse_tiles
    ny, nx = shape
    g = parse_tiles(tiles)
    if g == "AUTO":
        g = _auto_grid(nx, ny, 0)
    n, m = g
    if nx % n or ny % m:
        raise SSMCInputError(f"a {n}x{m} grid does not divide the {nx} x {ny} px image into whole pixels "
                             f"(columns {nx} / {n}, rows {ny} / {m})", field="--tiles")
    return (n, m), (ny // m,) * m, (nx // n,) * n


def _proto(img):
    """The Image without its per-pixel arrays (what every block task carries)."""
    return dataclasses.replace(img, radiance=None, incidence_deg=None, emission_deg=None, azimuth_deg=None,
                               sun_visibility=None, sky_view=None, valid=None, normal_z=None, position=None,
                               truth=None, meta={})


def pack(img) -> np.ndarray:
    """(ny, nx, 6 + nb) float32: incidence, emission, azimuth (deg), sun visibility, sky-view factor,
    valid (0/1), radiance per band (W m^-2 sr^-1 um^-1): the values core.classification.classify reads, as stored."""
    g = [img.incidence_deg, img.emission_deg, img.azimuth_deg, img.sun_visibility, img.sky_view, img.valid]
    return np.concatenate([np.stack([np.asarray(a, np.float32) for a in g], -1),
                           np.asarray(img.radiance, np.float32)], -1)


def classify_block(x, ctx):
    """One block (h, w, 6 + nb) -> (h, w, len(CHANNELS)) float64 (the map_blocks function); ctx:
    what every block shares (`context`)."""
    from ..classification.classify import classify
    from ..classification.classify import classify_sam
    proto, cands, snr, groups = ctx["proto"], ctx["cands"], ctx["snr"], ctx["groups"]
    sub = dataclasses.replace(proto, incidence_deg=x[..., 0], emission_deg=x[..., 1], azimuth_deg=x[..., 2],
                              sun_visibility=x[..., 3], sky_view=x[..., 4], valid=x[..., 5] > 0.5,
                              radiance=x[..., 6:])
    out = np.empty(x.shape[:2] + (len(CHANNELS),), np.float64)
    for k, method in enumerate(("hapke", "lambert")):
        r = classify(sub, cands, snr=snr, method=method, groups=groups[method],
                     tables=ctx["tables"] if method == "hapke" else None, albedo=ctx["albedo"],
                     priors=ctx["priors"][method])
        out[..., 4 * k + 0] = r.label
        out[..., 4 * k + 1] = r.confidence
        out[..., 4 * k + 2] = r.margin
        out[..., 4 * k + 3] = r.best_code
        out[..., 8 + k] = r.mixed
    r = classify_sam(sub, cands, reference=ctx["sam_reference"])
    out[..., 10] = r.label
    out[..., 11] = r.margin
    return out


def decide(img, cands, snr):
    """What the blocks share, decided once on the whole image: {"groups": {method: (groups,
    distances)}, "priors": {method: the EM priors}, "tables": sky tables or None, "albedo": the
    baseline's A_c, "sam_reference": the SAM baseline's spectra} (core.classification.classify.decide_groups,
    decide_priors, _sky_tables, lambert_albedo, sam_reference)."""
    from ..classification.classify import (_sky_tables, decide_groups, decide_priors, lambert_albedo,
                                           sam_reference)
    tables = _sky_tables(cands, img.h_function) if np.any(img.sky > 0) else None
    tab = {"hapke": tables, "lambert": None}
    return {"tables": tables, "albedo": lambert_albedo(img, cands),
            "sam_reference": sam_reference(img, cands, tables),
            "groups": {m: decide_groups(img, cands, snr=snr, method=m, tables=tab[m]) for m in ("hapke", "lambert")},
            "priors": {m: decide_priors(img, cands, snr=snr, method=m, tables=tab[m]) for m in ("hapke", "lambert")}}


def compute_blocks(client, img, cands, snr, shared, rows, cols, todo, *, packed=None, retries=None):
    """Yield ((i, j), result block (h, w, len(CHANNELS)) float64) for the blocks `todo` as they
    finish on `client`'s cluster: `dask.array.map_blocks(classify_block)` over the packed pixel
    arrays (chunks = the blocks), only the blocks asked for computed; a task whose worker died is
    retried `retries` times (default core.scale.scaleout.TASK_RETRIES)."""
    import dask.array as da
    import distributed

    from .scaleout import TASK_RETRIES
    packed = pack(img) if packed is None else packed
    import uuid
    # keys of their own per call: a second call on the same client never meets keys the first is
    # still releasing (distributed cancels such tasks: "lost dependencies")
    run = uuid.uuid4().hex[:12]
    x = da.from_array(packed, chunks=(tuple(rows), tuple(cols), packed.shape[-1]), name=f"ssmc-classify-in-{run}")
    import dask
    # the shared context (sky tables: MBs) one key of the graph, not embedded in every task
    ctx = dask.delayed({"proto": _proto(img), "cands": cands, "snr": snr, **shared}, traverse=False,
                       name=f"ssmc-classify-ctx-{run}")
    y = da.map_blocks(classify_block, x, ctx, dtype=np.float64,
                      chunks=(tuple(rows), tuple(cols), (len(CHANNELS),)), name=f"ssmc-classify-block-{run}")
    blocks = y.to_delayed()
    futs = client.compute([blocks[i, j, 0] for i, j in todo],
                          retries=TASK_RETRIES if retries is None else retries)
    where = {f.key: ij for f, ij in zip(futs, todo)}
    for fut in distributed.as_completed(futs):
        out = fut.result()
        fut.release()
        yield where[fut.key], out


def _jsonable_params(p):
    d = dataclasses.asdict(p) if dataclasses.is_dataclass(p) else dict(vars(p))
    return {k: (np.asarray(v).tolist() if isinstance(v, (np.ndarray, list, tuple)) else v) for k, v in d.items()}


def block_keys(packed, rows, cols, img, cands, snr, shared) -> list:
    """[[key per block column] per block row]: SHA-256 of the block's input pixels and of everything
    else that decides its result (module doc)."""
    common = hashlib.sha256(json.dumps({
        "version": KEY_VERSION, "codes": cands.codes,
        "params": {str(c): _jsonable_params(cands.params[c]) for c in cands.codes},
        "snr": snr, "noise": img.noise, "bands": list(img.bands.names),
        "direct": np.asarray(img.direct).tolist(), "sky": np.asarray(img.sky).tolist(),
        "T": np.asarray(img.transmittance).tolist(), "Lp": np.asarray(img.path_radiance).tolist(),
        "sun_zenith_deg": img.sun_zenith_deg, "h_function": img.h_function,
        "groups": {m: g[0] for m, g in shared["groups"].items()}, "priors": shared["priors"],
        "sam_reference": np.asarray(shared["sam_reference"]).tolist()}, sort_keys=True, default=str).encode())
    keys, r0 = [], 0
    for h in rows:
        row, c0 = [], 0
        for w in cols:
            hsh = common.copy()
            hsh.update(np.ascontiguousarray(packed[r0:r0 + h, c0:c0 + w]).tobytes())
            hsh.update(f"{h}x{w}".encode())
            row.append(hsh.hexdigest()[:32])
            c0 += w
        keys.append(row)
        r0 += h
    return keys


def tile_path(tiles_dir, key) -> Path:
    return Path(tiles_dir) / f"{key}.npy"


def save_block(tiles_dir, key, arr) -> Path:
    """The block's result, atomically (a partial file never has the final name)."""
    from ..files.atomic import atomic_path
    p = tile_path(tiles_dir, key)
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.ascontiguousarray(arr, np.float64), allow_pickle=False)
    return p


def block_done(tiles_dir, key, shape) -> bool:
    p = tile_path(tiles_dir, key)
    if not p.is_file():
        return False
    try:
        a = np.load(p, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError):
        return False
    return a.shape == tuple(shape) + (len(CHANNELS),) and a.dtype == np.float64


def load_channel(tiles_dir, keys, rows, cols, channel, r0, r1, c0, c1, dtype, fill):
    """Rows r0:r1, columns c0:c1 of one channel read from the block files (memory-mapped: only the
    blocks under the window are touched)."""
    k = CHANNELS.index(channel)
    out = np.full((r1 - r0, c1 - c0), fill, dtype)
    rb = np.concatenate([[0], np.cumsum(rows)])
    cb = np.concatenate([[0], np.cumsum(cols)])
    for i in range(len(rows)):
        a0, a1 = max(r0, rb[i]), min(r1, rb[i + 1])
        if a0 >= a1:
            continue
        for j in range(len(cols)):
            b0, b1 = max(c0, cb[j]), min(c1, cb[j + 1])
            if b0 >= b1:
                continue
            blk = np.load(tile_path(tiles_dir, keys[i][j]), mmap_mode="r", allow_pickle=False)
            v = np.asarray(blk[a0 - rb[i]:a1 - rb[i], b0 - cb[j]:b1 - cb[j], k])
            if np.issubdtype(dtype, np.integer):
                v = np.where(np.isfinite(v), v, fill)
            out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = v.astype(dtype)
    return out


def write_channel_streamed(path, shape, tiles_dir, keys, rows, cols, channel, *, dtype, nodata, description,
                           band=None):
    """One channel as a tiled (256 x 256), deflate-compressed TIFF on the image's pixel grid (GDAL_NODATA
    tag), written one 256 x 256 segment at a time from the block files: memory one segment
    (core.files.cog.write_tiff_streamed); BigTIFF where the map's size needs it (over 2^31 bytes
    uncompressed: H x W x the dtype's bytes). band: (description, unit) of its band, as GDAL_METADATA
    (core.files.cog.gdal_metadata: what GDAL and QGIS show)."""
    from ..files.cog import gdal_metadata, write_tiff_streamed
    H, W = shape
    T = SEGMENT
    fill = np.nan if np.issubdtype(dtype, np.floating) else nodata

    def segments():
        for r0 in range(0, H, T):
            for c0 in range(0, W, T):
                seg = np.full((T, T), fill, dtype)
                r1, c1 = min(H, r0 + T), min(W, c0 + T)
                seg[:r1 - r0, :c1 - c0] = load_channel(tiles_dir, keys, rows, cols, channel, r0, r1, c0, c1,
                                                       dtype, fill)
                yield seg
    tags = [(42113, "s", 0, str(nodata), True)]        # GDAL_NODATA
    if band is not None:
        tags.append((42112, "s", 0, gdal_metadata([{"description": band[0]}], band[1],
                                                  {"SSMC_GRID": "the image's pixels (row 0 = top)"}), True))
    # bigtiff=None: core.files.cog.write_tiff_streamed's choice, BigTIFF when the map's uncompressed
    # bytes exceed 2^31 (a classic TIFF's 32-bit offsets end at 4 GiB; was bigtiff=False: a map over
    # 4 GiB failed at the end of the run, issue #30)
    write_tiff_streamed(path, [((H, W), segments())], dtype=dtype, tile=T, extratags=tags,
                        description=description, bigtiff=None)
