"""Pure numeric kernels of calibration: batched rotations, projection, rigid transforms, sparsity."""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation

from streamcap.cameras.camera import distort_normalized


def rotation_matrices(rvecs: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors -> (..., 3, 3) matrices (Rodrigues), stable near zero."""
    r = np.asarray(rvecs, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1)[..., None, None]
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -r[..., 2], r[..., 1], -r[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = r[..., 2], -r[..., 1], r[..., 0]
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24, (1 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def rotation_vectors(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors."""
    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (degrees) of Ra Rb^T, batched."""
    c = (np.trace(np.asarray(Ra) @ np.swapaxes(Rb, -1, -2), axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def project(Xc: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Camera-frame points (M, 3), per-point intrinsics (M, 9) = fx, fy, cx, cy, k1, k2, p1, p2, k3 -> (M, 2) px."""
    z = Xc[:, 2:3]
    xn = Xc[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)
    xd = distort_normalized(xn, intrinsics[:, [4, 5, 6, 7, 8]])
    return xd * intrinsics[:, 0:2] + intrinsics[:, 2:4]


def compose(R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R1, t1) ∘ (R2, t2): x -> R1 (R2 x + t2) + t1."""
    return R1 @ R2, R1 @ t2 + t1


def invert(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return R.T, -R.T @ t


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: s, R, t minimising |s R src + t - dst|² over (N, 3) point pairs."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def block_sparsity(num_params: int, blocks: list[tuple[np.ndarray, np.ndarray]], num_rows: int) -> csr_matrix:
    """Jacobian sparsity: blocks of (rows (R,), columns (C,)) -> every row there depends on those columns.

    Each block lists, per observation, the residual rows and parameter columns it couples: rows
    (M, r) and columns (M, c) arrays give the M x r x c nonzeros."""
    ri, ci = [], []
    for rows, cols in blocks:
        rows, cols = np.atleast_2d(rows), np.atleast_2d(cols)
        ri.append(np.repeat(rows, cols.shape[1], axis=1).ravel())
        ci.append(np.tile(cols, (1, rows.shape[1])).ravel())
    r, c = np.concatenate(ri), np.concatenate(ci)
    return csr_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(num_rows, num_params))
