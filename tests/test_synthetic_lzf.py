"""The deterministic LZF encoder (data.synthetic.lzf) and the writer's direct chunks: the stream
decodes to the input (a plain-Python LZF decoder written from the format, and h5py's own LZF
filter), the same input gives the same bytes, and event timestamps really shrink."""

import h5py
import numpy as np
import pytest

from evloc_jax.data.synthetic import lzf, writer


def lzf_decode(stream: bytes, n: int) -> bytes:
    """LZF format: c < 32: c + 1 literals; else length (c >> 5) + 2 (7: plus the next byte),
    copied from ((c & 31) << 8) + next byte + 1 bytes back, byte by byte."""
    out, i = bytearray(), 0
    while i < len(stream):
        c = stream[i]
        i += 1
        if c < 32:
            out += stream[i:i + c + 1]
            i += c + 1
            continue
        length = c >> 5
        if length == 7:
            length += stream[i]
            i += 1
        ref = len(out) - ((c & 31) << 8) - 1 - stream[i]
        i += 1
        assert ref >= 0
        for _ in range(length + 2):
            out.append(out[ref])
            ref += 1
    assert len(out) == n
    return bytes(out)


RNG = np.random.default_rng(0)
CASES = {
    "sorted int64": np.sort(RNG.integers(0, 10**7, 20000)).astype(np.int64),
    "random uint16": RNG.integers(0, 320, 5000).astype(np.uint16),
    "zeros": np.zeros(3000, np.int64),  # matches longer than 264 bytes
    "tiny": np.arange(2, dtype=np.uint8),
    "few values": RNG.integers(0, 3, 4000).astype(np.uint8),
    "image": np.repeat(RNG.integers(0, 255, (1, 12, 40, 1)).astype(np.uint8), 2, axis=1),
}


@pytest.mark.parametrize("name", list(CASES))
def test_stream_decodes_to_the_input_and_is_deterministic(name):
    a = CASES[name]
    for distances in [(1,), (a.itemsize,), (1, 40, 8)]:
        enc = lzf.compress(a, distances)
        assert lzf_decode(enc, a.nbytes) == a.tobytes()
        assert lzf.compress(a.copy(), distances) == enc
    if name in ("sorted int64", "zeros"):
        assert len(lzf.compress(a, (8,))) < 0.7 * a.nbytes


def test_bad_input():
    with pytest.raises(ValueError, match="empty"):
        lzf.compress(np.zeros(0, np.uint8))
    with pytest.raises(ValueError, match="distance"):
        lzf.compress(np.zeros(10, np.uint8), (0,))


def test_direct_chunks_read_back_through_the_h5py_filter(tmp_path):
    """Chunks that shrink are LZF (filter mask 0), the others raw (mask 1); h5py reads both, and
    the edge chunk's padding stays outside the dataset."""
    t = np.sort(RNG.integers(0, 10**7, 2500)).astype(np.int64)
    x = RNG.integers(0, 65535, 2500).astype(np.uint16)  # incompressible
    frames = RNG.integers(0, 255, (3, 16, 24, 1)).astype(np.uint8)
    frames[:, :, :12] = 7
    path = tmp_path / "c.h5"
    with writer.open_h5(path) as f:
        writer.write_chunked(f, "t", t, (1024,))
        writer.write_chunked(f, "x", x, (1024,))
        writer.write_chunked(f, "frames", frames, (1, 16, 24, 1))
    with h5py.File(path) as f:
        np.testing.assert_array_equal(f["t"][:], t)
        np.testing.assert_array_equal(f["x"][:], x)
        np.testing.assert_array_equal(f["frames"][:], frames)
        assert f["t"].compression == "lzf" and f["t"].chunks == (1024,)
        masks_t = {f["t"].id.get_chunk_info(i).filter_mask for i in range(3)}
        masks_x = {f["x"].id.get_chunk_info(i).filter_mask for i in range(2)}  # the 3rd: zero padding shrinks
        assert masks_t == {0} and masks_x == {1}
        assert f["t"].id.get_storage_size() < 0.8 * t.nbytes
    with pytest.raises(ValueError, match="span every axis"):
        with writer.open_h5(tmp_path / "d.h5") as f:
            writer.write_chunked(f, "frames", frames, (1, 8, 24, 1))


def test_event_writer_chunks_do_not_depend_on_how_batches_arrive(tmp_path):
    """150 k events (three chunks, the last partial) appended in two different splits: the same
    events read back, and the same file bytes (chunks are encoded whole)."""
    import hashlib

    from evloc_jax.data.synthetic.events import EventBatch

    rng = np.random.default_rng(1)
    n = 150_000
    t = np.sort(rng.integers(0, 2_000_000, n))
    x, y = rng.integers(0, 320, n).astype(np.uint16), rng.integers(0, 240, n).astype(np.uint16)
    p = rng.integers(0, 2, n).astype(np.int8)
    digests = []
    for split_seed in (2, 3):
        cuts = np.sort(np.random.default_rng(split_seed).choice(np.arange(1, n), 30, replace=False))
        path = tmp_path / f"e{split_seed}.h5"
        with writer.open_h5(path) as f:
            ew = writer.EventWriter(f.create_group("prophesee/left"), 2_000_000)
            for a, b in zip(np.r_[0, cuts], np.r_[cuts, n]):
                ew.append(EventBatch(x[a:b], y[a:b], t[a:b], p[a:b]), int(t[b - 1]))
            ew.finish()
        with h5py.File(path) as f:
            g = f["prophesee/left"]
            for name, want in (("t", t), ("x", x), ("y", y), ("p", p)):
                np.testing.assert_array_equal(g[name][:], want)
            assert g["t"].id.get_num_chunks() == 3
            np.testing.assert_array_equal(g["ms_map_idx"][:], np.searchsorted(t, np.arange(2001) * 1000))
        digests.append(hashlib.md5(path.read_bytes()).hexdigest())
    assert digests[0] == digests[1]
