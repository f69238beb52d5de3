"""A deterministic LZF encoder in numpy, for byte-identical HDF5 chunks (``writer.py``).

h5py's own LZF filter is liblzf built with an uninitialised hash table (liblzf's ``INIT_HTAB
0``), so the same chunk can compress to different (equally valid) bytes depending on what was on
the C stack before: the same seed then gave files that differed in a few bytes about one run in
eight. This encoder writes the same LZF format (any LZF decoder, h5py's filter included, reads
it), but chooses its back-references by a fixed rule: for one candidate distance d (e.g. the
element size, or an image row), every maximal run of bytes equal to the byte d earlier and at
least 3 long becomes back-references, everything else literal runs. Same input, same bytes.

LZF stream: a control byte c < 32 is followed by c + 1 literal bytes; otherwise c = (L << 5) |
(o >> 8) with L = length - 2 (7: one more byte adds to it), then the low byte of o; the copy
starts o + 1 bytes back. Lengths 3..264, distances 1..8192.
"""

from __future__ import annotations

import numpy as np

MAX_LITERAL = 32
MAX_MATCH = 264
MAX_DISTANCE = 8192


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and lengths of the maximal runs of True in a 1-D bool array."""
    edges = np.diff(np.concatenate([[0], mask.view(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    return starts, np.flatnonzero(edges == -1) - starts


def _within(counts: np.ndarray) -> np.ndarray:
    """0, 1, .., counts[0] - 1, 0, .., counts[1] - 1, ...: the rank of each item in its group."""
    return np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)


def _encode_one(b: np.ndarray, d: int) -> np.ndarray:
    n = b.size
    eq = np.zeros(n, bool)
    if d < n:
        eq[d:] = b[d:] == b[:-d]
    s, length = _runs(eq)
    keep = length >= 3
    s, length = s[keep], length[keep]
    q, r = length // MAX_MATCH, length % MAX_MATCH
    count = q + (r >= 3)
    run = np.repeat(np.arange(s.size), count)
    j = _within(count)
    m_start = s[run] + MAX_MATCH * j
    m_len = np.where(j < q[run], MAX_MATCH, r[run])
    cover = np.zeros(n + 1, np.int32)
    cover[m_start] += 1  # starts are distinct, and so are ends
    cover[m_start + m_len] -= 1
    literal = np.cumsum(cover[:n]) == 0
    # literal runs, split every 32 bytes
    ls, ll = _runs(literal)
    pieces = -(-ll // MAX_LITERAL)
    lrun = np.repeat(np.arange(ls.size), pieces)
    k = _within(pieces)
    l_start = ls[lrun] + MAX_LITERAL * k
    l_len = np.minimum(MAX_LITERAL, ll[lrun] - MAX_LITERAL * k)
    # tokens in input order: (start, length, is_match)
    start = np.concatenate([l_start, m_start])
    tok_len = np.concatenate([l_len, m_len])
    is_match = np.concatenate([np.zeros(l_start.size, bool), np.ones(m_start.size, bool)])
    order = np.argsort(start, kind="stable")
    start, tok_len, is_match = start[order], tok_len[order], is_match[order]
    size = np.where(is_match, np.where(tok_len - 2 >= 7, 3, 2), 1 + tok_len)
    off = np.cumsum(size) - size
    out = np.zeros(int(size.sum()), np.uint8)
    lit = ~is_match
    out[off[lit]] = tok_len[lit] - 1
    # literal bytes: each literal token copies b[start : start + len] to out[off + 1 :]
    lt_len = tok_len[lit]
    within = _within(lt_len)
    out[np.repeat(off[lit] + 1, lt_len) + within] = b[np.repeat(start[lit], lt_len) + within]
    code = tok_len[is_match] - 2
    o = d - 1
    mo = off[is_match]
    out[mo] = (np.minimum(code, 7) << 5) | (o >> 8)
    long = code >= 7
    out[mo[long] + 1] = code[long] - 7
    out[mo[long] + 2] = o & 0xFF
    out[mo[~long] + 1] = o & 0xFF
    return out


def compress(data, distances=(1,)) -> bytes:
    """LZF stream of the bytes of ``data`` (any array, C order); tries each back-reference
    distance in ``distances`` (1..8192 bytes) and keeps the shortest stream (ties: the first)."""
    b = np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    if b.size == 0:
        raise ValueError("lzf.compress: empty input")
    best = None
    for d in distances:
        if not 1 <= int(d) <= MAX_DISTANCE:
            raise ValueError(f"lzf.compress: distance {d} outside 1..{MAX_DISTANCE}")
        enc = _encode_one(b, int(d))
        if best is None or enc.size < best.size:
            best = enc
    return best.tobytes()
