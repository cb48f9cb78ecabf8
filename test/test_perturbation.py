"""arm_sim.perturbation: the changed plant's parameters, validation, JSON round trip."""

import json
import math

import numpy as np
import pytest

from arm_sim import ArmParams, make_target_sets, rollout
from arm_sim.perturbation import PlantChange, parse_change, payload_inertia_terms
from arm_sim.plant import mass_matrix, start_state


def test_identity_returns_the_base():
    p = ArmParams()
    assert PlantChange().is_identity
    assert PlantChange().apply(p) is p


def test_payload_moves_mass_centre_and_inertia():
    p = ArmParams()
    c = PlantChange(payload_kg=0.5)
    p2 = c.apply(ArmParams())
    assert p2.m2 == pytest.approx(1.6)
    assert p2.s2 == pytest.approx((1.1 * 0.16 + 0.5 * 0.33) / 1.6)
    assert p2.i2 == pytest.approx(0.045 + 0.5 * 0.33 ** 2)
    # The inertia constants move linearly with the payload (what identification relies on).
    k0, k1 = np.array(ArmParams().inertia_constants), np.array(p2.inertia_constants)
    np.testing.assert_allclose(k1 - k0, 0.5 * payload_inertia_terms(ArmParams()), rtol=1e-12)


def test_payload_equals_a_point_mass_at_the_hand():
    """M(q) of the loaded arm = the arm's + the point mass's m J^T J at the hand."""
    p = ArmParams()
    mp = 0.8
    p2 = PlantChange(payload_kg=mp).apply(p)
    rng = np.random.default_rng(0)
    q = rng.uniform([-0.5, 0.1], [2.4, 2.7], size=(20, 2))
    from arm_sim.plant import jacobian
    jac = jacobian(p, q)
    expected = mass_matrix(p, q) + mp * np.einsum("bki,bkj->bij", jac, jac)
    np.testing.assert_allclose(mass_matrix(p2, q), expected, rtol=1e-12, atol=1e-14)


def test_force_and_damping_scales():
    p = ArmParams()
    s = (1.0, 1.0, 0.5, 1.0, 1.0, 2.0)
    p2 = PlantChange(force_scale=s, damping_scale=2.0).apply(p)
    np.testing.assert_allclose(p2.f_max_array, p.f_max_array * np.array(s))
    np.testing.assert_allclose(p2.damping_array, 2.0 * p.damping_array)
    assert p2.m2 == p.m2 and p2.i2 == p.i2


def test_a_heavier_arm_moves_slower_under_the_same_commands():
    p = ArmParams()
    u = np.full((1, 6), 0.0)
    u[0, 0] = 0.3
    from arm_sim.plant import control_step
    s0 = s1 = start_state(p)
    p1 = PlantChange(payload_kg=1.0).apply(p)
    for _ in range(10):
        s0 = control_step(p, s0, u)
        s1 = control_step(p1, s1, u)
    assert abs(s1.qd[0, 0]) < abs(s0.qd[0, 0])


@pytest.mark.parametrize("kwargs, words", [
    ({"payload_kg": -0.1}, "payload_kg"),
    ({"payload_kg": math.nan}, "payload_kg"),
    ({"payload_kg": 1e3}, "payload_kg"),
    ({"damping_scale": -1.0}, "damping_scale"),
    ({"damping_scale": math.inf}, "damping_scale"),
    ({"force_scale": (1.0,) * 5}, "6 values"),
    ({"force_scale": (1.0, 1.0, -0.5, 1.0, 1.0, 1.0)}, "elbow_flexor"),
    ({"force_scale": (1.0, 1.0, 1.0, 1.0, 1.0, math.nan)}, "biarticular_extensor"),
    ({"force_scale": "abc"}, "6 numbers"),
    ({"payload_kg": "heavy"}, "numbers"),
])
def test_bad_values_are_refused_clearly(kwargs, words):
    with pytest.raises(ValueError, match=words):
        PlantChange(**kwargs)


def test_json_round_trip():
    c = PlantChange(payload_kg=0.5, force_scale=(1, 0.5, 1, 1, 1, 1), damping_scale=2)
    text = c.to_json()
    assert PlantChange.from_json(text) == c
    assert PlantChange.from_dict(json.loads(text)) == c
    assert PlantChange.from_vector(c.vector()) == c
    assert json.loads(text)["class"] == "PlantChange"


@pytest.mark.parametrize("text, words", [
    ('{"payload_kg": 1, "mass": 2}', "unknown PlantChange keys"),
    ('{"class": "ArmParams"}', "not PlantChange"),
    ('{"version": 99}', "newer"),
    ("{not json", "JSON"),
    ("[1, 2]", "JSON object"),
])
def test_bad_json_is_refused(text, words):
    with pytest.raises(ValueError, match=words):
        PlantChange.from_json(text)


def test_parse_change():
    assert parse_change("") == PlantChange()
    assert parse_change("none") == PlantChange()
    assert parse_change("payload=1") == PlantChange(payload_kg=1.0)
    assert parse_change("damping=2, elbow_flexor=0.5") == PlantChange(
        damping_scale=2.0, force_scale=(1, 1, 0.5, 1, 1, 1))
    assert parse_change("muscle0=0.5").force_scale[0] == 0.5
    assert parse_change(PlantChange(payload_kg=0.3).to_json()) == PlantChange(payload_kg=0.3)
    for bad, words in (("payload", "key=value"), ("payload=x", "not a number"), ("weight=2", "unknown key"),
                       ("muscle7=0.5", "unknown key"), ("payload=-1", "payload_kg")):
        with pytest.raises(ValueError, match=words):
            parse_change(bad)


def test_describe():
    assert PlantChange().describe() == "no change"
    assert PlantChange(payload_kg=0.5, damping_scale=2).describe() == "payload 0.5 kg, damping x2"


def test_changed_params_are_valid_arm_params_and_roll_out():
    p = ArmParams()
    p2 = PlantChange(payload_kg=1.0, force_scale=(0.5,) + (1.0,) * 5, damping_scale=2).apply(p)
    assert ArmParams.from_dict(p2.to_dict()) == p2
    L = make_target_sets(p)["L"][:3]
    res = rollout(p2, lambda s, t, r, k: np.full((s.batch, 6), 0.05), L, max_steps=5)
    assert np.all(np.isfinite(res.J))
