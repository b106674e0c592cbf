"""Dense spectrogram tables: exact against scipy's convolution, the storage error bounds, padding and
serving under jit/vmap, and the atomic, keyed cache."""

import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from fsaavn_jax.audio.spectrogram import binaural_spectrogram
from fsaavn_jax.audio.spectrogram_table import (
    SceneTable,
    SpectrogramTable,
    TableCacheError,
    build_scene_table,
    accumulator,
    quantize,
    quantize_per_clip,
    read_table,
    store_table,
    write_table,
)
from fsaavn_jax.checked_npz import read_checked_npz

T = 16000  # 1 s at MP3D's rate keeps the test fast
N = 3


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    decay = np.exp(-np.arange(T) / 900.0)
    rirs = (rng.standard_normal((N, 4, N, 2, T)) * decay).astype(np.float32)
    rirs[1, :, 2] = 0.0  # a "missing" pair: the caller zeroes it
    clips = (0.05 * rng.standard_normal((2, T))).astype(np.float32)
    ref = np.stack([[[[np.asarray(binaural_spectrogram(np.stack(
        [scipy.signal.fftconvolve(clips[m].astype(np.float64), rirs[r, h, s, e])[:T] for e in range(2)]).astype(np.float32)))
        for s in range(N)] for h in range(4)] for r in range(N)] for m in range(2)])
    return rirs, clips, ref


@pytest.mark.parametrize("dtype", ["float32", "float16", "uint8"])
def test_table_matches_direct_convolution_within_its_storage_bound(data, dtype):
    rirs, clips, ref = data
    values, scale = build_scene_table(lambda r: rirs[r], N, clips, T, dtype=dtype, batch=5)
    assert values.shape == (2, N, 4, N, 65, 26, 2) and values.dtype == np.dtype(dtype)
    got = values.astype(np.float32) * scale[:, None, None, None, None, None, None]
    top = ref.max()
    bound = {"float32": 1e-5, "float16": top * 2.0**-11 + 1e-5,
             "uint8": float(scale.max()) / 2 + top * 2.0**-11 + 1e-5}[dtype]
    assert np.abs(got - ref).max() <= bound
    if dtype == "uint8":
        np.testing.assert_allclose(scale, ref.reshape(2, -1).max(axis=1) / 255, rtol=2e-3)
    assert np.all(got[:, 1, :, 2] == 0)  # zero RIR, zero spectrogram


def test_quantize_rejects_unknown_dtypes_and_handles_silence():
    with pytest.raises(ValueError, match="dtype must be one of"):
        quantize(np.zeros(3), "int8")
    q, s = quantize(np.zeros((2, 2), np.float32), "uint8")
    assert s == 1.0 and not q.any()


def test_quantize_per_clip_scales_each_sound_and_keeps_a_float16_table_in_place():
    rng = np.random.default_rng(1)
    out = accumulator((3, 4, 5), "float16")
    assert out.dtype == np.float16 and accumulator((1,), "float32").dtype == np.float32
    out[:] = rng.uniform(0, 1, out.shape) * np.array([1.0, 10.0, 0.0])[:, None, None]  # clip 2 silent
    q, scale = quantize_per_clip(out, "uint8")
    assert q.dtype == np.uint8 and q.shape == out.shape
    np.testing.assert_allclose(scale, [float(out[0].max()) / 255, float(out[1].max()) / 255, 1.0], rtol=1e-6)
    assert np.abs(q * scale[:, None, None] - out.astype(np.float32)).max() <= scale.max() / 2 + 1e-6
    assert q[:2].max() == 255 and not q[2].any()
    v, ones = quantize_per_clip(out, "float16")
    assert v is out and np.all(ones == 1.0)  # no second copy of the table
    with pytest.raises(ValueError, match="dtype must be one of"):
        quantize_per_clip(out, "int8")


def test_stack_pads_like_the_scene_bank_and_serves_under_vmap(data):
    rirs, clips, _ = data
    v3, s3 = build_scene_table(lambda r: rirs[r], N, clips[:1], T, dtype="uint8")
    v2, s2 = v3[:, :2, :, :2], s3  # a 2-node scene
    masks = [np.ones((N, N), bool), np.ones((2, 2), bool)]
    table = SpectrogramTable.stack([SceneTable(v3, s3), SceneTable(v2, s2)], masks, ["a"], T, max_nodes=4, num_slots=3)
    assert table.values.shape == (3, 1, 4, 4, 4, 65, 26, 2) and table.num_sounds == 1
    assert not np.asarray(table.rir_mask[1, 2:]).any() and not np.asarray(table.rir_mask[2]).any()
    r, h, s = np.meshgrid(np.arange(N), np.arange(4), np.arange(N), indexing="ij")
    r, h, s = (jnp.asarray(a.reshape(-1)) for a in (r, h, s))
    zero = jnp.zeros_like(r)
    got = jax.jit(jax.vmap(table.spectrogram))(zero, r, h, s, zero)
    want = v3[0].reshape(-1, 65, 26, 2).astype(np.float32) * s3[0]
    np.testing.assert_array_equal(np.asarray(got), want)
    assert float(jnp.abs(table.spectrogram(1, 3, 0, 3, 0)).max()) == 0.0  # padding is silent and masked
    assert not bool(table.valid(1, 3, 3))
    with pytest.raises(ValueError, match="cannot hold"):
        SpectrogramTable.stack([SceneTable(v3, s3)], masks[:1], ["a"], T, max_nodes=2)


def test_cache_is_atomic_keyed_and_checksummed(tmp_path):
    path = tmp_path / "t" / "x.npz"
    arrays = {"values": np.arange(10, dtype=np.uint8), "scale": np.asarray(0.5, np.float32)}
    write_table(path, "key-1", arrays)
    assert not list(path.parent.glob("*.tmp"))
    got = read_table(path, "key-1")
    np.testing.assert_array_equal(got["values"], arrays["values"])
    with pytest.raises(TableCacheError, match="other inputs"):
        read_table(path, "key-2")
    raw = bytearray(path.read_bytes())
    i = raw.find(bytes(np.arange(10, dtype=np.uint8)))
    raw[i + 3] ^= 0xFF  # flip stored bytes without breaking the zip structure
    path.write_bytes(bytes(raw))
    with pytest.raises(TableCacheError, match="checksum|unreadable"):
        read_table(path, "key-1")
    path.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(TableCacheError, match="unreadable or truncated"):
        read_table(path, "key-1")


@pytest.mark.parametrize("order", ["C", "F"])
def test_read_table_maps_the_values_from_the_file_and_verifies_them(tmp_path, order):
    rng = np.random.default_rng(1)
    values = np.asarray(rng.standard_normal((3, 4, 3, 5, 2)), np.float16, order=order)
    arrays = {"values": values, "scale": np.asarray(0.25, np.float32), "rir_mask": np.eye(3, dtype=bool)}
    path = tmp_path / "x.npz"
    got = store_table(path, "k", arrays)
    assert isinstance(got["values"], np.memmap) and not got["values"].flags.writeable
    assert not isinstance(got["rir_mask"], np.memmap)  # only the values are mapped
    np.testing.assert_array_equal(got["values"], values)
    assert got["values"].dtype == np.float16 and got["values"].shape == values.shape
    eager = read_checked_npz(path, TableCacheError)  # nothing mapped: the same arrays
    assert sorted(k for k in eager if not k.startswith("meta.")) == sorted(got)
    assert all(np.array_equal(eager[k], got[k]) for k in got)
    # A flipped byte inside the mapped values still fails the checksum.
    raw = bytearray(path.read_bytes())
    i = raw.find(values.tobytes(order="A"))
    assert i > 0
    raw[i + 7] ^= 0x40
    path.write_bytes(bytes(raw))
    with pytest.raises(TableCacheError, match="checksum"):
        read_table(path, "k")


def test_a_compressed_or_cut_member_cannot_be_mapped(tmp_path):
    path = tmp_path / "c.npz"
    np.savez_compressed(path, values=np.zeros(100, np.uint8))
    with pytest.raises(TableCacheError, match="unreadable.*compressed"):
        read_checked_npz(path, TableCacheError, "table cache file", mmap=("values",))
    # A file cut inside the values (the zip directory at its end is lost with them).
    path = tmp_path / "cut.npz"
    write_table(path, "k", {"values": np.arange(4096, dtype=np.uint8), "scale": np.asarray(1.0, np.float32)})
    raw = path.read_bytes()
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("values.npy")
    short = raw[:info.header_offset + 200]  # local header, .npy header and a little data
    path.write_bytes(short)
    with pytest.raises(TableCacheError, match="unreadable or truncated"):
        read_table(path, "k")


def test_one_sound_stays_a_view_of_its_entry_and_several_are_stacked():
    a = {"values": np.arange(24, dtype=np.uint8).reshape(2, 1, 2, 3, 2), "scale": np.asarray(2.0, np.float32)}
    b = {"values": a["values"] + 1, "scale": np.asarray(3.0, np.float32)}
    one = SceneTable.of_sounds([a])
    assert one.values.shape == (1,) + a["values"].shape and np.shares_memory(one.values, a["values"])
    both = SceneTable.of_sounds([a, b])
    np.testing.assert_array_equal(both.values, np.stack([a["values"], b["values"]]))
    np.testing.assert_array_equal(both.scale, [2.0, 3.0])
    assert both.num_nodes == 2
