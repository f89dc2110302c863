"""The codecs of ``fl.compression`` (pure numpy): each decodes within its stated bound, stochastic rounding is
unbiased and seeded, the byte count is exact, compact and known from the shape, and specs parse or fail naming
the option. Every random draw has a fixed seed, and each statistical tolerance is derived from the codec's
own variance bound (6 standard deviations of a mean over the seeds), so no test can flake."""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from fedrsu.fl.compression import parse_chain
from fedrsu.fl.compression.codec import VALUES, Encoded
from fedrsu.fl.compression.int8 import Int8
from fedrsu.fl.compression.qsgd import Qsgd
from fedrsu.fl.compression.topk import TopK

OPTION = "fl.compression.upload"
SPECS = ["none", "fp16", "bf16", "int8", "int8:tensor", "int8:channel", "topk:0.1", "topk:3", "topk:1.0",
         "topk:0.1+int8", "topk:0.1+int8:channel", "topk:0.01+bf16", "topk:0.1+qsgd:16", "qsgd", "qsgd:16",
         "qsgd:300", "qsgd:4:64"]
SHAPES = [(), (0,), (1,), (7,), (0, 3), (3, 0), (4, 5), (16, 3, 3, 3), (300,), (70000,)]
SEEDS = 400
SIGMAS = 6.0


def chain(spec: str):
    return parse_chain(spec, OPTION)


def normal(shape, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


def arrays(enc: Encoded) -> list[np.ndarray]:
    """Every array an encoding holds, nested parts included."""
    out = []
    for part in enc.parts.values():
        out.extend(arrays(part) if isinstance(part, Encoded) else [part])
    return out


# --- exact, compact byte counts ---------------------------------------------------------------------------

@pytest.mark.parametrize("spec", SPECS)
def test_nbytes_for_is_the_encoded_size_for_every_shape(spec):
    c = chain(spec)
    for shape in SHAPES:
        for seed in (0, 1):
            x = normal(shape, seed) * (10.0 ** seed)
            enc = c.encode(x, np.random.default_rng(seed))
            assert enc.nbytes == c.nbytes_for(shape), (spec, shape)
            out = c.decode(enc)
            assert out.shape == shape and out.dtype == np.float32, (spec, shape)


def test_encoded_arrays_have_the_compact_dtypes():
    rng = np.random.default_rng(0)
    x = normal((64, 9))
    enc = Int8().encode(x, rng)
    assert enc.parts[VALUES].dtype == np.int8 and enc.parts["scale"].dtype == np.float32
    assert enc.parts["scale"].shape == (1,) and enc.nbytes == 64 * 9 + 4
    enc = Int8("channel").encode(x, rng)
    assert enc.parts["scale"].shape == (64,) and enc.nbytes == 64 * 9 + 4 * 64
    assert Int8("channel").encode(normal(9), rng).parts["scale"].shape == (1,)  # a bias keeps one scale

    sparse = TopK(count=5)
    for size, dtype in ((200, np.uint8), (256, np.uint8), (257, np.uint16), (70000, np.uint32)):
        enc = sparse.encode(normal(size), rng)
        assert enc.parts["indices"].dtype == dtype and enc.parts[VALUES].dtype == np.float32
        assert "bitmap" not in enc.parts
    dense = TopK(fraction=0.5).encode(normal(1000), rng)  # 125 bitmap bytes beat 500 uint16 indices
    assert set(dense.parts) == {"bitmap", VALUES} and dense.parts["bitmap"].dtype == np.uint8
    assert dense.nbytes == 125 + 4 * 500

    enc = Qsgd(16).encode(normal(1001), rng)
    assert enc.parts["levels"].dtype == np.uint8 and enc.parts["signs"].dtype == np.uint8
    assert enc.parts["signs"].size == 126 and enc.parts["norm"].dtype == np.float32
    assert Qsgd(300).encode(normal(10), rng).parts["levels"].dtype == np.uint16
    assert Qsgd(16, 512).encode(normal(1025), rng).parts["norm"].shape == (3,)


def test_topk_then_int8_cuts_bytes_at_least_8x():
    c = chain("topk:0.1+int8")
    x = normal(100_000)
    enc = c.encode(x, np.random.default_rng(0))
    assert 4 * x.size / enc.nbytes >= 8
    inner = enc.parts[VALUES]
    assert isinstance(inner, Encoded) and inner.parts[VALUES].dtype == np.int8  # the kept values really are int8
    assert all(a.dtype.itemsize == 1 for a in arrays(enc) if a is not inner.parts["scale"])


@pytest.mark.parametrize("spec", ["int8", "topk:0.1+int8", "qsgd:16", "bf16"])
def test_a_pickled_encoding_is_its_compact_payload(spec):
    """What Ray (pickle protocol 5) moves for an encoding is its arrays plus a little framing, not float32."""
    x = normal(100_000)
    enc = chain(spec).encode(x, np.random.default_rng(0))
    size = len(pickle.dumps(enc, protocol=5))
    assert enc.nbytes <= size < enc.nbytes + 2048
    assert np.array_equal(chain(spec).decode(pickle.loads(pickle.dumps(enc, protocol=5))), chain(spec).decode(enc))


def test_topk_then_int8_quantises_only_the_kept_values():
    x = normal(5000)
    c = chain("topk:0.1+int8")
    enc = c.encode(x, np.random.default_rng(0))
    out, alone = c.decode(enc), TopK(fraction=0.1).decode(TopK(fraction=0.1).encode(x, np.random.default_rng(0)))
    kept = alone != 0
    assert np.all(out[~kept] == 0)  # nothing outside the kept positions (a kept value may round to 0)
    assert np.all(np.abs(out[kept] - x[kept]) < enc.parts[VALUES].parts["scale"][0])  # int8's bound on them


# --- error bounds ----------------------------------------------------------------------------------------

def test_half_floats_relative_error():
    x = normal(10_000) * 100
    x[np.abs(x) < 1e-3] = 1.0  # the normal range of both formats
    rng = np.random.default_rng(0)
    for spec, bound in (("fp16", 2.0 ** -11), ("bf16", 2.0 ** -8)):
        c = chain(spec)
        assert np.all(np.abs(c.decode(c.encode(x, rng)) - x) <= bound * np.abs(x)), spec
    with pytest.raises(ValueError, match="fp16 would overflow"):
        chain("fp16").encode(np.float32([1e5]), rng)


@pytest.mark.parametrize("granularity", ["tensor", "channel"])
def test_int8_error_below_one_scale(granularity):
    x = normal((32, 50)) * np.logspace(-3, 1, 32, dtype=np.float32)[:, None]  # rows of very different ranges
    codec = Int8(granularity)
    enc = codec.encode(x, np.random.default_rng(0))
    scale = enc.parts["scale"][:, None] if granularity == "channel" else enc.parts["scale"][0]
    err = np.abs(codec.decode(enc) - x)
    assert np.all(err < scale)
    assert np.all(np.abs(enc.parts[VALUES]) <= 127) and np.abs(enc.parts[VALUES]).max() == 127


def test_int8_per_channel_is_finer_on_small_rows():
    x = normal((32, 50)) * np.logspace(-3, 1, 32, dtype=np.float32)[:, None]
    rng = np.random.default_rng(0)
    small = slice(0, 8)  # rows 1000x smaller than the largest: one tensor scale rounds them to 0 or +-1
    per_tensor = np.abs(Int8().decode(Int8().encode(x, rng)) - x)[small].mean()
    per_channel = np.abs(Int8("channel").decode(Int8("channel").encode(x, rng)) - x)[small].mean()
    assert per_channel < per_tensor / 50


def test_topk_keeps_the_largest_exactly_and_contracts():
    x = normal(1000)
    for codec in (TopK(fraction=0.1), TopK(count=37)):
        out = codec.decode(codec.encode(x, np.random.default_rng(0)))
        kept = out != 0
        k = codec.kept(x.size)
        assert kept.sum() == k
        assert np.array_equal(out[kept], x[kept])
        assert np.abs(x[~kept]).max() <= np.abs(x[kept]).min()
        assert np.sum((x - out) ** 2) <= (1 - k / x.size) * np.sum(x ** 2)  # Stich et al. 2018, the k-contraction
    assert TopK(count=10**6).kept(1000) == 1000 and TopK(fraction=1e-9).kept(1000) == 1
    assert np.array_equal(TopK(fraction=1.0).decode(TopK(fraction=1.0).encode(x, np.random.default_rng(0))), x)


@pytest.mark.parametrize("codec", [Qsgd(16), Qsgd(2), Qsgd(16, 64)], ids=lambda c: c.name)
def test_qsgd_error_below_one_level(codec):
    x = normal(1000)
    enc = codec.encode(x, np.random.default_rng(0))
    width = codec.bucket or x.size
    norm = np.repeat(enc.parts["norm"], width)[: x.size]
    assert np.all(np.abs(codec.decode(enc) - x) < norm / codec.levels)
    signs = np.sign(codec.decode(enc))
    assert np.all((signs == 0) | (signs == np.sign(x)))


def test_qsgd_variance_within_the_papers_bound():
    """Alistarh et al. 2017, Lemma 3.1: E||Q(x) - x||^2 <= min(d/s^2, sqrt(d)/s) ||x||^2 (per bucket)."""
    x, s = normal(4096), 4
    for codec, d in ((Qsgd(s), 4096), (Qsgd(s, 64), 64)):
        errs = np.array([np.sum((codec.decode(codec.encode(x, np.random.default_rng(seed))) - x) ** 2)
                         for seed in range(SEEDS)])
        # the bound holds for the expectation; the mean of 400 draws is within 6 of its standard deviations
        # (each draw's error is at most d/s^2 ||x||^2 per bucket, coordinate by coordinate (norm/s)^2)
        slack = SIGMAS * errs.std() / math.sqrt(SEEDS)
        assert errs.mean() <= min(d / s**2, math.sqrt(d) / s) * np.sum(x ** 2) + slack, codec.name


# --- stochastic rounding: unbiased and seeded -------------------------------------------------------------

def off_grid(unit: float, n: int = 2000) -> np.ndarray:
    """Values 0.3 of a rounding step off the grid (a nearest or floor rounding is 0.3 steps off on average,
    far beyond the tolerance), with one value at the peak so that the step is ``unit``."""
    grid = np.random.default_rng(1).integers(-120, 120, n).astype(np.float64)
    x = (grid + 0.3) * unit
    x[0] = 127 * unit
    return x.astype(np.float32)


def mean_decoding(codec, x: np.ndarray) -> np.ndarray:
    return np.mean([codec.decode(codec.encode(x, np.random.default_rng(seed))) for seed in range(SEEDS)], axis=0)


def test_int8_rounding_is_unbiased_over_seeds():
    unit = 0.01
    x = off_grid(unit)
    # per coordinate Var <= scale^2 / 4, so the mean of SEEDS draws has a standard deviation <= scale / (2 sqrt(SEEDS))
    tolerance = SIGMAS * unit / (2 * math.sqrt(SEEDS))
    assert tolerance < 0.3 * unit  # below the bias of a nearest (0.3 steps) or floor rounding
    for codec in (Int8(), Int8("channel")):
        assert np.all(np.abs(mean_decoding(codec, x) - x) <= tolerance), codec.name
    once = Int8().decode(Int8().encode(x, np.random.default_rng(0)))
    assert np.mean(np.abs(once - x) > tolerance) > 0.5  # one draw is off: the mean is what converges


def test_qsgd_rounding_is_unbiased_over_seeds():
    x = normal(2000)
    for codec in (Qsgd(16), Qsgd(4, 100)):
        width = codec.bucket or x.size
        norms = [np.linalg.norm(x[i:i + width]) for i in range(0, x.size, width)]
        step = np.repeat(norms, width)[: x.size] / codec.levels  # Var <= step^2 / 4 per coordinate
        tolerance = SIGMAS * step / (2 * math.sqrt(SEEDS))
        assert np.all(np.abs(mean_decoding(codec, x) - x) <= tolerance), codec.name


@pytest.mark.parametrize("spec", ["int8", "int8:channel", "qsgd:16", "topk:0.1+int8"])
def test_same_seed_same_rounding_other_seed_another(spec):
    c, x = chain(spec), normal((20, 50))
    first = c.decode(c.encode(x, np.random.default_rng(7)))
    assert np.array_equal(first, c.decode(c.encode(x, np.random.default_rng(7))))
    assert not np.array_equal(first, c.decode(c.encode(x, np.random.default_rng(8))))


def test_zero_tensor_sends_zeros():
    for spec in SPECS:
        c = chain(spec)
        assert np.array_equal(c.decode(c.encode(np.zeros((3, 4), np.float32), np.random.default_rng(0))),
                              np.zeros((3, 4))), spec


def test_scalar_and_empty_tensors_round_trip():
    for spec in ("fp16", "bf16", "int8", "int8:channel", "topk:0.1", "qsgd:16", "topk:0.5+int8"):
        c = chain(spec)
        out = c.decode(c.encode(np.float32(2.5), np.random.default_rng(0)))
        assert out.shape == () and abs(float(out) - 2.5) < 1e-2, spec  # alone, 2.5 is its own scale and norm
        assert c.decode(c.encode(np.zeros((0, 3), np.float32), np.random.default_rng(0))).shape == (0, 3)


# --- refusals --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("spec", [s for s in SPECS if s != "none"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_is_refused_naming_the_codec(spec, bad):
    x = normal(50)
    x[3] = bad
    c = chain(spec)
    with pytest.raises(ValueError, match=f"codec '{c.codecs[0].name}' got 1 non-finite value"):
        c.encode(x, np.random.default_rng(0))


def test_float64_beyond_float32_is_refused():
    with pytest.raises(ValueError, match="codec 'int8' got 1 non-finite"):
        chain("int8").encode(np.array([1.0, 1e300]), np.random.default_rng(0))


@pytest.mark.parametrize("spec, message", [
    ("gzip", "unknown codec 'gzip' in 'gzip' (known: bf16, fp16, int8, qsgd, topk, none)"),
    ("topk", "codec 'topk' needs a fraction or a count"),
    ("topk:1.5", "topk fraction must be in (0, 1] or a count >= 1 (topk:0.1, topk:1000), got '1.5'"),
    ("topk:0", "topk fraction must be in (0, 1] or a count >= 1 (topk:0.1, topk:1000), got '0'"),
    ("topk:0.0", "got '0.0'"),
    ("topk:-3", "got '-3'"),
    ("topk:nan", "got 'nan'"),
    ("topk:ten", "got 'ten'"),
    ("int8:row", "int8 scale must be one of tensor, channel (int8:tensor, int8:channel), got 'row'"),
    ("qsgd:0", "qsgd levels must be a whole number in [1, 65535], got '0'"),
    ("qsgd:1.5", "qsgd levels must be a whole number in [1, 65535], got '1.5'"),
    ("qsgd:70000", "got '70000'"),
    ("qsgd:16:0", "qsgd bucket must be a whole number in [1, 2147483647], got '0'"),
    ("qsgd:16:", "qsgd bucket must be a whole number >= 1 (qsgd:16:512), got '16:'"),
    ("bf16:2", "codec 'bf16' takes no argument (got 'bf16:2')"),
    ("int8+topk:0.1", "in 'int8+topk:0.1', 'int8' leaves no float32 values for 'topk:0.1' to encode"),
    ("qsgd+int8", "'qsgd:16' leaves no float32 values for 'int8'"),
    ("topk:0.1+", "unknown codec ''"),
])
def test_bad_specs_name_the_option(spec, message):
    with pytest.raises(ValueError) as err:
        parse_chain(spec, OPTION)
    assert str(err.value).startswith(f"{OPTION}: ") and message in str(err.value)


def test_spec_names_round_trip():
    for spec in ("int8", "int8:channel", "topk:0.1", "topk:1000", "qsgd:16", "qsgd:16:512", "topk:0.01+int8"):
        assert chain(spec).name == spec
    assert chain("qsgd").name == "qsgd:16" and chain("int8:tensor").name == "int8" and chain("none").name == "none"
