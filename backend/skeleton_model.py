"""Skeleton model (paper Sec. III-C): per person a gtsam factor graph of the 3D joints with unary Gaussian
factors from the triangulation and bone-length factors from limb priors, solved by Levenberg-Marquardt and
read out as means and marginal covariances.

The graph has one Point3 variable per COCO-17 joint and one per virtual point (NECK, HIP_CENTRE), tied to
the mean of its two joints by a stiff linear factor, so that every bone is a plain `RangeFactor3`: gtsam's
C++ factors throughout (a Python `CustomFactor` for the mean-of-two bones made LM about ten times slower).

The tracked motion (the matched track's constant-velocity prediction, its covariance grown with the time
since each joint was last measured: ``tracking``) is a unary factor too: on a measured joint, with
`motion_prior`, it is combined with the triangulation's into one Gaussian factor (so both solvers see the
same graph): by default (`motion_fusion` "intersection") by fast covariance intersection (Niehsen 2002: the
informations weighted w and 1 - w, w the prediction's covariance trace over the sum of both), which stays
consistent whatever the correlation between the two. The track's prediction is made of past measurements
whose errors are those of this frame's for the most part (detection errors drift slowly: 0.8 s correlation
on Pose2Sim's OpenPose, ~95 % of the simulator's), so their product (`motion_fusion` "product", for
independent errors) counts the same error twice and publishes covariances too small by up to 2x (h36m rig
NEES 2.0; 1.2 by intersection, MPJPE within 0.15 mm on every rig). A joint without a measurement enters with the
prediction alone and is reported with the prediction's confidence (which fades to 0 over
tracking.max_unseen_s) times `unmeasured_conf_scale`; a joint with neither is left out of the graph and
reported absent (confidence 0, zero mean and covariance). A bone is used when both its ends are in the graph.

Bone lengths and sigmas are per person: the tracker learns each person's own (``bone_lengths``), and the
population priors of ``proto.joints.BONES`` are the default where there are none.
"""
from typing import NamedTuple, Optional, Sequence

import numpy as np
from edgepose.proto.joints import BONES, NUM_JOINTS, VIRTUAL_POINTS, Bone

from . import covariances
from .covariances import floor_matrix, inverse3, unpack3
from .jit import kernel

try:
    import gtsam
except ImportError as error:  # pragma: no cover - exercised only where the backend extra is missing
    gtsam = None
    _GTSAM_ERROR = error

NUM_POINTS = NUM_JOINTS + len(VIRTUAL_POINTS)
_HALF, _MINUS = 0.5 * np.eye(3), -np.eye(3)
_MAX_CACHED_STRUCTURES = 1024


class Skeletons(NamedTuple):
    """3D skeletons of P persons: means (P, J, 3) m, packed covariances (P, J, 6) m^2, confidences (P, J)."""

    joints: np.ndarray
    cov: np.ndarray
    conf: np.ndarray


def _require_gtsam():
    if gtsam is None:
        raise ImportError(
            f"the skeleton model needs gtsam ({_GTSAM_ERROR}): install the backend extra "
            "(pip install 'edgepose[backend]') or run without the skeleton model (--no-skeleton-model)"
        )


def _check_shapes(joints, cov, conf, what):
    joints, cov, conf = np.asarray(joints), np.asarray(cov), np.asarray(conf)
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"{what} joints have shape {joints.shape}: expected (P, {NUM_JOINTS}, 3)")
    if cov.shape != joints.shape[:2] + (6,) or conf.shape != joints.shape[:2]:
        raise ValueError(
            f"{what} cov {cov.shape} / conf {conf.shape} do not match joints {joints.shape}: "
            "expected (P, J, 6) and (P, J)"
        )


class BoneLengths(NamedTuple):
    """Per-person bone-length priors for the graph, in the order of the model's bones: means and standard
    deviations (P, B) metres (the tracker learns them per person: ``tracking.BoneEstimate``)."""

    length_m: np.ndarray
    sigma_m: np.ndarray


def person_bones(bones: Optional[BoneLengths], length_m: np.ndarray, sigma_m: np.ndarray, persons: int):
    """Contiguous (P, B) lengths and sigmas: `bones` checked, or the population priors (B,) for everyone."""
    if bones is None:
        return (np.ascontiguousarray(np.broadcast_to(length_m, (persons, len(length_m)))),
                np.ascontiguousarray(np.broadcast_to(sigma_m, (persons, len(sigma_m)))))
    length, sigma = (np.ascontiguousarray(a, dtype=np.float64) for a in bones)
    if length.shape != (persons, len(length_m)) or sigma.shape != length.shape:
        raise ValueError(f"bone lengths {length.shape} and sigmas {sigma.shape}: expected ({persons}, "
                         f"{len(length_m)}), one row per person and one column per bone")
    if not (np.isfinite(length).all() and (sigma > 0).all() and np.isfinite(sigma).all()):
        raise ValueError("bone lengths must be finite and their sigmas finite and > 0")
    return length, sigma


MOTION_FUSIONS = ("intersection", "product")   # how the motion prior joins a measured joint (``problem``)


class Problem(NamedTuple):
    """What every solver of the skeleton model needs, per person (P, J, ...): the unary factors' means and
    full covariances (eigenvalues floored; min_sigma_m^2 I for joints not in the graph), the start of the
    optimisation, the joints in the graph and the output confidences."""

    mean: np.ndarray
    cov: np.ndarray
    start: np.ndarray
    present: np.ndarray
    conf: np.ndarray


def problem(joints, cov, conf, prior_joints=None, prior_cov=None, prior_conf=None, *, min_sigma_m: float,
            unmeasured_conf_scale: float, motion_prior: bool = True,
            motion_fusion: str = "intersection") -> Problem:
    """The factor graph's inputs from the triangulation and the optional prediction (see ``SkeletonModel``):
    measured joints (confidence > 0, finite mean and covariance) get unary factors from the triangulation,
    combined with the prediction's where there is one and `motion_prior` is on (by `motion_fusion`, one of
    MOTION_FUSIONS); unmeasured but predicted ones from the prediction alone; the start is the prediction
    where there is one."""
    if motion_fusion not in MOTION_FUSIONS:
        raise ValueError(f"skeleton_model.motion_fusion is {motion_fusion!r}: expected one of {MOTION_FUSIONS}")
    _check_shapes(joints, cov, conf, "triangulated")
    joints, cov, conf = (np.ascontiguousarray(a, dtype=np.float64) for a in (joints, cov, conf))
    if prior_joints is None:
        prior_joints, prior_cov, prior_conf = np.zeros_like(joints), np.zeros_like(cov), np.zeros_like(conf)
    else:
        _check_shapes(prior_joints, prior_cov, prior_conf, "predicted")
        if len(prior_joints) != len(joints):
            raise ValueError(f"{len(prior_joints)} predictions for {len(joints)} persons: give one each")
        prior_joints, prior_cov, prior_conf = (np.ascontiguousarray(a, dtype=np.float64)
                                               for a in (prior_joints, prior_cov, prior_conf))
    return Problem(*_problem(joints, cov, conf, prior_joints, prior_cov, prior_conf, float(min_sigma_m) ** 2,
                             float(unmeasured_conf_scale), bool(motion_prior), motion_fusion == "intersection"))


@kernel
def _problem(joints, cov, conf, prior_joints, prior_cov, prior_conf, min_var, conf_scale, motion_prior, intersection):
    """``problem``'s arrays, joint by joint: the tests of usability, the unpacked and floored covariances,
    the choice between measurement and prediction and their product (a dozen numpy passes over tiny arrays
    otherwise)."""
    P, J = conf.shape
    mean, start = np.zeros((P, J, 3)), np.zeros((P, J, 3))
    full = np.zeros((P, J, 3, 3))
    present, out_conf = np.zeros((P, J), dtype=np.bool_), np.zeros((P, J))
    packed, floored = np.empty((3, 3)), np.empty((3, 3))
    info_measured, info_predicted, information = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    weighted = np.empty(3)
    for p in range(P):
        for j in range(J):
            measured = conf[p, j] > 0 and _finite(joints[p, j]) and _finite(cov[p, j])
            predicted = prior_conf[p, j] > 0 and _finite(prior_joints[p, j]) and _finite(prior_cov[p, j])
            source = cov[p, j] if measured else prior_cov[p, j]
            mean[p, j] = joints[p, j] if measured else prior_joints[p, j]
            start[p, j] = prior_joints[p, j] if predicted else joints[p, j]
            present[p, j] = measured or predicted
            if measured:
                out_conf[p, j] = conf[p, j]
            elif predicted:
                out_conf[p, j] = prior_conf[p, j] * conf_scale
            if measured and predicted and motion_prior:
                unpack3(cov[p, j], packed)
                floor_matrix(packed, min_var, floored)
                inverse3(floored, info_measured)
                trace_measured = floored[0, 0] + floored[1, 1] + floored[2, 2]
                unpack3(prior_cov[p, j], packed)
                floor_matrix(packed, min_var, floored)
                inverse3(floored, info_predicted)
                trace_predicted = floored[0, 0] + floored[1, 1] + floored[2, 2]
                measured_share, predicted_share = 1.0, 1.0
                if intersection:   # fast covariance intersection: each weighted by the other's trace
                    measured_share = trace_predicted / (trace_measured + trace_predicted)
                    predicted_share = 1.0 - measured_share
                for a in range(3):
                    for b in range(3):
                        info_measured[a, b] *= measured_share
                        info_predicted[a, b] *= predicted_share
                        information[a, b] = info_measured[a, b] + info_predicted[a, b]
                inverse3(information, full[p, j])
                for a in range(3):
                    weighted[a] = 0.0
                    for b in range(3):
                        weighted[a] += info_measured[a, b] * joints[p, j, b]
                        weighted[a] += info_predicted[a, b] * prior_joints[p, j, b]
                for a in range(3):
                    mean[p, j, a] = 0.0
                    for b in range(3):
                        mean[p, j, a] += full[p, j, a, b] * weighted[b]
            elif measured or predicted:
                unpack3(source, packed)
                floor_matrix(packed, min_var, full[p, j])
            else:
                for i in range(3):
                    full[p, j, i, i] = min_var
    return mean, full, start, present, out_conf


@kernel
def _finite(values) -> bool:
    """Whether every entry of the 1D array is finite."""
    for value in values:
        if not np.isfinite(value):
            return False
    return True


def skeletons(prob: Problem, solved: np.ndarray, marginals: np.ndarray) -> Skeletons:
    """The output from the solved joints (P, J, 3) and their marginal covariances (P, J, 3, 3): zeros where
    a joint is not in the graph."""
    present = prob.present
    return Skeletons(np.where(present[..., None], solved, 0.0),
                     covariances.pack(np.where(present[..., None, None], marginals, 0.0)), prob.conf)


class SkeletonModel:
    """Bone-length factor graph per person, solved with gtsam's Levenberg-Marquardt.

    bones: limb priors (virtual points allowed); iterations: LM iteration cap (3 suffice from a close
    start); tolerance: LM stops when the cost (half the chi-square) drops by less than this;
    min_sigma_m: floor on the input standard deviations, keeps degenerate triangulation covariances
    usable; link_sigma_m: stiffness of the virtual-point = mean-of-two-joints factors;
    unmeasured_conf_scale: confidence factor for joints known only from the prediction; motion_prior: the
    prediction is also a factor on measured joints (config skeleton_model.motion_prior), combined by
    `motion_fusion` (one of MOTION_FUSIONS, config skeleton_model.motion_fusion).
    """

    def __init__(
        self,
        bones: Sequence[Bone] = BONES,
        iterations: int = 5,
        tolerance: float = 0.01,
        min_sigma_m: float = 0.005,
        link_sigma_m: float = 1e-3,
        unmeasured_conf_scale: float = 0.5,
        motion_prior: bool = True,
        motion_fusion: str = "intersection",
    ):
        _require_gtsam()
        if iterations < 1:
            raise ValueError(f"skeleton_model.iterations is {iterations!r}: expected an integer >= 1")
        if min_sigma_m <= 0 or link_sigma_m <= 0:
            raise ValueError(f"min_sigma_m, link_sigma_m are {min_sigma_m!r}, {link_sigma_m!r}: must be > 0")
        self.bones = tuple(bones)
        self.iterations = int(iterations)
        self.min_sigma_m = float(min_sigma_m)
        self.unmeasured_conf_scale = float(unmeasured_conf_scale)
        self.motion_prior = bool(motion_prior)
        self.motion_fusion = motion_fusion
        self._length = np.array([b.length_m for b in self.bones], dtype=np.float64)
        self._sigma = np.array([b.sigma_m for b in self.bones], dtype=np.float64)
        self._link_noise = gtsam.noiseModel.Isotropic.Sigma(3, link_sigma_m)
        # The link factors are linear in the points; linearised at zero their error is 0.5 a + 0.5 b - v.
        self._zero = gtsam.Values()
        for key in range(NUM_POINTS):
            self._zero.insertPoint3(key, np.zeros(3))
        self._structures = {}
        self._params = gtsam.LevenbergMarquardtParams()
        self._params.setMaxIterations(self.iterations)
        self._params.setAbsoluteErrorTol(float(tolerance))

    def fit(
        self,
        joints: np.ndarray,
        cov: np.ndarray,
        conf: np.ndarray,
        prior_joints: Optional[np.ndarray] = None,
        prior_cov: Optional[np.ndarray] = None,
        prior_conf: Optional[np.ndarray] = None,
        bones: Optional[BoneLengths] = None,
    ) -> Skeletons:
        """Fit P persons. joints (P, J, 3), cov (P, J, 6), conf (P, J) from the triangulation (conf 0 =
        absent); optionally the prediction for the same persons (same shapes; conf 0 = none), used as the
        LM start, as the prior of joints without a measurement and (motion_prior) of those with one; and
        per-person bone priors (default: the population's, those of `bones` given to the constructor)."""
        prob = problem(joints, cov, conf, prior_joints, prior_cov, prior_conf, min_sigma_m=self.min_sigma_m,
                       unmeasured_conf_scale=self.unmeasured_conf_scale, motion_prior=self.motion_prior,
                       motion_fusion=self.motion_fusion)
        length, sigma = person_bones(bones, self._length, self._sigma, len(prob.present))
        present = prob.present
        solved = np.zeros(prob.start.shape)
        information = np.tile(np.eye(3 * NUM_POINTS), (len(solved), 1, 1))
        for p in np.flatnonzero(present.any(axis=1)):
            solved[p] = self._fit_one(prob.mean[p], prob.cov[p], prob.start[p], present[p], length[p], sigma[p],
                                      information[p])
        marginals = np.linalg.inv(information).reshape(len(solved), NUM_POINTS, 3, NUM_POINTS, 3)
        points = np.arange(NUM_JOINTS)
        return skeletons(prob, solved, marginals[:, points, :, points, :].transpose(1, 0, 2, 3))

    def _structure(self, present: np.ndarray):
        """For a set of present joints: the graph of its link factors, which points are in the graph (bool
        over the points), the keys in the graph and their gtsam Ordering. Cached per set (a person's set
        rarely changes between frames)."""
        cached = self._structures.get(present.tobytes())
        if cached is not None:
            return cached
        graph = gtsam.NonlinearFactorGraph()
        in_graph = np.concatenate([present, np.zeros(len(VIRTUAL_POINTS), dtype=bool)])
        for v, (a, b) in VIRTUAL_POINTS.items():
            if present[a] and present[b]:
                in_graph[v] = True
                link = gtsam.JacobianFactor(a, _HALF, b, _HALF, v, _MINUS, np.zeros(3), self._link_noise)
                graph.add(gtsam.LinearContainerFactor(link, self._zero))
        keys = np.flatnonzero(in_graph)
        ordering = gtsam.Ordering()
        for key in keys:
            ordering.push_back(int(key))
        if len(self._structures) >= _MAX_CACHED_STRUCTURES:
            self._structures.clear()
        self._structures[present.tobytes()] = graph, in_graph, keys, ordering
        return graph, in_graph, keys, ordering

    def _fit_one(self, mean, cov, start, present, length, sigma, information) -> np.ndarray:
        """One person: the cached structure plus the bone factors of its lengths (B,) and sigmas (B,) and the
        unary factors, LM, the information matrix at the optimum written into `information` (what
        gtsam.Marginals inverts); returns the solved joints."""
        structure, in_graph, keys, ordering = self._structure(present)
        graph = gtsam.NonlinearFactorGraph(structure)
        for bone, bone_length, bone_sigma in zip(self.bones, length, sigma):
            if in_graph[bone.parent] and in_graph[bone.child]:
                graph.add(gtsam.RangeFactor3(bone.parent, bone.child, float(bone_length),
                                             gtsam.noiseModel.Isotropic.Sigma(1, float(bone_sigma))))
        for j in np.flatnonzero(present):
            graph.addPriorPoint3(int(j), mean[j], gtsam.noiseModel.Gaussian.Covariance(cov[j]))
        points = np.concatenate([start, [0.5 * (start[a] + start[b]) for a, b in VIRTUAL_POINTS.values()]])
        initial = gtsam.Values()
        for key in keys:
            initial.insertPoint3(int(key), points[key])
        result = gtsam.LevenbergMarquardtOptimizer(graph, initial, self._params).optimize()
        index = (3 * keys[:, None] + np.arange(3)).ravel()
        information[np.ix_(index, index)] = graph.linearize(result).hessian(ordering)[0]
        solved = np.zeros((NUM_JOINTS, 3))
        joints = keys < NUM_JOINTS
        solved[keys[joints]] = gtsam.utilities.extractPoint3(result)[joints]   # rows in key order
        return solved


class PassThrough:
    """No skeleton model (the --no-skeleton-model ablation): the triangulation goes out unchanged."""

    def fit(self, joints, cov, conf, prior_joints=None, prior_cov=None, prior_conf=None, bones=None) -> Skeletons:
        """Same signature as SkeletonModel.fit; the prediction and the bones are ignored."""
        _check_shapes(joints, cov, conf, "triangulated")
        return Skeletons(np.asarray(joints, dtype=np.float64), np.asarray(cov, dtype=np.float64),
                         np.asarray(conf, dtype=np.float64))


SOLVERS = ("numpy", "gtsam")


def make_skeleton_model(enabled: bool = True, iterations: int = 5, solver: str = "numpy", motion_prior: bool = True,
                        motion_fusion: str = "intersection"):
    """The configured model (config skeleton_model.enabled, .iterations, .solver, .motion_prior,
    .motion_fusion): PassThrough when disabled; else the compiled Gauss-Newton ("numpy": ``skeleton_batched``,
    the faster, the default) or gtsam's Levenberg-Marquardt per person (the reference)."""
    if not enabled:
        return PassThrough()
    if solver == "gtsam":
        return SkeletonModel(iterations=iterations, motion_prior=motion_prior, motion_fusion=motion_fusion)
    if solver == "numpy":
        from .skeleton_batched import BatchedSkeletonModel
        return BatchedSkeletonModel(iterations=iterations, motion_prior=motion_prior, motion_fusion=motion_fusion)
    raise ValueError(f"skeleton_model.solver is {solver!r}: expected one of {', '.join(SOLVERS)}")
