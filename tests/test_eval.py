"""`coplanar eval` against evo (the reference implementation) on GT-vs-perturbed-GT pairs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.core.trajectory import PoseTrajectory3D
from scipy.spatial.transform import Rotation

from coplanar import cli
from coplanar.shared import datasets, metrics
from coplanar.shared.sim import room_spec
from coplanar.shared.sim import trajectories as sim_traj


def perturbed(T: np.ndarray, rng: np.random.Generator, sigma_t: float, sigma_r_deg: float,
              scale: float = 1.0, frame: np.ndarray | None = None) -> np.ndarray:
    """A drifting copy of a trajectory (random-walk errors), scaled and re-framed like SLAM output."""
    n = len(T)
    dt = np.cumsum(rng.normal(0, sigma_t, (n, 3)), axis=0)
    dr = Rotation.from_rotvec(np.cumsum(rng.normal(0, np.radians(sigma_r_deg), (n, 3)), axis=0)).as_matrix()
    out = np.array(T, float, copy=True)
    out[:, :3, :3] = dr @ T[:, :3, :3]
    out[:, :3, 3] = (T[:, :3, 3] + dt) * scale
    if frame is not None:
        out = frame @ out
    return out


def _evo(t, T) -> PoseTrajectory3D:
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    return PoseTrajectory3D(positions_xyz=T[:, :3, 3], orientations_quat_wxyz=q[:, [3, 0, 1, 2]], timestamps=t)


def _evo_stats(metric) -> dict:
    s = metric.get_all_statistics()
    return {k: s[k] for k in ("rmse", "mean", "median", "std", "min", "max")}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("traj")
    t, gt = sim_traj.poses(room_spec("room-b", trajectory="handheld", frames=240))
    rng = np.random.default_rng(5)
    frame = np.eye(4)
    frame[:3, :3] = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    frame[:3, 3] = [0.4, -1.0, 2.0]
    est = perturbed(gt, rng, 0.002, 0.05, scale=0.37, frame=frame)
    # The estimate's clock jitters by a few ms and drops a few frames, as a real tracker's does.
    est_t = t + rng.uniform(-0.004, 0.004, len(t))
    keep = np.ones(len(t), bool)
    keep[[17, 18, 100, 201]] = False
    datasets.write_tum(d / "gt.txt", t, gt)
    datasets.write_tum(d / "est.txt", est_t[keep], est[keep])
    return d


@pytest.mark.parametrize("align", metrics.ALIGNMENTS)
def test_eval_agrees_with_evo(pair, align, tmp_path, capsys):
    out = tmp_path / "e.json"
    assert cli.main(["eval", str(pair / "est.txt"), str(pair / "gt.txt"), "--align", align, "--json", str(out),
                     "--plot", str(tmp_path / "p.png")]) == 0
    printed = capsys.readouterr().out
    for row in ("RMSE", "Mean", "Median", "Max", "S.D."):
        assert row in printed
    ours = json.loads(out.read_text())
    assert (tmp_path / "p.png").stat().st_size > 10_000

    gt_t, gt = datasets.read_groundtruth(pair / "gt.txt")
    est_t, est = datasets.read_groundtruth(pair / "est.txt")
    ref, e = sync.associate_trajectories(_evo(gt_t, gt), _evo(est_t, est), max_diff=0.02)
    assert ours["pairs"] == ref.num_poses == len(gt_t) - 4
    if align != "none":
        e.align(ref, correct_scale=(align == "sim3"))
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    rpe_t = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=1, delta_unit=evo_metrics.Unit.frames)
    rpe_t.process_data((ref, e))
    rpe_r = evo_metrics.RPE(evo_metrics.PoseRelation.rotation_angle_deg, delta=1,
                            delta_unit=evo_metrics.Unit.frames)
    rpe_r.process_data((ref, e))
    for key, m in (("ate_m", ape), ("rpe_trans_m", rpe_t), ("rpe_rot_deg", rpe_r)):
        theirs = _evo_stats(m)
        for stat, v in theirs.items():
            assert ours[key][stat] == pytest.approx(v, abs=1e-6, rel=1e-9), (key, stat)
    if align == "sim3":
        assert ours["scale"] == pytest.approx(1 / 0.37, rel=0.05)


def test_per_second_rpe_matches_evo_all_pairs_on_regular_stamps():
    t, gt = sim_traj.poses(room_spec("room-a", trajectory="orbit", frames=150))
    est = perturbed(gt, np.random.default_rng(2), 0.001, 0.03)
    ev = metrics.evaluate(t, gt, t, est, align="se3")
    ref, e = _evo(t, gt), _evo(t, est)
    e.align(ref)
    m = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=30, delta_unit=evo_metrics.Unit.frames,
                        all_pairs=True)
    m.process_data((ref, e))
    for stat, v in _evo_stats(m).items():
        assert getattr(ev.rpe_trans_per_second, stat) == pytest.approx(v, abs=1e-6)


def test_perfect_estimate_has_zero_error_and_unit_scale():
    t, gt = sim_traj.poses(room_spec("room-c", trajectory="walk-in", frames=90))
    frame = np.eye(4)
    frame[:3, :3] = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    est = frame @ gt
    est[:, :3, 3] *= 2.5
    ev = metrics.evaluate(t, gt, t, est, align="sim3")
    assert ev.scale == pytest.approx(0.4)
    assert ev.ate.max < 1e-9 and ev.rpe_trans.max < 1e-9 and ev.rpe_rot.max < 1e-6
    assert metrics.evaluate(t, gt, t, est, align="se3").ate.rmse > 0.1


def test_eval_reports_bad_files_in_one_sentence(tmp_path, capsys):
    good = tmp_path / "g.txt"
    t, gt = sim_traj.poses(room_spec("room-a", frames=10))
    datasets.write_tum(good, t, gt)
    bad = tmp_path / "b.txt"
    bad.write_text("0.0 1 2 3\n")
    assert cli.main(["eval", str(bad), str(good)]) == 2
    assert "has 4 values, not 8" in capsys.readouterr().err
    assert cli.main(["eval", str(tmp_path / "missing.txt"), str(good)]) == 2
    assert "does not exist" in capsys.readouterr().err
    far = tmp_path / "f.txt"
    datasets.write_tum(far, t + 100.0, gt)
    assert cli.main(["eval", str(far), str(good)]) == 2
    assert "matched in time" in capsys.readouterr().err
