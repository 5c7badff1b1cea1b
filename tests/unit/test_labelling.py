"""Marker-to-body labelling: recognition from the templates' distances alone, tracking by
prediction, missing markers, ghosts, and templates that cannot be told apart."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planner.labelling import MarkerTemplate, label, template_ambiguity
from planner.registration import DegenerateError
from simulators.camera_rig import default_template

TEMPLATES = [MarkerTemplate(f"B{i}", default_template(i)) for i in range(7)]


def scene(seed: int, noise: float = 2e-4, ghosts: int = 3, drop: tuple[int, ...] = ()):
    rng = np.random.default_rng(seed)
    poses = {t.name: (Rotation.random(random_state=seed * 10 + k).as_matrix(),
                      np.array([0.25 * k - 0.75, rng.uniform(-0.3, 0.3), rng.uniform(0.2, 0.6)]))
             for k, t in enumerate(TEMPLATES)}
    points, owner = [], []
    for t in TEMPLATES:
        R, p = poses[t.name]
        for k, m in enumerate(t.markers):
            points.append(R @ m + p + rng.normal(0, noise, 3))
            owner.append((t.name, k))
    points += list(rng.uniform([-1, -0.4, 0.1], [1, 0.4, 0.7], (ghosts, 3)))
    owner += [("ghost", -1)] * ghosts
    keep = [i for i in range(len(points)) if i not in drop]
    order = rng.permutation(len(keep))
    return np.array(points)[keep][order], [owner[keep[i]] for i in order], poses


def test_default_templates_are_asymmetric_and_unlike_each_other() -> None:
    for t in TEMPLATES:
        assert template_ambiguity(t) > 4e-3
    signatures = [np.sort(t.distances[np.triu_indices(4, 1)]) for t in TEMPLATES]
    for i in range(len(signatures)):
        for j in range(i + 1, len(signatures)):
            assert np.abs(signatures[i] - signatures[j]).max() > 5e-3


@pytest.mark.parametrize("seed", range(4))
def test_recognition_labels_every_body_and_leaves_the_ghosts(seed: int) -> None:
    points, owner, poses = scene(seed)
    out = label(points, TEMPLATES)
    assert set(out) == {t.name for t in TEMPLATES}
    for name, found in out.items():
        for k, index in enumerate(found.indices):
            assert owner[index] == (name, k)
        R, p = poses[name]
        assert np.linalg.norm(found.fit.t - p) < 1e-3
        assert np.degrees(Rotation.from_matrix(found.fit.R @ R.T).magnitude()) < 1.0
    used = {i for f in out.values() for i in f.indices}
    assert all(owner[i][0] == "ghost" for i in set(range(len(points))) - used)


def test_a_body_missing_one_marker_is_still_found_from_three() -> None:
    points, _, _ = scene(5, drop=(0, 6))  # B0 marker 0, B1 marker 2
    out = label(points, TEMPLATES)
    assert out["B0"].fit.markers == 3 and (out["B0"].indices == -1).sum() == 1
    assert out["B1"].fit.markers == 3


def test_a_body_with_two_markers_is_not_found() -> None:
    points, _, _ = scene(6, ghosts=0, drop=(0, 1))
    assert "B0" not in label(points, TEMPLATES)


def test_tracking_by_prediction_agrees_with_recognition_and_survives_motion() -> None:
    points, _, poses = scene(8)
    moved = {n: (R, p - np.array([0.01, 0.0, 0.0])) for n, (R, p) in poses.items()}  # 10 mm stale
    tracked = label(points, TEMPLATES, predictions=moved)
    recognised = label(points, TEMPLATES)
    for name in recognised:
        np.testing.assert_array_equal(tracked[name].indices, recognised[name].indices)
        np.testing.assert_allclose(tracked[name].fit.t, recognised[name].fit.t, atol=1e-9)


def test_a_wrong_prediction_falls_back_to_recognition() -> None:
    points, _, poses = scene(9)
    wrong = {n: (R, p + np.array([0.5, 0.0, 0.0])) for n, (R, p) in poses.items()}
    out = label(points, TEMPLATES, predictions=wrong)
    assert set(out) == {t.name for t in TEMPLATES}
    for name, found in out.items():
        assert np.linalg.norm(found.fit.t - poses[name][1]) < 1e-3


def test_a_template_must_fix_a_pose() -> None:
    with pytest.raises(DegenerateError):
        MarkerTemplate("line", np.array([[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0]]))
    with pytest.raises(DegenerateError):
        MarkerTemplate("two", np.array([[0, 0, 0], [0.05, 0, 0]]))
