"""The geometric twin: reproducible, and consistent with the measurement model."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_twin, teach_poses

from uscald.errors import NoEchoError
from uscald.identification.exact import build_model
from uscald.identification.model import IdentificationOptions


def _observe_all(twin, cell):  # type: ignore[no-untyped-def]
    return [twin.observe(twin.teach(q, f), f) for q, f in teach_poses(cell)]


def test_same_seed_same_readings(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    a = _observe_all(make_twin(robot, block, mount, 7, "realistic"), cell)
    b = _observe_all(make_twin(robot, block, mount, 7, "realistic"), cell)
    c = _observe_all(make_twin(robot, block, mount, 8, "realistic"), cell)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.joints_deg, y.joints_deg) and x.water_path_mm == y.water_path_mm
    assert any(x.water_path_mm != z.water_path_mm for x, z in zip(a, c, strict=True))


def _truth_vector(robot, mount, twin, obs):  # type: ignore[no-untyped-def]
    """The hidden truth as the solver's parameter vector. The face's along-beam error
    cannot be told from the planes' offsets, so it moves them (docs/method.md)."""
    t = twin.truth
    opts = IdentificationOptions(estimate_squint_out_of_plane=True)
    model = build_model(robot, mount, t.block, obs, opts)
    x = np.zeros(len(model.layout))
    x[:6] = np.radians(t.offsets_deg)
    along = float(t.mount.beam @ t.face_error_mm)
    for k in sorted(set(o.face for o in obs)):
        x[model.layout.index[f"face_{k}_offset"]] = t.block.face_offsets_mm[k] + along
    x[model.layout.index["squint_in_plane"]] = np.radians(t.squint_deg[0])
    x[model.layout.index["squint_out_of_plane"]] = np.radians(t.squint_deg[1])
    x[model.layout.index["sound_speed_scale"]] = 1.0 / twin.sound_speed_ratio
    return model, x


def test_noise_free_observations_fit_the_model_at_the_truth(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    """The twin's echo search and the solver's residuals agree on the physics: at the
    hidden truth every residual vanishes."""
    twin = make_twin(robot, block, mount, 3, "none")
    obs = _observe_all(twin, cell)
    model, x = _truth_vector(robot, mount, twin, obs)
    r = model.physical_residuals(x)
    assert np.max(np.abs(r[:, :2])) < 1e-9  # deg
    assert np.max(np.abs(r[:, 2])) < 1e-9  # mm


def test_realistic_noise_is_of_the_stated_size(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    """At the truth, the residuals of realistic observations show the profile's sigmas:
    0.01 deg of incidence per tangent; 0.01 mm distance with 0.01 mm repeatability
    along the normal, 0.014 mm together (plus the encoder quantum, negligible)."""
    twin = make_twin(robot, block, mount, 5, "realistic")
    taught = [(twin.teach(q, f), f) for q, f in teach_poses(cell)]
    obs = [twin.observe(q, f) for _ in range(150) for q, f in taught]
    model, x = _truth_vector(robot, mount, twin, obs)
    r = model.physical_residuals(x)
    assert 0.0088 < r[:, 0].std() < 0.0112
    assert 0.0088 < r[:, 1].std() < 0.0112
    assert 0.0125 < r[:, 2].std() < 0.0158
    assert abs(r[:, 2].mean()) < 0.003


def test_no_echo_off_range(robot, block, mount, cell) -> None:  # type: ignore[no-untyped-def]
    twin = make_twin(robot, block, mount, 1, "none")
    q, f = teach_poses(cell)[0]
    q_far = np.array(q, dtype=float)
    q_far[1] -= 15.0  # pulls the arm back: water path far beyond 150 mm
    with pytest.raises(NoEchoError, match=r"outside the transducer's range|misses the face"):
        twin.observe(q_far, f)
