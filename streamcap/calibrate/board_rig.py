"""A rig from board views: per-camera intrinsics, initial extrinsics from co-visible frames, one
global bundle adjustment over all cameras and board poses, and the world frame from the board on
the floor.

Every function here is pure over its inputs (board views as arrays); reading images is in
streamcap.calibrate.media and the command line in streamcap.cli.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import block_diag, csr_matrix
from scipy.sparse.linalg import LinearOperator

from streamcap.calibrate.board import BoardSpec, BoardView
from streamcap.calibrate.kernels import (
    compose,
    invert,
    project,
    rotation_angle_deg,
    rotation_matrices,
    rotation_vectors,
)
from streamcap.cameras.calibration import CalibrationError
from streamcap.cameras.camera import Camera, Rig

MIN_INTRINSIC_VIEWS = 4
MAX_INTRINSIC_VIEWS = 40
# a view whose own board pose reprojects worse than this (px) does not fit the board spec
MAX_VIEW_RMS_PX = 4.0
MAX_EVALUATIONS = 100
ROUND_EVALUATIONS = 10
# board -> world for a board lying face up on the floor: the board's z points into the floor
BOARD_TO_FLOOR = np.diag([1.0, -1.0, -1.0])


@dataclass
class CameraReport:
    """Per camera: frames read, board views detected, views used in the bundle adjustment, frames
    it shares with another camera, RMS reprojection error (px, 2D) of the intrinsics-only fit and
    of the final bundle adjustment."""

    frames_read: int = 0
    views_detected: int = 0
    views_used: int = 0
    shared_frames: int = 0
    intrinsics_rms_px: float = float("nan")
    rms_px: float = float("nan")


@dataclass
class BoardCalibration:
    """rig (world frame: the floor board, Z up, metres); cameras: per-camera report; board_poses:
    {frame: (R, t)} board -> world; floor_frame; rms_px over all corners; iterations: solver stats."""

    rig: Rig
    cameras: dict[str, CameraReport]
    board_poses: dict[int, tuple[np.ndarray, np.ndarray]]
    floor_frame: int | None
    rms_px: float
    solver: dict = field(default_factory=dict)


def _spread(items: list, n: int) -> list:
    if len(items) <= n:
        return items
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


def _spans_plane(spec: BoardSpec, ids: np.ndarray) -> bool:
    """The corners are not all on one board row or column (a pose needs a 2D spread)."""
    cols = spec.inner_corners[0]
    return len(np.unique(ids % cols)) >= 2 and len(np.unique(ids // cols)) >= 2


def calibrate_intrinsics(spec: BoardSpec, views: list[BoardView], size: tuple[int, int], fix_k3: bool = True):
    """Board views of one camera -> (K, dist (5,), rms px). Uses at most MAX_INTRINSIC_VIEWS views spread over the take."""
    obj = spec.object_points()
    chosen = _spread(views, MAX_INTRINSIC_VIEWS)
    object_points = [obj[v.ids].astype(np.float32) for v in chosen]
    image_points = [v.corners.astype(np.float32).reshape(-1, 1, 2) for v in chosen]
    w, h = size
    K0 = np.array([[max(w, h), 0, w / 2], [0, max(w, h), h / 2], [0, 0, 1]], dtype=np.float64)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | (cv2.CALIB_FIX_K3 if fix_k3 else 0)
    rms, K, dist, _, _ = cv2.calibrateCamera(object_points, image_points, (w, h), K0, np.zeros(5), flags=flags)
    return K, dist.ravel()[:5], float(rms)


def board_pose(spec: BoardSpec, view: BoardView, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Board -> camera (R, t) of one view and its RMS reprojection error (px)."""
    obj = spec.object_points()[view.ids]
    ok, rvec, tvec = cv2.solvePnP(obj, view.corners, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return np.eye(3), np.zeros(3), float("inf")
    rvec, tvec = cv2.solvePnPRefineLM(obj, view.corners, K, dist, rvec, tvec)
    uv, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((uv.reshape(-1, 2) - view.corners) ** 2, axis=1))))
    return cv2.Rodrigues(rvec)[0], tvec.ravel(), rms


def _medoid_pose(candidates: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The candidate pose closest to all others (rotation degrees + translation centimetres): robust to flipped views."""
    if len(candidates) <= 2:
        return candidates[0]
    Rs = np.stack([c[0] for c in candidates])
    ts = np.stack([c[1] for c in candidates])
    cost = rotation_angle_deg(Rs[:, None], Rs[None]) + 100 * np.linalg.norm(ts[:, None] - ts[None], axis=-1)
    return candidates[int(np.argmin(cost.sum(1)))]


def calibrate_board_rig(
    spec: BoardSpec,
    views: dict[str, dict[int, BoardView]],
    sizes: dict[str, tuple[int, int]],
    frames_read: dict[str, int] | None = None,
    floor_frame: int | None = None,
    fix_k3: bool = True,
    refine_intrinsics: bool = True,
    diagnoses: dict[str, str] | None = None,
) -> BoardCalibration:
    """Board views per camera {camera: {frame: BoardView}} (frames aligned across cameras) -> BoardCalibration.

    Raises CalibrationError naming every camera that cannot be calibrated and why (no board, too
    few views, views that do not fit the spec, never seen together with the others), before
    anything is solved: there is no partial result. diagnoses: {camera: why its images hold no
    board} (BoardDetector.diagnose), added to the message of a camera without views.
    """
    names = list(views)
    if len(names) < 2:
        raise CalibrationError(f"calibrate: {len(names)} camera(s) given ({names}); a rig needs at least 2")
    reports = {c: CameraReport(frames_read=(frames_read or {}).get(c, 0), views_detected=len(views[c])) for c in names}
    problems = []
    for c in names:
        good = [v for v in views[c].values() if _spans_plane(spec, v.ids)]
        if not views[c]:
            why = (diagnoses or {}).get(c)
            problems.append(f"camera {c!r}: the board was never detected in {reports[c].frames_read} frames" + (f": {why}" if why else ""))
        elif len(good) < MIN_INTRINSIC_VIEWS:
            problems.append(f"camera {c!r}: only {len(good)} usable board views (>= 2 rows and columns of corners); "
                            f"intrinsics need at least {MIN_INTRINSIC_VIEWS}: show the board at several angles and image positions")
    if problems:
        raise CalibrationError("calibrate: " + "; ".join(problems))

    intrinsics = {}
    for c in names:
        good = [v for _, v in sorted(views[c].items()) if _spans_plane(spec, v.ids)]
        K, dist, rms = calibrate_intrinsics(spec, good, sizes[c], fix_k3)
        reports[c].intrinsics_rms_px = rms
        if not rms < MAX_VIEW_RMS_PX:
            problems.append(f"camera {c!r}: the board views do not fit the spec ({spec.describe()}): intrinsics RMS {rms:.1f} px; "
                            "check the squares (columns x rows) and the marker and square sizes")
        intrinsics[c] = (K, dist)
    if problems:
        raise CalibrationError("calibrate: " + "; ".join(problems))

    # per-view board poses; views that do not fit the spec on their own are left out
    poses: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {c: {} for c in names}
    for c in names:
        K, dist = intrinsics[c]
        for f, v in views[c].items():
            if _spans_plane(spec, v.ids):
                R, t, rms = board_pose(spec, v, K, dist)
                if rms < MAX_VIEW_RMS_PX:
                    poses[c][f] = (R, t)

    # co-visibility graph; the reference camera is the best connected one
    shared = {(a, b): sorted(poses[a].keys() & poses[b].keys()) for a in names for b in names if a != b}
    for c in names:
        reports[c].shared_frames = len(set().union(*(shared[(c, o)] for o in names if o != c)))
    alone = [c for c in names if reports[c].shared_frames == 0]
    if alone:
        raise CalibrationError("calibrate: " + "; ".join(
            f"camera {c!r}: never sees the board at the same time as another camera ({len(poses[c])} views of its own): "
            "move the board where it and a neighbour both see it" for c in alone))
    ref = max(names, key=lambda c: sum(len(shared[(c, o)]) for o in names if o != c))
    extrinsics = {ref: (np.eye(3), np.zeros(3))}
    while len(extrinsics) < len(names):  # Prim: grow along the edge with the most shared frames
        best = max(((a, b) for a in extrinsics for b in names if b not in extrinsics), key=lambda e: len(shared[e]))
        a, b = best
        if not shared[best]:
            missing = [c for c in names if c not in extrinsics]
            raise CalibrationError(f"calibrate: camera(s) {missing} never see the board together with camera(s) "
                                   f"{sorted(extrinsics)}: the rig falls into separate groups; record the board where both groups see it")
        Ra, ta = extrinsics[a]
        cands = []
        for f in shared[best]:
            Rab, tab = compose(*poses[b][f], *invert(*poses[a][f]))  # camera a -> camera b
            cands.append(compose(Rab, tab, Ra, ta))
        extrinsics[b] = _medoid_pose(cands)

    result = _bundle_adjust(spec, names, intrinsics, extrinsics, views, poses, ref, fix_k3, refine_intrinsics)
    cams, frame_poses, per_cam, rms_all, solver, used = result
    for c in names:
        reports[c].rms_px = per_cam[c]
        reports[c].views_used = used[c]

    # world frame: the board on the floor
    if floor_frame is None:
        # the take starts with the board on the floor: the first frame two cameras see it in
        floor_frame = min(f for f in frame_poses if sum(f in poses[c] for c in names) >= 2)
    if floor_frame not in frame_poses:
        seen = sorted(frame_poses)
        raise CalibrationError(f"calibrate: floor frame {floor_frame}: no camera sees the board there; frames with the board: "
                               f"{seen[:5]}...{seen[-3:]} (pass a frame where the board lies on the floor)")
    Rf, tf = frame_poses[floor_frame]
    # x_ref = Rf B x_world + tf  (B = BOARD_TO_FLOOR, its own inverse)
    Rw, tw = Rf @ BOARD_TO_FLOOR, tf
    rig = Rig(tuple(Camera(c, K, d, R @ Rw, R @ tw + t, sizes[c]) for c, (K, d, R, t) in cams.items()))
    Rw_inv, tw_inv = invert(Rw, tw)
    board_world = {f: compose(Rw_inv, tw_inv, R, t) for f, (R, t) in frame_poses.items()}
    return BoardCalibration(rig=rig, cameras=reports, board_poses=board_world, floor_frame=floor_frame, rms_px=rms_all, solver=solver)


def _bundle_adjust(spec, names, intrinsics, extrinsics, views, poses, ref, fix_k3, refine_intrinsics):
    """One sparse robust least-squares over all cameras (pose, intrinsics, distortion) and all board
    poses, in the reference camera's frame (its pose fixed: the gauge; the board fixes the scale).

    Parameters are scaled to be alike: rotation vectors (radians); translations in metres about
    pivots near the data (a camera turns about the middle of the board positions, a board about its
    own centre, so that turning and moving are nearly independent); focal lengths and principal
    points in units of the camera's initial focal length; distortion as is. The Jacobian is sparse
    (a residual sees one camera and one board pose) and the trust-region steps are solved by LSMR
    on it: memory grows with the corners, not with corners x parameters."""
    V = len(names)
    frames = sorted(set().union(*(poses[c].keys() for c in names)))
    fidx = {f: i for i, f in enumerate(frames)}
    F = len(frames)
    obj = spec.object_points()
    board_centre = spec.outline().mean(0)

    frame0 = np.zeros((F, 6))
    board_R0, board_t0 = {}, {}
    for f in frames:  # initial board pose from the camera with the most corners on it
        c = max((c for c in names if f in poses[c]), key=lambda c: len(views[c][f].ids))
        Rc, tc = extrinsics[c]
        board_R0[f], board_t0[f] = compose(*invert(Rc, tc), *poses[c][f])
    pivot = np.mean([board_R0[f] @ board_centre + board_t0[f] for f in frames], axis=0)
    for f in frames:
        frame0[fidx[f]] = np.concatenate([rotation_vectors(board_R0[f]), board_R0[f] @ board_centre + board_t0[f]])
    focal0 = np.array([intrinsics[c][0][0, 0] for c in names])
    cam0 = np.zeros((V, 15))
    for i, c in enumerate(names):
        K, dist = intrinsics[c]
        R, t = extrinsics[c]
        cam0[i, :3], cam0[i, 3:6] = rotation_vectors(R), R @ pivot + t
        cam0[i, 6:10] = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]) / focal0[i]
        cam0[i, 10:15] = dist

    free = np.ones(V * 15 + F * 6, dtype=bool)
    ri = names.index(ref)
    free[ri * 15 : ri * 15 + 6] = False
    for i in range(V):
        if not refine_intrinsics:
            free[i * 15 + 6 : i * 15 + 15] = False
        elif fix_k3:
            free[i * 15 + 14] = False
    column = np.where(free, np.cumsum(free) - 1, -1)  # full parameter index -> solver column (-1: fixed)

    def observations(keep: set | None):
        oc, of, oo, ou = [], [], [], []
        for i, c in enumerate(names):
            for f in poses[c]:
                if keep is not None and (c, f) not in keep:
                    continue
                v = views[c][f]
                oc.append(np.full(len(v.ids), i))
                of.append(np.full(len(v.ids), fidx[f]))
                oo.append(obj[v.ids] - board_centre)
                ou.append(v.corners)
        return np.concatenate(oc), np.concatenate(of), np.concatenate(oo), np.concatenate(ou)

    def residuals_full(x, oc, of, oo, ou):
        cams = x[: V * 15].reshape(V, 15)
        fr = x[V * 15 :].reshape(F, 6)
        Rc, Rf = rotation_matrices(cams[:, :3]), rotation_matrices(fr[:, :3])
        Xw = np.einsum("mij,mj->mi", Rf[of], oo) + fr[of, 3:] - pivot
        Xc = np.einsum("mij,mj->mi", Rc[oc], Xw) + cams[oc, 3:6]
        intr = cams[oc, 6:15].copy()
        intr[:, :4] *= focal0[oc, None]
        return project(Xc, intr) - ou

    def solve(x_start, keep):
        oc, of, oo, ou = observations(keep)
        M = len(oc)
        rows = np.arange(2 * M)
        owners = ((15, V, np.repeat(oc, 2), 0), (6, F, np.repeat(of, 2), V * 15))
        # the nonzeros, in a fixed order: per block and parameter, every residual row
        nz_rows = np.concatenate([np.tile(rows, size) for size, _, _, _ in owners])
        nz_cols = np.concatenate([column[offset + owner * size + j] for size, _, owner, offset in owners for j in range(size)])
        live = nz_cols >= 0
        x_full = x_start.copy()

        def fun(xf):
            x_full[free] = xf
            return residuals_full(x_full, oc, of, oo, ou).ravel()

        def jac(xf):
            # central differences over the block structure: parameter j of every camera (or of every
            # board pose) at once, since no residual sees two cameras or two board poses; 42
            # evaluations per Jacobian whatever the rig's size
            x_full[free] = xf
            values = []
            for size, count, owner, offset in owners:
                for j in range(size):
                    cols = offset + np.arange(count) * size + j
                    h = 1e-5 * np.maximum(1.0, np.abs(x_full[cols]))
                    xp, xm = x_full.copy(), x_full.copy()
                    xp[cols] += h
                    xm[cols] -= h
                    values.append((residuals_full(xp, oc, of, oo, ou).ravel() - residuals_full(xm, oc, of, oo, ou).ravel()) / (2 * h[owner]))
            values = np.concatenate(values)
            return csr_matrix((values[live], (nz_rows[live], nz_cols[live])), shape=(2 * M, int(free.sum())))

        n = int(free.sum())
        nc = int(free[: V * 15].sum())

        def whitened_solve(x_base, max_nfev):
            # The solver works in z, x = x_base + P z, where P = L^-T for the Cholesky factor L of
            # J^T J at x_base, built through the Schur complement of the board poses (their blocks
            # of J^T J are 6x6 and independent): J P is then close to orthonormal and each LSMR step
            # solves in a few iterations what it cannot on the raw parameters (focal length,
            # distortion, distance and board poses are strongly coupled). P is applied, never
            # formed: J stays sparse.
            J0 = jac(x_base)
            A = (J0.T @ J0).tocsr()
            board_blocks = []
            for k in range(F):
                cols = column[V * 15 + k * 6 : V * 15 + (k + 1) * 6]
                C = A[cols][:, cols].toarray()
                board_blocks.append(np.linalg.inv(np.linalg.cholesky(C + 1e-12 * np.trace(C) * np.eye(6))))
            Ci = block_diag(board_blocks, format="csr")  # L_C^-1
            CiT = Ci.T.tocsr()
            G = (Ci @ A[nc:, :nc]).tocsr()  # L_C^-1 E^T, (6F, nc), nonzero where a camera sees a board pose
            GT = G.T.tocsr()
            S = A[:nc, :nc].toarray() - (GT @ G).toarray()
            Si = np.linalg.inv(np.linalg.cholesky(S + 1e-12 * np.trace(S) * np.eye(nc)))  # L_S^-1

            def precondition(v):  # P v = L^-T v
                cam = Si.T @ v[:nc]
                return np.concatenate([cam, CiT @ (v[nc:] - G @ cam)])

            def precondition_t(w):  # P^T w = L^-1 w
                board = Ci @ w[nc:]
                return np.concatenate([Si @ (w[:nc] - GT @ board), board])

            def jac_z(z):
                J = jac(x_base + precondition(z))
                return LinearOperator((J.shape[0], n), matvec=lambda v: J @ precondition(np.ravel(v)),
                                      rmatvec=lambda u: precondition_t(J.T @ np.ravel(u)), dtype=np.float64)

            sol = least_squares(lambda z: fun(x_base + precondition(z)), np.zeros(n), jac=jac_z, loss="huber", f_scale=1.0,
                                method="trf", tr_solver="lsmr", max_nfev=max_nfev, ftol=1e-10, xtol=1e-10)
            sol.x = x_base + precondition(sol.x)
            sol.jac = J0
            return sol

        # P goes stale as the solution moves away from where it was built: rounds of at most
        # ROUND_EVALUATIONS, each with P rebuilt where the last one ended, until one converges
        x_free, nfev, njev = x_start[free].copy(), 0, 0
        while True:
            sol = whitened_solve(x_free, min(ROUND_EVALUATIONS, MAX_EVALUATIONS - nfev))
            x_free, nfev, njev = sol.x, nfev + sol.nfev, njev + sol.njev + 1
            if sol.status != 0 or nfev >= MAX_EVALUATIONS:
                break
        sol.nfev, sol.njev = nfev, njev
        x_out = x_start.copy()
        x_out[free] = sol.x
        r = residuals_full(x_out, oc, of, oo, ou)
        return x_out, sol, r, oc, of

    x0 = np.concatenate([cam0.ravel(), frame0.ravel()])
    x, sol, r, oc, of = solve(x0, None)
    evaluations, jacobians = sol.nfev, sol.njev
    # views that still do not fit (a flipped pose, a misdetection) are dropped and the problem solved again
    err2 = (r**2).sum(1)
    view_rms = {}
    for i, c in enumerate(names):
        for f in poses[c]:
            m = (oc == i) & (of == fidx[f])
            view_rms[(c, f)] = float(np.sqrt(err2[m].mean()))
    med = float(np.median(list(view_rms.values())))
    keep = {k for k, e in view_rms.items() if e <= max(1.0, 5 * med)}
    dropped = len(view_rms) - len(keep)
    if dropped:
        x, sol, r, oc, of = solve(x, keep)
        evaluations, jacobians = evaluations + sol.nfev, jacobians + sol.njev
    err2 = (r**2).sum(1)
    cams = x[: V * 15].reshape(V, 15)
    fr = x[V * 15 :].reshape(F, 6)
    out = {}
    per_cam, used = {}, {}
    for i, c in enumerate(names):
        fx, fy, cx, cy = cams[i, 6:10] * focal0[i]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        R = rotation_matrices(cams[i, :3])
        out[c] = (K, cams[i, 10:15].copy(), R, cams[i, 3:6] - R @ pivot)
        per_cam[c] = float(np.sqrt(err2[oc == i].mean()))
        used[c] = len(np.unique(of[oc == i]))
    frame_poses = {}
    for f in frames:
        if (of == fidx[f]).any():
            R = rotation_matrices(fr[fidx[f], :3])
            frame_poses[f] = (R, fr[fidx[f], 3:] - R @ board_centre)
    solver = {"residuals": int(r.size), "parameters": int(free.sum()), "evaluations": int(evaluations),
              "jacobian_evaluations": int(jacobians), "jacobian_nonzeros": int(sol.jac.nnz),
              "views_dropped": dropped, "status": sol.message, "reference_camera": ref}
    return out, frame_poses, per_cam, float(np.sqrt(err2.mean())), solver, used
