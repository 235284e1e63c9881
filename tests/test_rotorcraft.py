"""The plant: matrices against a hand-built reference, sampling, validation."""

import jax
import numpy as np
import pytest

from rfjax import rotorcraft
from rfjax.rotorcraft import PARAM_NAMES, PARAM_RANGES, RotorcraftParams


def reference_matrices(p: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (5) typed out block by block from the paper's eqs. (1)-(4), positions as outputs."""
    A = np.zeros((12, 12))
    B = np.zeros((12, 4))
    for k, axis in enumerate("xy"):
        o = 4 * k
        A[o, o + 1] = 1
        A[o + 1, o], A[o + 1, o + 1] = p[f"a1{axis}"], p[f"a2{axis}"]
        A[o + 2, o + 3] = 1
        A[o + 3, o], A[o + 3, o + 2], A[o + 3, o + 3] = p[f"a3{axis}"], p[f"a4{axis}"], p[f"a5{axis}"]
        B[o + 1, k] = p[f"b{axis}"]
    for k, axis in ((2, "z"), (3, "psi")):
        o = 8 + 2 * (k - 2)
        A[o, o + 1] = 1
        A[o + 1, o], A[o + 1, o + 1] = p[f"a1{axis}"], p[f"a2{axis}"]
        B[o + 1, k] = p[f"b{axis}"]
    C = np.zeros((4, 12))
    C[0, 2] = C[1, 6] = C[2, 8] = C[3, 10] = 1
    return A, B, C


def test_matrices_match_hand_built_reference():
    params = rotorcraft.sample(jax.random.PRNGKey(0), 3, 5)
    A, B, C = rotorcraft.matrices(params)
    assert A.shape == (3, 5, 12, 12) and B.shape == (3, 5, 12, 4) and C.shape == (3, 5, 4, 12)
    for d in range(3):
        for f in range(5):
            p = {name: float(getattr(params, name)[d, f]) for name in PARAM_NAMES}
            A_ref, B_ref, C_ref = reference_matrices(p)
            np.testing.assert_array_equal(A[d, f], A_ref)
            np.testing.assert_array_equal(B[d, f], B_ref)
            np.testing.assert_array_equal(C[d, f], C_ref)


def test_outputs_are_positions_and_yaw():
    _, _, C = rotorcraft.matrices(rotorcraft.paper_followers())
    picked = [rotorcraft.STATE_NAMES[j] for j in np.argmax(np.asarray(C[0]), axis=1)]
    assert picked == ["p_x", "p_y", "p_z", "psi"]


def test_paper_followers_are_heterogeneous_and_valid():
    params = rotorcraft.paper_followers()
    rotorcraft.validate(params)
    values = np.asarray(params.stack())
    assert values.shape == (5, 18)
    assert len({tuple(row) for row in values}) == 5
    # The payload slows the loaded quadrotor: all its airframe terms are divided by 1.5.
    i = PARAM_NAMES.index("bx")
    assert values[4, i] == pytest.approx(values[1, i] / 1.5)


def test_sample_is_seeded_inside_the_box_and_chunk_independent():
    key = jax.random.PRNGKey(42)
    a = rotorcraft.sample(key, 64, 5)
    b = rotorcraft.sample(key, 64, 5)
    np.testing.assert_array_equal(a.stack(), b.stack())
    rotorcraft.validate(a)
    values = np.asarray(a.stack())
    for j, name in enumerate(PARAM_NAMES):
        low, high = PARAM_RANGES[name]
        assert np.all((values[..., j] >= low) & (values[..., j] <= high)), name
    # Any slice of draws regenerates on its own (what chunked sweeps rely on).
    part, config = rotorcraft.sample_draws(key, np.arange(10, 20), 5)
    np.testing.assert_array_equal(part.stack(), values[10:20])
    assert set(np.unique(np.asarray(config))) <= set(range(len(rotorcraft.CONFIG_NAMES)))
    # Heterogeneous: draws differ from one another.
    assert np.std(values[..., PARAM_NAMES.index("a1x")]) > 1.0


@pytest.mark.parametrize(
    "name, value, message",
    [("bx", 0.0, "bx"), ("a2y", 0.5, "a2y"), ("a3x", 40.0, "a3x"), ("a1z", np.nan, "non-finite")],
)
def test_validate_names_the_bad_parameter(name, value, message):
    values = np.asarray(rotorcraft.paper_followers().stack()).copy()
    values[2, PARAM_NAMES.index(name)] = value
    with pytest.raises(ValueError, match=message):
        rotorcraft.validate(RotorcraftParams.from_array(values))


def test_bad_configuration_and_payload_rejected():
    with pytest.raises(ValueError, match="config"):
        rotorcraft.nominal("blimp")
    with pytest.raises(ValueError, match="payload"):
        rotorcraft.nominal("quadrotor", 2.0)
