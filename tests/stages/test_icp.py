"""Point-to-point ICP, the scan-matching peer of angular-constraint alignment: the SVD rigid fit, ICP
recovering a known rigid offset, model alignment by ICP, unpaired scans, parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ring_models import circle_model
from stages.align import fit_rigid_motion, pose_errors
from stages.errors import InputError, ParameterError
from stages.icp import IcpParams, icp, icp_align, rigid_fit


def rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def test_rigid_fit_recovers_a_rotation_and_translation() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 2))
    R0, t0 = rot(0.7), np.array([0.3, -1.2])
    R, t = rigid_fit(src, src @ R0.T + t0)
    assert np.allclose(R, R0) and np.allclose(t, t0)


def test_rigid_fit_never_returns_a_reflection() -> None:
    src = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [1.0, 3.0]])
    R, _ = rigid_fit(src, src * [-1, 1])                        # the best fit would be a mirror
    assert np.linalg.det(R) == pytest.approx(1.0)
    with pytest.raises(InputError, match="two"):
        rigid_fit(src, src[:3])


def test_icp_recovers_a_known_rigid_offset() -> None:
    # an L-shaped corner and an arc, irregularly sampled: no sliding direction, no aliasing
    rng = np.random.default_rng(4)
    a, b = np.sort(rng.uniform(0, 0.6, 60)), np.sort(rng.uniform(0, math.pi / 2, 40))
    target = np.concatenate([np.c_[a, 0 * a], np.c_[0 * a, a], np.c_[0.6 + 0.2 * np.sin(b), 0.2 - 0.2 * np.cos(b)]])
    R0, t0 = rot(0.05), np.array([0.03, -0.02])
    source = (target - t0) @ R0                                 # target = R0 source + t0
    fit = icp(source, target)
    assert fit.converged and fit.rms < 1e-9
    assert np.allclose(fit.R, R0, atol=1e-9) and np.allclose(fit.t, t0, atol=1e-9)
    assert np.allclose(fit.motion, [t0[0], t0[1], 0.05])


def test_icp_align_recovers_one_offset_scan() -> None:
    # translations only: ICP's rotations are fitted about the point cloud, and a small error there
    # swings the laser, 1.2 m away, by centimetres (what the benchmark measures)
    truth = circle_model("dell-box", n=24)[0]
    P = truth.poses.copy()
    P[5, :2] += (0.03, -0.02)
    res = icp_align(truth.with_poses(P), IcpParams(gauge="first", rotation=False))
    assert np.array_equal(res.model.poses[0], P[0])
    assert np.linalg.norm(res.model.poses[5, :2] - truth.poses[5, :2]) < 0.015
    err, _ = pose_errors(res.model.poses, truth.poses)
    assert np.median(err) < 0.01
    assert res.n_registrations == 23 * 3 and res.n_unpaired == 0


def test_icp_align_gauge_keeps_the_initial_frame() -> None:
    truth = circle_model("recycle-bin", n=8, seed=1)[0]
    rng = np.random.default_rng(1)
    noisy = truth.with_poses(truth.poses + np.c_[rng.normal(0, 0.04, (8, 2)), np.zeros(8)])
    res = icp_align(noisy, IcpParams(rotation=False))
    g = fit_rigid_motion(res.model.poses, noisy.poses)
    assert np.linalg.norm(g[:2]) < 0.03 and abs(g[2]) < 0.01
    # translations only: every heading turned by the gauge's one rotation, no more
    turn = (res.model.poses[:, 2] - noisy.poses[:, 2] + math.pi) % (2 * math.pi) - math.pi
    assert np.allclose(turn, turn[0]) and abs(turn[0]) < 0.01


def test_a_scan_far_from_the_model_is_unpaired_and_keeps_its_pose() -> None:
    truth = circle_model("dell-box", n=4)[0]
    P = truth.poses.copy()
    P[2, :2] += (3.0, 0.0)
    res = icp_align(truth.with_poses(P), IcpParams(sweeps=0, gauge="first"))
    assert res.n_unpaired >= 1
    assert np.allclose(res.model.poses[2], P[2])


def test_parameters_are_validated() -> None:
    with pytest.raises(ParameterError, match="mode = 'chain' is unknown; valid: accumulate, pairwise"):
        IcpParams(mode="chain")
    with pytest.raises(ParameterError, match="max_correspondence"):
        IcpParams(max_correspondence=0.0)


def test_icp_with_exactly_the_minimum_of_pairs_fits() -> None:
    target = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.7]])
    fit = icp(target - [0.02, -0.01], target, IcpParams(min_correspondences=3))
    assert fit.n_pairs == 3 and fit.converged and np.allclose(fit.t, [0.02, -0.01])


def test_icp_rms_is_the_root_mean_square_of_the_final_pairs() -> None:
    # translations only: the best shift is 0, the residuals 0.01, −0.02, 0.01 m
    target = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    source = target + [[0.0, 0.01], [0.0, -0.02], [0.0, 0.01]]
    fit = icp(source, target, IcpParams(rotation=False))
    assert fit.converged and np.allclose(fit.t, 0.0, atol=1e-12)
    assert fit.rms == pytest.approx(math.sqrt((1e-4 + 4e-4 + 1e-4) / 3))


def test_icp_stops_on_the_largest_move_and_counts_its_iterations() -> None:
    # a turn of 0.02 rad about the first point moves the others 0, 0.02, 0.04 and 0.02 m: the first
    # iteration moves a point 4 cm, more than the 3 cm tolerance (the mean move is 2 cm)
    target = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    source = target @ rot(0.02)                                 # target = R(0.02) source
    one = icp(source, target, IcpParams(tolerance=0.03, max_iterations=1))
    assert one.iterations == 1 and not one.converged and np.allclose(one.R, rot(0.02))
    two = icp(source, target, IcpParams(tolerance=0.03, max_iterations=2))
    assert two.iterations == 2 and two.converged


def test_pairwise_mode_registers_each_scan_against_the_previous_one() -> None:
    # scan 3 moved 3 m away: pairwise, scan 3 finds nothing of scan 2 and scan 4 nothing of scan 3, so
    # both keep their poses; accumulating, scan 4 pairs with scans 0-2 and moves
    truth = circle_model("dell-box", n=8)[0]
    P = truth.poses.copy()
    P[3, :2] += (3.0, 0.0)
    res = icp_align(truth.with_poses(P), IcpParams(mode="pairwise", sweeps=0, gauge="first", rotation=False))
    assert res.n_registrations == 7 and res.n_unpaired == 2
    assert np.array_equal(res.model.poses[3], P[3]) and np.array_equal(res.model.poses[4], P[4])
    acc = icp_align(truth.with_poses(P), IcpParams(sweeps=0, gauge="first", rotation=False))
    assert acc.n_unpaired == 1 and not np.array_equal(acc.model.poses[4], P[4])
