"""Packed covariances (the wire's 3 and 6 values per joint) to and from full matrices, batched over any
leading axes."""
import numpy as np

from .jit import kernel

# Upper-triangle order of the conventions: 2D (xx, xy, yy), 3D (xx, xy, xz, yy, yz, zz).
_TRIU = {2: np.triu_indices(2), 3: np.triu_indices(3)}
_PACKED = {3: 2, 6: 3}


def unpack(packed: np.ndarray) -> np.ndarray:
    """(..., 3) or (..., 6) packed covariances -> (..., 2, 2) or (..., 3, 3) symmetric matrices."""
    packed = np.asarray(packed, dtype=np.float64)
    n = _PACKED.get(packed.shape[-1])
    if n is None:
        raise ValueError(f"packed covariance has {packed.shape[-1]} values: expected 3 (2D) or 6 (3D)")
    rows, cols = _TRIU[n]
    full = np.zeros(packed.shape[:-1] + (n, n))
    full[..., rows, cols] = packed
    full[..., cols, rows] = packed
    return full


def pack(full: np.ndarray) -> np.ndarray:
    """(..., 2, 2) or (..., 3, 3) matrices -> packed upper triangles (symmetrised first)."""
    full = np.asarray(full, dtype=np.float64)
    n = full.shape[-1]
    if n not in _TRIU or full.shape[-2] != n:
        raise ValueError(f"covariance matrices have shape {full.shape}: expected (..., 2, 2) or (..., 3, 3)")
    rows, cols = _TRIU[n]
    return 0.5 * (full[..., rows, cols] + full[..., cols, rows])


def floor_eigenvalues(full: np.ndarray, minimum: float) -> np.ndarray:
    """Symmetric matrices with every eigenvalue raised to at least `minimum` (positive definite).

    Only the matrices that need it are decomposed: for 2x2 and 3x3 ones Sylvester's criterion on
    S - minimum I (leading minors > 0) picks out those whose eigenvalues are all above the floor already,
    which come back as they are (most triangulated and predicted covariances: spares the eigh)."""
    full = np.asarray(full, dtype=np.float64)
    n = full.shape[-1]
    if full.ndim < 2 or full.shape[-2] != n:
        raise ValueError(f"covariance matrices have shape {full.shape}: expected (..., n, n)")
    out = np.empty(full.shape)
    _floor_all(np.ascontiguousarray(full).reshape(-1, n, n), float(minimum), out.reshape(-1, n, n))
    return out


@kernel
def _floor_all(full, minimum, out):
    """floor_matrix over a stack (N, n, n), into out."""
    for i in range(full.shape[0]):
        floor_matrix(full[i], minimum, out[i])


@kernel
def floor_matrix(full, minimum, out):
    """One matrix (n, n), symmetrised, eigenvalues floored at `minimum`, into out: the loop body of
    ``floor_eigenvalues``, for the other kernels (the skeleton model's and the prediction's set-up)."""
    n = full.shape[0]
    for i in range(n):
        for k in range(n):
            out[i, k] = 0.5 * (full[i, k] + full[k, i])
    if n == 2:
        a, b, d = out[0, 0] - minimum, out[0, 1], out[1, 1] - minimum
        if a > 0 and a * d - b * b > 0:
            return
    elif n == 3:
        a, b, c = out[0, 0] - minimum, out[0, 1], out[0, 2]
        d, e, f = out[1, 1] - minimum, out[1, 2], out[2, 2] - minimum
        det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
        if a > 0 and a * d - b * b > 0 and det > 0:
            return
    values, vectors = np.linalg.eigh(out)
    for i in range(n):
        for k in range(n):
            total = 0.0
            for m in range(n):
                total += vectors[i, m] * max(values[m], minimum) * vectors[k, m]
            out[i, k] = total


@kernel
def unpack3(packed, out):
    """Packed 3D covariance (6,) -> the symmetric matrix (3, 3), into out (``covariances.unpack``)."""
    out[0, 0], out[0, 1], out[0, 2] = packed[0], packed[1], packed[2]
    out[1, 0], out[1, 1], out[1, 2] = packed[1], packed[3], packed[4]
    out[2, 0], out[2, 1], out[2, 2] = packed[2], packed[4], packed[5]


@kernel
def inverse3(m, out):
    """Inverse of the symmetric positive definite 3x3 m (floored covariances: well conditioned) by its
    adjugate, into out; numpy's LAPACK call costs more than the arithmetic at this size."""
    a, b, c, d, e, f = m[0, 0], m[0, 1], m[0, 2], m[1, 1], m[1, 2], m[2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    inv_det = 1.0 / (a * A + b * B + c * C)
    out[0, 0], out[0, 1], out[0, 2] = A * inv_det, B * inv_det, C * inv_det
    out[1, 0], out[1, 1], out[1, 2] = B * inv_det, (a * f - c * c) * inv_det, (b * c - a * e) * inv_det
    out[2, 0], out[2, 1], out[2, 2] = C * inv_det, (b * c - a * e) * inv_det, (a * d - b * b) * inv_det
