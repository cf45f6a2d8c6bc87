"""Multi-view full-body fitting (paper Sec. 3.3): energy terms, two solvers, per-track fitter.

    fitter = MultiPersonFitter(load_model("default"), rig, FitterConfig(solver="streaming"))
    results = fitter.fit_frame([PersonObservation(track_id, keypoints2d (V,135,3), keypoints3d)], t_ns)

The engine's fit stage (streamcap.engine.fit_stage.EngineFitter) adapts MultiPersonFitter to the engine.
"""

from streamcap.fitting.energy import (PriorWeights, data_term, geman_mcclure, part_weights, pose_smoothness_term,
                                      prior_term, temporal_shape_term)
from streamcap.fitting.fitter import (FitterConfig, MultiPersonFitter,
                                      PersonObservation, PersonResult)
from streamcap.fitting.kinematics import KeypointKinematics
from streamcap.fitting.solver import FitParams, FitProblem, evaluate, gauss_newton_system, solve_lbfgs, solve_lm

__all__ = ["FitParams", "FitProblem", "FitterConfig", "KeypointKinematics",
           "MultiPersonFitter", "PersonObservation", "PersonResult", "PriorWeights", "data_term", "evaluate",
           "gauss_newton_system", "geman_mcclure", "part_weights", "pose_smoothness_term", "prior_term",
           "solve_lbfgs", "solve_lm", "temporal_shape_term"]
