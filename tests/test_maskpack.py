import numpy as np

from pipeline.preprocess.maskpack import pack, span, unpack


def test_roundtrip_random_and_empty():
    rng = np.random.default_rng(0)
    m = np.zeros((5, 17, 23), bool)
    m[0, 3:9, 4:20] = rng.random((6, 16)) > 0.3
    m[2] = rng.random((17, 23)) > 0.5
    m[3, 16, 22] = True  # a single corner pixel
    bits, off, crops = pack(m)  # m[1] and m[4] are empty
    assert crops[1].tolist() == [0, 0, 0, 0] and crops[3].tolist() == [16, 22, 1, 1]
    np.testing.assert_array_equal(unpack(bits, off, crops, (17, 23)), m)
    np.testing.assert_array_equal(unpack(bits, off[2:3], crops[2:3], (17, 23))[0], m[2])
    assert pack(np.zeros((0, 4, 4), bool))[0].shape == (0,)


def test_span_is_the_slice_of_bits_a_subset_needs():
    rng = np.random.default_rng(1)
    m = rng.random((6, 10, 12)) > 0.5  # bool [6, 10, 12]
    m[4] = False
    bits, off, crops = pack(m)
    lo, hi = span(off[2:5], crops[2:5])
    assert (lo, hi) == (off[2], off[5]) and span(off[:0], crops[:0]) == (0, 0)
    np.testing.assert_array_equal(unpack(bits[lo:hi], off[2:5] - lo, crops[2:5], (10, 12)), m[2:5])
