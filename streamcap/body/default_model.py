"""The embedded open default body model (derived from anny; see docs/BODY_MODELS.md).

`load_default_model_data()` reads streamcap/body/data/default_model.npz, written once by
tools/export_default_model.py, into a `BodyModelData` in the SMPL-X 55-joint layout. No anny or
other optional dependency is needed at run time.

Frame: metres, y up, the body faces +z at zero pose, subject's left is +x (as SMPL-X). Rest pose:
T-pose, palms down. betas are unit-variance PCA coefficients over adults sampled from anny's
phenotype distribution; expression = anny's 52 facial-action blendshapes (ARKit names in
`data.extra["expression_labels"]`, meaningful in [0, 1]).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from streamcap.body.model_data import BodyModelData
from streamcap.body.skeleton import JOINT_NAMES, PARENTS

DEFAULT_MODEL_PATH = Path(__file__).parent / "data" / "default_model.npz"
LICENSE_DIR = Path(__file__).parent / "data" / "LICENSES"

_REQUIRED = ("v_template", "faces", "shapedirs", "expr_vertex_ids", "expr_values", "parents", "joint_names",
             "keypoint_joint_weights", "keypoint_valid")
_SPARSE = ("J_regressor", "lbs_weights", "keypoint_vertex_weights")


def _dense(f, name: str) -> np.ndarray:
    shape = tuple(int(s) for s in f[f"{name}_shape"])
    out = np.zeros(shape, dtype=np.float32)
    out[f[f"{name}_rows"], f[f"{name}_cols"]] = f[f"{name}_values"]
    return out


def load_default_model_data(path: str | Path = DEFAULT_MODEL_PATH) -> BodyModelData:
    """Read the default model file into a fresh BodyModelData (float32 arrays; ~0.1 s)."""
    return _copy(_load(Path(path)))


@lru_cache(maxsize=2)
def _load(path: Path) -> BodyModelData:
    if not path.exists():
        raise FileNotFoundError(f"default body model file missing: {path} (regenerate it with "
                                "tools/export_default_model.py; it ships inside the package)")
    with np.load(path) as f:
        needed = list(_REQUIRED) + [f"{n}_{p}" for n in _SPARSE for p in ("shape", "rows", "cols", "values")]
        missing = [k for k in needed if k not in f]
        if missing:
            raise ValueError(f"{path}: missing fields {missing}; re-export with tools/export_default_model.py")
        if tuple(str(n) for n in f["joint_names"]) != JOINT_NAMES or not np.array_equal(f["parents"], PARENTS):
            raise ValueError(f"{path}: field joint_names/parents differ from streamcap.body.skeleton's 55 SMPL-X joints")
        v_template = f["v_template"].astype(np.float32)
        nv = v_template.shape[0]
        expr_ids = f["expr_vertex_ids"]
        expr_values = f["expr_values"]
        exprdirs = np.zeros((nv, 3, expr_values.shape[2]), dtype=np.float32)
        exprdirs[expr_ids] = expr_values
        sparse = {n: _dense(f, n) for n in _SPARSE}
        for n, expected in (("J_regressor", (55, nv)), ("lbs_weights", (nv, 55)), ("keypoint_vertex_weights", (135, nv))):
            if sparse[n].shape != expected:
                raise ValueError(f"{path}: field {n} has shape {sparse[n].shape}, expected {expected}")
        extra = {
            "expression_labels": [str(s) for s in f["expression_labels"]],
            "keypoint_rules": json.loads(str(f["keypoint_rules"])),
            "metrics": json.loads(str(f["metrics"])),
            "anny_tpose_rotations": f["anny_tpose_rotations"] if "anny_tpose_rotations" in f else None,
            "facing": "+z",
            "up": "+y",
        }
        return BodyModelData(
            name="default",
            v_template=v_template,
            faces=f["faces"].astype(np.int64),
            shapedirs=f["shapedirs"].astype(np.float32),
            exprdirs=exprdirs,
            posedirs=None,
            J_regressor=sparse["J_regressor"],
            parents=f["parents"].astype(np.int64),
            lbs_weights=sparse["lbs_weights"],
            keypoint_vertex_weights=sparse["keypoint_vertex_weights"],
            keypoint_joint_weights=f["keypoint_joint_weights"].astype(np.float32),
            keypoint_valid=f["keypoint_valid"].astype(bool),
            provenance=str(f["provenance"]),
            extra=extra,
        )


def _copy(d: BodyModelData) -> BodyModelData:
    """A copy callers may modify without changing the cached arrays."""
    arrays = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in vars(d).items() if k != "extra"}
    extra = {k: (v.copy() if isinstance(v, np.ndarray) else json.loads(json.dumps(v))) for k, v in d.extra.items()}
    return BodyModelData(**arrays, extra=extra)
