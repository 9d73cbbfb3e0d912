"""psi <-> kPa conversions: the one place where pressure units change."""

import numpy as np
import pytest

from mimo_cmp.units import KPA_PER_PSI, kpa_to_psi, psi_to_kpa


def test_one_psi_in_kpa():
    # 1 psi = 6.894757 kPa as printed in PLANT.md (7 significant digits -> 1e-6 kPa)
    assert psi_to_kpa(1.0) == pytest.approx(6.894757, abs=1e-6)
    assert kpa_to_psi(6.894757) == pytest.approx(1.0, abs=1e-6)
    assert KPA_PER_PSI == pytest.approx(6.894757, abs=1e-6)


@pytest.mark.parametrize("value", [0.0, 0.5, 3.5, -2.0, 1e3], ids=["zero", "half", "preinflate", "negative", "large"])
def test_scalar_round_trip_is_a_float(value):
    kpa = psi_to_kpa(value)
    assert isinstance(kpa, float)
    assert isinstance(kpa_to_psi(kpa), float)
    # one multiply and one divide: a few ulp
    assert kpa_to_psi(kpa) == pytest.approx(value, rel=1e-15, abs=1e-15)
    assert psi_to_kpa(kpa_to_psi(value)) == pytest.approx(value, rel=1e-15, abs=1e-15)


@pytest.mark.parametrize(
    "arr",
    [np.array([0.5, 1.0, 1.5, 2.0]), np.arange(12.0).reshape(3, 4), [0.0, 3.5]],
    ids=["zones", "batch", "list"],
)
def test_array_round_trip_keeps_shape(arr):
    kpa = psi_to_kpa(arr)
    assert isinstance(kpa, np.ndarray)
    assert kpa.shape == np.shape(arr)
    # elementwise the same factor as the scalar path (exact: same operation)
    np.testing.assert_array_equal(kpa, np.asarray(arr, dtype=float) * KPA_PER_PSI)
    back = kpa_to_psi(kpa)
    assert back.shape == np.shape(arr)
    np.testing.assert_allclose(back, arr, rtol=1e-15, atol=1e-15)


def test_integer_input_is_converted_to_float():
    assert psi_to_kpa(2) == pytest.approx(2 * 6.894757, abs=2e-6)
    np.testing.assert_allclose(psi_to_kpa(np.array([1, 2])), [6.894757, 13.789515], atol=2e-6)
