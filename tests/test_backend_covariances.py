"""Packed covariances and the eigenvalue floor (a compiled kernel) against numpy's eigh."""
import numpy as np
import pytest
from edgepose.backend import covariances


@pytest.mark.parametrize("n", [2, 3, 4])
def test_floor_eigenvalues_agrees_with_eigh(n):
    rs = np.random.RandomState(n)
    factors = rs.randn(200, n, n) * 0.01
    full = factors @ np.swapaxes(factors, -1, -2)
    full[::3] += 0.1 * np.eye(n)                      # a third already above the floor
    full[1::3, 0, 1] += 1e-3                          # and some not quite symmetric
    got = covariances.floor_eigenvalues(full.reshape(10, 20, n, n), 1e-4).reshape(full.shape)
    values, vectors = np.linalg.eigh(0.5 * (full + np.swapaxes(full, -1, -2)))
    expected = np.einsum("...ik,...k,...jk->...ij", vectors, np.maximum(values, 1e-4), vectors)
    assert np.abs(got - expected).max() < 1e-15
    assert np.linalg.eigvalsh(got).min() > 1e-4 * (1 - 1e-9)


def test_pack_and_unpack_are_inverse():
    rs = np.random.RandomState(0)
    for values in (3, 6):
        packed = rs.randn(4, 5, values)
        assert np.array_equal(covariances.pack(covariances.unpack(packed)), packed)
    with pytest.raises(ValueError, match="expected 3"):
        covariances.unpack(np.zeros(4))
    with pytest.raises(ValueError, match=r"expected \(..., n, n\)"):
        covariances.floor_eigenvalues(np.zeros((2, 3)), 1.0)
