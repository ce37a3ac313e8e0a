"""The one pixel -> model input table, against the TFLite quantisation formula in exact arithmetic."""
from fractions import Fraction

import numpy as np
import pytest
from edgepose.device import crops, runtime
from edgepose.device.pixel_table import Quantisation, pixel_table, round_half_away


def _tflite_reference(pixel_range, quant):
    """q = round(real / scale) + zero_point, halves away from zero, clipped to the dtype: exact rationals."""
    low, high = Fraction(pixel_range[0]), Fraction(pixel_range[1])
    info = np.iinfo(quant.dtype)
    out = []
    for v in range(256):
        x = (low + (high - low) * v / 255) / Fraction(quant.scale)
        magnitude = int(abs(x) + Fraction(1, 2))  # floor(|x| + 1/2)
        q = (magnitude if x >= 0 else -magnitude) + quant.zero_point
        out.append(min(max(q, info.min), info.max))
    return out


# Scales as models store them (float32), ranges as model specs give them; 2 / 255 on [-1, 1] puts every
# second pixel next to a tie, where float32 and float64 arithmetic used to disagree.
CASES = [((0.0, 1.0), Quantisation(float(np.float32(1 / 255)), 0, np.uint8)),
         ((-1.0, 1.0), Quantisation(float(np.float32(2 / 255)), 128, np.uint8)),
         ((0.0, 1.0), Quantisation(float(np.float32(1 / 255)), -128, np.int8)),
         ((-1.0, 1.0), Quantisation(float(np.float32(2 / 255)), 0, np.int8)),
         ((0.0, 255.0), Quantisation(1.0, 0, np.uint8)),
         ((-128.0, 127.0), Quantisation(1.0, 0, np.int8)),
         ((0.0, 1.0), Quantisation(float(np.float32(0.003921568859368563)), -128, np.int8)),
         ((-1.0, 1.0), Quantisation(float(np.float32(0.0078125)), -1, np.int8))]


@pytest.mark.parametrize("pixel_range, quant", CASES)
def test_table_is_the_tflite_formula(pixel_range, quant):
    table = pixel_table(pixel_range, quant)
    assert table.dtype == quant.dtype and table.shape == (256,)
    assert table.tolist() == _tflite_reference(pixel_range, quant)


def test_halves_round_away_from_zero_and_float_inputs_get_reals():
    np.testing.assert_array_equal(round_half_away(np.array([-2.5, -1.5, -0.5, 0.5, 1.5, 2.5, 2.4999])),
                                  [-3, -2, -1, 1, 2, 3, 2])
    table = pixel_table((-1.0, 1.0))
    assert table.dtype == np.float32 and table[0] == -1.0 and table[255] == 1.0
    np.testing.assert_allclose(table, -1.0 + 2.0 * np.arange(256) / 255.0, rtol=0, atol=1e-7)


@pytest.mark.parametrize("dtype", [np.int8, np.uint8])
def test_the_crop_warp_and_the_interpreter_wrapper_use_the_one_table(tmp_path, dtype):
    import helpers_device_tflite as helpers
    path = helpers.write(tmp_path, "heat.tflite", helpers.quantised_heatmap_model((8, 6), dtype=dtype))
    model = runtime.open_model(runtime.ModelFiles(path), "cpu")
    info = model.input
    quant = Quantisation(info.scale, info.zero_point, info.dtype.type)
    for pixel_range in ((0.0, 1.0), (-1.0, 1.0)):
        expected = pixel_table(pixel_range, quant)
        assert expected.tolist() == _tflite_reference(pixel_range, quant)
        np.testing.assert_array_equal(model.pixel_table(pixel_range), expected)
        row = np.arange(256, dtype=np.uint8)
        image = np.repeat(np.repeat(row[None, :, None], 4, axis=0), 3, axis=2)
        tensor, _ = crops.preprocess(image, np.array([-0.5, -0.5, 255.5, 3.5]), (4, 256), quant=quant,
                                     pixel_range=pixel_range)
        np.testing.assert_array_equal(tensor[0, 1, :, 0], expected)   # the identity too: the pixels kept
