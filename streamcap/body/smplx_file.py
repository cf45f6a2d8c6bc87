"""Loader for user-supplied SMPL-X model files (SMPLX_{NEUTRAL,MALE,FEMALE}.npz / .pkl).

Reads the official layout without the `smplx` or `chumpy` packages: .npz directly, .pkl with a
latin1 unpickler that maps chumpy classes to a stub yielding their array and accepts scipy
sparse `J_regressor`. Also builds the standard SMPL-X -> OpenPose `wholebody135` keypoint map
(as in SMPLify-X): BODY_25 from joints plus nose/eye/ear/toe/heel vertices, 2x21 hand points
with fingertip vertices, 51 static face landmarks and (in the model) the 17-point dynamic contour.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np

from streamcap.body.model_data import BodyModelData
from streamcap.body.skeleton import NUM_JOINTS, PARENTS
from streamcap.keypoints import wholebody135

SMPLX_SOURCE = ("SMPL-X model files are not shipped with streamcap: register and accept the "
                "licence at https://smpl-x.is.tue.mpg.de, download SMPL-X (npz or pkl), and pass "
                "the file or its folder (or set STREAMCAP_SMPLX)")
ENV_VAR = "STREAMCAP_SMPLX"

# Standard SMPL-X vertex ids of OpenPose keypoints (SMPLify-X / smplx vertex_ids["smplx"]).
VERTEX_IDS = {
    "nose": 9120, "reye": 9929, "leye": 9448, "rear": 616, "lear": 6,
    "LBigToe": 5770, "LSmallToe": 5780, "LHeel": 8846,
    "RBigToe": 8463, "RSmallToe": 8474, "RHeel": 8635,
    "lthumb": 5361, "lindex": 4933, "lmiddle": 5058, "lring": 5169, "lpinky": 5286,
    "rthumb": 8079, "rindex": 7669, "rmiddle": 7794, "rring": 7905, "rpinky": 8022,
}
# BODY_25 sources: int = SMPL-X joint, str = vertex id name.
_BODY25_SOURCES = (
    "nose", 12, 17, 19, 21, 16, 18, 20, 0, 2, 5, 8, 1, 4, 7, "reye", "leye", "rear", "lear",
    "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
)
# OpenPose hand order: wrist, thumb 1-4, index 1-4, middle 1-4, ring 1-4, pinky 1-4.
_LEFT_HAND_SOURCES = (20, 37, 38, 39, "lthumb", 25, 26, 27, "lindex", 28, 29, 30, "lmiddle",
                      34, 35, 36, "lring", 31, 32, 33, "lpinky")
_RIGHT_HAND_SOURCES = (21, 52, 53, 54, "rthumb", 40, 41, 42, "rindex", 43, 44, 45, "rmiddle",
                       49, 50, 51, "rring", 46, 47, 48, "rpinky")
SHAPE_SPACE_DIM = 300  # SMPL-X 1.1: shapedirs = 300 shape + 100 expression; 1.0: 10 + 10.
NUM_STATIC_LANDMARKS = 51
NUM_CONTOUR = 17


class SMPLXFileError(ValueError):
    """A missing or malformed SMPL-X file; the message names the file, the key and the shape."""


class _ChumpyStub:
    """Stands in for chumpy objects in old pickles; `.array` is the value they hold."""

    def __init__(self, *args, **kwargs):
        self.state = None

    def __setstate__(self, state):
        self.state = state

    @property
    def array(self) -> np.ndarray:
        st = self.state
        if isinstance(st, dict):
            if "x" in st:
                return np.asarray(st["x"])
            for v in st.values():
                if isinstance(v, np.ndarray):
                    return v
        if isinstance(st, tuple):
            for v in st:
                if isinstance(v, dict) and "x" in v:
                    return np.asarray(v["x"])
        raise SMPLXFileError("chumpy object in the pickle holds no array ('x')")


class _SMPLXUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module.split(".")[0] == "chumpy":
            return _ChumpyStub
        if module.startswith("scipy.sparse"):
            # Old pickles name private modules (scipy.sparse.csc) that newer scipy drops.
            import scipy.sparse

            return getattr(scipy.sparse, name)
        return super().find_class(module, name)


def _plain(value):
    """chumpy stub / scipy sparse / array-like -> numpy array (sparse made dense)."""
    if isinstance(value, _ChumpyStub):
        return value.array
    if hasattr(value, "toarray"):
        return value.toarray()
    return value


def resolve_smplx_path(path: str | os.PathLike | None = None, gender: str = "neutral") -> Path:
    """A file, or a folder holding SMPLX_{GENDER}.npz/.pkl; None reads $STREAMCAP_SMPLX."""
    if path is None:
        path = os.environ.get(ENV_VAR)
        if not path:
            raise SMPLXFileError(f"no SMPL-X file given and ${ENV_VAR} is not set. {SMPLX_SOURCE}.")
    p = Path(path).expanduser()
    if p.is_dir():
        for ext in (".npz", ".pkl"):
            for sub in (p, p / "smplx"):
                c = sub / f"SMPLX_{gender.upper()}{ext}"
                if c.is_file():
                    return c
        raise SMPLXFileError(f"{p}: no SMPLX_{gender.upper()}.npz or .pkl in this folder. {SMPLX_SOURCE}.")
    if not p.is_file():
        raise SMPLXFileError(f"{p}: SMPL-X file not found. {SMPLX_SOURCE}.")
    return p


def read_smplx_arrays(path: Path) -> dict:
    """Raw key -> value dict of an SMPL-X .npz or .pkl (chumpy and sparse made numpy)."""
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=True) as z:
                raw = {k: z[k] for k in z.files}
        elif path.suffix == ".pkl":
            with open(path, "rb") as f:
                raw = _SMPLXUnpickler(f, encoding="latin1").load()
        else:
            raise SMPLXFileError(f"{path}: expected an SMPL-X .npz or .pkl file. {SMPLX_SOURCE}.")
    except SMPLXFileError:
        raise
    except Exception as e:  # a truncated or foreign file: say which file and what it should be
        raise SMPLXFileError(f"{path}: cannot read as an SMPL-X {path.suffix} file ({type(e).__name__}: {e}). "
                             f"{SMPLX_SOURCE}.") from e
    if not isinstance(raw, dict):
        raise SMPLXFileError(f"{path}: expected a dict of arrays, got {type(raw).__name__}. {SMPLX_SOURCE}.")
    return {k: _plain(v) for k, v in raw.items()}


def _get(raw: dict, path: Path, key: str, shape: tuple, dtype=np.float64) -> np.ndarray:
    """raw[key] as an array of `shape` (None = any size); clear error naming file/key/shape."""
    if key not in raw:
        raise SMPLXFileError(f"{path}: key {key!r} missing (expected shape {_fmt(shape)}); not an SMPL-X file? "
                             f"{SMPLX_SOURCE}.")
    a = np.asarray(raw[key])
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        raise SMPLXFileError(f"{path}: key {key!r} has shape {a.shape}, expected {_fmt(shape)}. {SMPLX_SOURCE}.")
    return a.astype(dtype, copy=False)


def _fmt(shape) -> str:
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"


def smplx_keypoint_map(num_vertices: int, lmk_faces_idx: np.ndarray, lmk_bary: np.ndarray,
                       faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Standard SMPL-X -> wholebody135 map: (kp_vertex_weights (135, V), kp_joint_weights (135, 55),
    keypoint_valid (135,)). Face 0..16 (the contour) are filled by the model's dynamic contour."""
    kvw = np.zeros((wholebody135.NUM_KEYPOINTS, num_vertices))
    kjw = np.zeros((wholebody135.NUM_KEYPOINTS, NUM_JOINTS))
    sources = _BODY25_SOURCES + _LEFT_HAND_SOURCES + _RIGHT_HAND_SOURCES
    for k, src in enumerate(sources):
        if isinstance(src, str):
            kvw[k, VERTEX_IDS[src]] = 1.0
        else:
            kjw[k, src] = 1.0
    face0 = wholebody135.FACE.start
    for i in range(NUM_STATIC_LANDMARKS):
        for vid, w in zip(faces[lmk_faces_idx[i]], lmk_bary[i]):
            kvw[face0 + NUM_CONTOUR + i, vid] += w
    valid = np.ones(wholebody135.NUM_KEYPOINTS, dtype=bool)
    return kvw, kjw, valid


def load_smplx_data(path: str | os.PathLike | None = None, gender: str = "neutral",
                    num_betas: int | None = None, num_expression: int | None = None) -> BodyModelData:
    """Read an SMPL-X file (path, folder, or $STREAMCAP_SMPLX) into BodyModelData.
    num_betas / num_expression keep the first components (default: all in the file)."""
    p = resolve_smplx_path(path, gender)
    raw = read_smplx_arrays(p)
    v_template = _get(raw, p, "v_template", (None, 3))
    V = v_template.shape[0]
    faces = _get(raw, p, "f", (None, 3), np.int64)
    all_dirs = _get(raw, p, "shapedirs", (V, 3, None))
    total = all_dirs.shape[2]
    # SMPL-X 1.0 stores 10 shape + 10 expression columns, 1.1 stores 300 + 100.
    n_shape_file = 10 if total < SHAPE_SPACE_DIM else SHAPE_SPACE_DIM
    if total <= n_shape_file:
        raise SMPLXFileError(f"{p}: key 'shapedirs' has {total} components, expected 20 (10 shape + 10 expression, "
                             f"SMPL-X 1.0) or 400 (300 + 100, SMPL-X 1.1). {SMPLX_SOURCE}.")
    nb = n_shape_file if num_betas is None else num_betas
    ne = total - n_shape_file if num_expression is None else num_expression
    if not 0 < nb <= n_shape_file or not 0 <= ne <= total - n_shape_file:
        raise SMPLXFileError(f"{p}: asked for {nb} betas / {ne} expression components, the file has "
                             f"{n_shape_file} / {total - n_shape_file}")
    shapedirs = all_dirs[:, :, :nb]
    exprdirs = all_dirs[:, :, n_shape_file:n_shape_file + ne]
    posedirs = _get(raw, p, "posedirs", (V, 3, (NUM_JOINTS - 1) * 9))
    posedirs = posedirs.reshape(V * 3, -1).T  # (486, V*3) as SMPL-X's lbs uses it (a view)
    j_reg = _get(raw, p, "J_regressor", (NUM_JOINTS, V))
    weights = _get(raw, p, "weights", (V, NUM_JOINTS))
    kintree = _get(raw, p, "kintree_table", (2, NUM_JOINTS), np.int64)
    parents = kintree[0].copy()
    parents[0] = -1  # stored as uint32 4294967295
    if not np.array_equal(parents, PARENTS):
        bad = np.flatnonzero(parents != PARENTS)
        raise SMPLXFileError(f"{p}: key 'kintree_table' parents differ from the SMPL-X 55-joint tree at joints "
                             f"{bad.tolist()} (got {parents[bad].tolist()}, expected {PARENTS[bad].tolist()})")
    lmk_faces_idx = _get(raw, p, "lmk_faces_idx", (NUM_STATIC_LANDMARKS,), np.int64)
    lmk_bary = _get(raw, p, "lmk_bary_coords", (NUM_STATIC_LANDMARKS, 3))
    dyn_faces = _get(raw, p, "dynamic_lmk_faces_idx", (None, NUM_CONTOUR), np.int64)
    dyn_bary = _get(raw, p, "dynamic_lmk_bary_coords", (dyn_faces.shape[0], NUM_CONTOUR, 3))
    if faces.min() < 0 or faces.max() >= V:
        raise SMPLXFileError(f"{p}: key 'f' has vertex ids outside [0, {V})")
    for key, idx in (("lmk_faces_idx", lmk_faces_idx), ("dynamic_lmk_faces_idx", dyn_faces)):
        if idx.min() < 0 or idx.max() >= len(faces):
            raise SMPLXFileError(f"{p}: key {key!r} has face ids outside [0, {len(faces)})")
    if max(VERTEX_IDS.values()) >= V:
        raise SMPLXFileError(f"{p}: {V} vertices, but the SMPL-X keypoint vertex ids need >= "
                             f"{max(VERTEX_IDS.values()) + 1} (expected 10475)")
    kvw, kjw, valid = smplx_keypoint_map(V, lmk_faces_idx, lmk_bary, faces)
    extra = {"source_path": str(p), "gender": gender}
    for side, s in (("left", "l"), ("right", "r")):
        if f"hands_components{s}" in raw:
            extra[f"hands_components_{side}"] = _get(raw, p, f"hands_components{s}", (None, 45))
            extra[f"hands_mean_{side}"] = _get(raw, p, f"hands_mean{s}", (45,))
    return BodyModelData(
        name=f"smplx-{gender}", v_template=v_template, faces=faces, shapedirs=shapedirs, exprdirs=exprdirs,
        posedirs=posedirs, J_regressor=j_reg, parents=parents, lbs_weights=weights,
        keypoint_vertex_weights=kvw, keypoint_joint_weights=kjw, keypoint_valid=valid,
        dynamic_lmk_faces_idx=dyn_faces, dynamic_lmk_bary_coords=dyn_bary,
        provenance=f"SMPL-X model file {p} (user-supplied; SMPL-X licence, https://smpl-x.is.tue.mpg.de)",
        extra=extra,
    )
