"""bitpack.write_fields / read_fields against a plain bit-string reference: random widths, offsets, layouts."""
import numpy as np
import pytest
from edgepose.proto import bitpack


def reference_stream(codes, widths, ends, words):
    """The stream bit by bit, as text: each code in binary, `width` digits, ending at its `end`."""
    bits = ["0"] * (32 * words)
    for code, width, end in zip(codes, widths, ends):
        bits[end - width:end] = format(int(code), "0%db" % width)
    return int("".join(bits), 2).to_bytes(4 * words, "big")


@pytest.mark.parametrize("seed", range(20))
def test_write_then_read_random_fields(seed):
    rng = np.random.RandomState(seed)
    widths = rng.randint(1, 26, rng.randint(1, 300))
    gaps = rng.randint(0, 3, len(widths)) * (seed % 2)          # packed tight, or with zero gaps between fields
    ends = np.cumsum(widths + gaps)
    codes = np.array([rng.randint(0, 2 ** int(w)) for w in widths])
    words = (int(ends[-1]) + 31) // 32 + seed % 3                 # trailing zero words are allowed
    stream = bitpack.write_fields(codes.astype(np.float64), ends, words)
    assert stream == reference_stream(codes, widths, ends, words)
    starts = (ends - widths).astype(np.uint32)
    back = bitpack.read_fields(stream, starts, widths.astype(np.uint32))
    assert back.dtype == np.uint32 and np.array_equal(back, codes)


def test_read_fields_keeps_shape_and_reads_at_the_very_end():
    data = bytes([0b10110000, 0xFF, 0x00, 0x01])
    starts = np.array([[0, 1], [24, 31]], dtype=np.uint32)
    widths = np.array([[3, 2], [8, 1]], dtype=np.uint32)
    assert bitpack.read_fields(data, starts, widths).tolist() == [[0b101, 0b01], [1, 1]]
