"""Contract test: every timing profile in the family behaves as the planner assumes."""

import numpy as np
import pytest

from firmware_sim.profiles import PROFILES, Hermite5, TimingProfile, get_profile

MEMBERS = sorted(PROFILES.values(), key=lambda p: p.name)
TAU = np.linspace(0.0, 1.0, 20001)


@pytest.mark.parametrize("profile", MEMBERS, ids=lambda p: p.name)
class TestProfileContract:
    def test_is_a_family_member(self, profile: TimingProfile) -> None:
        assert isinstance(profile, TimingProfile)
        assert get_profile(profile.name) is profile

    def test_end_values_and_rest_at_both_ends(self, profile: TimingProfile) -> None:
        s0, d0, dd0, _ = profile.derivatives(0.0)
        s1, d1, dd1, _ = profile.derivatives(1.0)
        assert s0 == pytest.approx(0.0, abs=1e-15)
        assert s1 == pytest.approx(1.0, abs=1e-15)
        for v in (d0, dd0, d1, dd1):
            assert v == pytest.approx(0.0, abs=1e-12)

    def test_monotone_between_zero_and_one(self, profile: TimingProfile) -> None:
        s, ds, _, _ = profile.derivatives_array(TAU)
        assert np.all(ds >= -1e-12)
        assert np.all((s >= -1e-15) & (s <= 1.0 + 1e-15))

    def test_declared_bounds_hold_and_are_tight(self, profile: TimingProfile) -> None:
        _, d1, d2, d3 = profile.derivatives_array(TAU)
        for got, bound in zip((d1, d2, d3), profile.derivative_bounds, strict=True):
            peak = np.max(np.abs(got))
            assert peak <= bound * (1 + 1e-12)
            assert peak >= bound * (1 - 1e-6)  # a loose bound would waste time in proofs

    def test_derivatives_match_finite_differences(self, profile: TimingProfile) -> None:
        h = 1e-6
        for tau in np.linspace(0.05, 0.95, 7):
            lo, hi = profile.derivatives(tau - h), profile.derivatives(tau + h)
            mid = profile.derivatives(tau)
            for k in range(3):
                assert (hi[k] - lo[k]) / (2 * h) == pytest.approx(mid[k + 1], rel=1e-5, abs=1e-5)

    def test_array_path_agrees_with_scalar_path(self, profile: TimingProfile) -> None:
        tau = np.linspace(0.0, 1.0, 101)
        arr = np.stack(profile.derivatives_array(tau), axis=1)
        ref = np.array([profile.derivatives(float(x)) for x in tau])
        np.testing.assert_allclose(arr, ref, rtol=0, atol=1e-12)


def test_unknown_profile_names_the_known_ones() -> None:
    with pytest.raises(KeyError, match="cycloid"):
        get_profile("bang_bang")


def test_base_array_default_loops_over_scalar_method() -> None:
    class Linear(TimingProfile):
        name = "linear-test"

        def derivatives(self, tau: float) -> tuple[float, float, float, float]:
            return tau, 1.0, 0.0, 0.0

    s, d1, _, _ = Linear().derivatives_array(np.array([0.0, 0.5]))
    assert s.tolist() == [0.0, 0.5] and d1.tolist() == [1.0, 1.0]


# Hermite5 (map version 5): a family member with parameters, the same contract except rest at
# the ends (it meets its given end rates instead) and bounds that are rigorous, not tight
RATES = [
    (0.0, 0.0, 0.0, 0.0),  # the minimum-jerk quintic
    (0.0, 2.0, 2.0, 2.0),
    (1.2, 0.3, 0.8, -0.1),
    (0.9, -0.2, 1.1, 0.2),
    (2.0, -2.0, 0.0, -2.0),  # s' touches 0 at the end (a phase braking to rest)
]


@pytest.mark.parametrize("rates", RATES, ids=str)
def test_hermite5_meets_its_end_rates_and_bounds(rates) -> None:
    from firmware_sim.profiles import MinJerk

    h = Hermite5(rates)
    assert isinstance(h, TimingProfile) and h.name == "hermite5"
    s0, d0, dd0, _ = h.derivatives(0.0)
    s1, d1, dd1, _ = h.derivatives(1.0)
    assert s0 == 0.0 and s1 == pytest.approx(1.0, abs=1e-14)
    assert (d0, dd0, d1, dd1) == pytest.approx(rates, abs=1e-12)
    _, a1, a2, a3 = h.derivatives_array(TAU)
    for got, bound in zip((a1, a2, a3), h.derivative_bounds, strict=True):
        assert np.max(np.abs(got)) <= bound * (1 + 1e-12) + 1e-12  # rigorous (Bernstein)
    assert h.monotone and np.all(a1 >= -1e-12)
    arr = np.stack(h.derivatives_array(TAU[::200]), axis=1)
    ref = np.array([h.derivatives(float(x)) for x in TAU[::200]])
    np.testing.assert_allclose(arr, ref, rtol=0, atol=1e-12)
    if rates == (0.0, 0.0, 0.0, 0.0):  # zero rates are the minimum-jerk profile exactly
        np.testing.assert_allclose(arr, np.stack(MinJerk().derivatives_array(TAU[::200]), axis=1))


def test_hermite5_that_would_run_backwards_is_not_monotone() -> None:
    assert not Hermite5((3.0, 0.0, 3.0, 0.0)).monotone
