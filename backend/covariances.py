"""Packed covariances (the wire's 3 and 6 values per joint) to and from full matrices, batched over any
leading axes."""
import numpy as np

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
    which come back as they are (most triangulated and predicted covariances: spares a batched eigh)."""
    sym = 0.5 * (full + np.swapaxes(full, -1, -2))
    s = sym - minimum * np.eye(sym.shape[-1])
    if sym.shape[-1] == 2:
        above = (s[..., 0, 0] > 0) & (s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] ** 2 > 0)
    elif sym.shape[-1] == 3:
        minor = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] ** 2
        det = (s[..., 0, 0] * (s[..., 1, 1] * s[..., 2, 2] - s[..., 1, 2] ** 2)
               - s[..., 0, 1] * (s[..., 0, 1] * s[..., 2, 2] - s[..., 1, 2] * s[..., 0, 2])
               + s[..., 0, 2] * (s[..., 0, 1] * s[..., 1, 2] - s[..., 1, 1] * s[..., 0, 2]))
        above = (s[..., 0, 0] > 0) & (minor > 0) & (det > 0)
    else:
        above = np.zeros(sym.shape[:-2], dtype=bool)
    if above.all():
        return sym
    values, vectors = np.linalg.eigh(sym[~above])
    sym[~above] = np.einsum("...ik,...k,...jk->...ij", vectors, np.maximum(values, minimum), vectors)
    return sym
