"""PCD point-cloud files (the Point Cloud Library format) without a new dependency.

Reads ``DATA ascii``, ``DATA binary`` and ``DATA binary_compressed`` (LZF, column-major) files with
any fields, and writes ascii or binary ones. A map is returned as ``(N, 3)`` float32 metres
(fields x, y, z); :func:`read_pcd_fields` gives every field by name.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

_TYPES = {("F", 4): np.float32, ("F", 8): np.float64,
          ("I", 1): np.int8, ("I", 2): np.int16, ("I", 4): np.int32, ("I", 8): np.int64,
          ("U", 1): np.uint8, ("U", 2): np.uint16, ("U", 4): np.uint32, ("U", 8): np.uint64}


def _read_header(f, path) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    while True:
        line = f.readline()
        if not line:
            raise ValueError(f"{path}: PCD header ends before a DATA line (truncated or not a PCD)")
        text = line.decode("ascii", errors="replace").strip()
        if not text or text.startswith("#"):
            continue
        key, *values = text.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, f.tell()


def _lzf_decompress(data: bytes, size: int) -> bytes:
    """Plain LZF decoder (the format PCL's binary_compressed uses); runs once per file."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            out += data[i:i + ctrl + 1]
            i += ctrl + 1
        else:  # back reference
            length = ctrl >> 5
            if length == 7:
                length += data[i]
                i += 1
            ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
            i += 1
            if ref < 0:
                raise ValueError("corrupt LZF stream in PCD binary_compressed data")
            length += 2
            if ref + length <= len(out):
                out += out[ref:ref + length]
            else:  # overlapping copy repeats the pattern
                for k in range(length):
                    out.append(out[ref + k])
    if len(out) != size:
        raise ValueError(f"LZF stream decoded to {len(out)} bytes, header says {size}")
    return bytes(out)


def read_pcd_fields(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every field of a PCD file: name -> (N,) array (or (N, count) for count > 1)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"PCD file {path} does not exist")
    with open(path, "rb") as f:
        header, offset = _read_header(f, path)
        body = f.read()
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        npts = int(header["POINTS"][0]) if "POINTS" in header else \
            int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as err:
        raise ValueError(f"{path}: malformed PCD header ({err!r})") from None
    try:
        dtypes = [np.dtype(_TYPES[(t.upper(), s)]) for t, s in zip(types, sizes)]
    except KeyError as err:
        raise ValueError(f"{path}: unsupported PCD field type/size {err}") from None
    out: dict[str, np.ndarray] = {}
    if kind == "ascii":
        text = body.decode("ascii", errors="replace").split()
        ncol = sum(counts)
        if len(text) < npts * ncol:
            raise ValueError(f"{path}: ascii PCD has {len(text)} values, expected {npts * ncol} "
                             f"(file truncated?)")
        table = np.array(text[:npts * ncol], dtype=np.float64).reshape(npts, ncol)
        col = 0
        for name, d, c in zip(names, dtypes, counts):
            out[name] = table[:, col:col + c].astype(d).squeeze(-1) if c == 1 else \
                table[:, col:col + c].astype(d)
            col += c
    elif kind == "binary":
        rec = np.dtype([(f"f{k}", d, (c,)) for k, (d, c) in enumerate(zip(dtypes, counts))])
        if len(body) < npts * rec.itemsize:
            raise ValueError(f"{path}: binary PCD has {len(body)} bytes of data, expected "
                             f"{npts * rec.itemsize} (file truncated?)")
        arr = np.frombuffer(body, dtype=rec, count=npts)
        for k, (name, c) in enumerate(zip(names, counts)):
            out[name] = arr[f"f{k}"][:, 0] if c == 1 else arr[f"f{k}"]
    elif kind == "binary_compressed":
        if len(body) < 8:
            raise ValueError(f"{path}: binary_compressed PCD is truncated")
        csize, usize = struct.unpack("<II", body[:8])
        if len(body) < 8 + csize:
            raise ValueError(f"{path}: binary_compressed PCD is truncated")
        raw = _lzf_decompress(body[8:8 + csize], usize)
        pos = 0
        for name, d, c in zip(names, dtypes, counts):  # column-major: one field after another
            nbytes = npts * c * d.itemsize
            a = np.frombuffer(raw, dtype=d, count=npts * c, offset=pos).reshape(npts, c)
            out[name] = a[:, 0] if c == 1 else a
            pos += nbytes
    else:
        raise ValueError(f"{path}: unsupported PCD DATA kind {kind!r}")
    out.pop("_", None)
    return out


def read_pcd(path: str | os.PathLike) -> np.ndarray:
    """The x, y, z fields of a PCD file as (N, 3) float32 metres; NaN points are dropped."""
    fields = read_pcd_fields(path)
    missing = [k for k in "xyz" if k not in fields]
    if missing:
        raise ValueError(f"{path}: PCD has no field(s) {missing} (fields: {sorted(fields)})")
    pts = np.stack([fields["x"], fields["y"], fields["z"]], axis=-1).astype(np.float32)
    return pts[np.isfinite(pts).all(axis=1)]


def write_pcd(path: str | os.PathLike, points: np.ndarray, *, intensity: np.ndarray | None = None,
              data: str = "binary") -> None:
    """Write (N, 3) points (+ optional (N,) intensity) as a float32 PCD, atomically."""
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    cols = [points]
    names = ["x", "y", "z"]
    if intensity is not None:
        cols.append(np.asarray(intensity, np.float32).reshape(-1, 1))
        names.append("intensity")
    table = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype=np.float32)
    n, k = table.shape
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            f"FIELDS {' '.join(names)}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
            f"COUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {n}\nDATA {data}\n")
    if data not in ("binary", "ascii"):
        raise ValueError(f"write_pcd: data must be 'binary' or 'ascii', got {data!r}")
    from evloc_jax.data import files

    with files.atomic_open(path, "wb") as f:
        f.write(head.encode("ascii"))
        if data == "binary":
            f.write(table.tobytes())
        else:
            np.savetxt(f, table, fmt="%.9g")
