"""Tests of :mod:`validation.metrics`: known values, n-d input, NaN/inf, the registry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from validation import metrics
from validation.metrics import (
    METRICS,
    NITS_AT_SCALE,
    RELMSE_EPS,
    bias_percent,
    compute,
    delta_e_itp,
    evaluate,
    flip,
    luminance,
    mape,
    reference_scale,
    relmse,
    rmse,
    smape,
    ztest_pass_rate,
)

ELEMENTWISE = ("rmse", "relmse", "mape", "smape")
ERROR_METRICS = ELEMENTWISE + ("flip", "delta_e_itp")


def _extra(name: str) -> dict:
    """The keywords a metric needs besides the two images."""
    return {"reference_variance": 1.0} if name == "ztest_pass_rate" else {}


@pytest.fixture(scope="module")
def rgb_pair() -> tuple[np.ndarray, np.ndarray]:
    """A small HDR reference (dark background, bright patch) and a noisy test."""
    rng = np.random.default_rng(7)
    reference = rng.uniform(0.0, 0.2, size=(24, 32, 3))
    reference[8:16, 10:20] += 5.0
    test = reference * rng.uniform(0.9, 1.1, size=reference.shape)
    return reference, test


# ------------------------------------------------------------ known values


class TestKnownValues:
    def test_rmse(self):
        assert rmse([0.0, 0.0], [3.0, 4.0]) == pytest.approx(math.sqrt(12.5))
        assert rmse([1.0, 2.0, 3.0], [1.0, 2.0, 5.0]) == pytest.approx(math.sqrt(4 / 3))

    def test_relmse_formula_without_normalisation(self):
        r = np.array([0.0, 1.0, 2.0, -1.0])
        t = np.array([0.5, 1.0, 1.0, -1.5])
        expected = (0.25 / 0.01 + 0.0 + 1.0 / 4.01 + 0.25 / 1.01) / 4
        assert RELMSE_EPS == 0.01
        assert relmse(r, t, normalise=False) == pytest.approx(expected, rel=1e-12)

    def test_relmse_normalised_is_the_formula_on_scaled_images(self):
        r = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
        t = np.array([0.1, 1.2, 2.0, 2.5, 4.4])
        s = np.percentile(r, 99)
        assert reference_scale(r) == pytest.approx(s)
        assert relmse(r, t) == pytest.approx(relmse(r / s, t / s, normalise=False))

    def test_mape(self):
        r = np.array([1.0, 2.0, 0.0])
        t = np.array([1.1, 1.0, 0.02])
        expected = (0.1 / 1.01 + 1.0 / 2.01 + 0.02 / 0.01) / 3
        assert mape(r, t, normalise=False) == pytest.approx(expected, rel=1e-12)

    def test_smape(self):
        r = np.array([1.0, 2.0, 0.0, -1.0])
        t = np.array([3.0, 2.0, 0.5, 1.0])
        expected = (4.0 / 4.01 + 0.0 + 1.0 / 0.51 + 4.0 / 2.01) / 4
        assert smape(r, t, normalise=False) == pytest.approx(expected, rel=1e-12)

    def test_smape_symmetric(self, rgb_pair):
        reference, test = rgb_pair
        assert smape(reference, test, normalise=False) == pytest.approx(
            smape(test, reference, normalise=False), rel=1e-14
        )

    def test_bias_percent(self, rgb_pair):
        reference, _ = rgb_pair
        assert bias_percent(reference, 1.1 * reference) == pytest.approx(10.0)
        assert bias_percent(reference, 0.75 * reference) == pytest.approx(-25.0)

    def test_bias_uses_rec709_luminance(self):
        reference = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        test = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        expected = 100 * 0.7152 / (0.2126 + 0.0722)
        assert bias_percent(reference, test) == pytest.approx(expected)
        assert luminance([0.0, 1.0, 0.0]) == pytest.approx(0.7152)

    def test_delta_e_itp_grey(self):
        # A grey of 1 is the reference's scale -> 100 cd/m^2, the test 110
        # cd/m^2. For grey, I = PQ(L / 10000) and T = P = 0, so
        # Delta E_ITP = 720 |PQ(110) - PQ(100)| (SMPTE ST 2084 constants).
        def pq(nits: float) -> float:
            m1, m2 = 2610 / 16384, 2523 / 4096 * 128
            c1, c2, c3 = 3424 / 4096, 2413 / 4096 * 32, 2392 / 4096 * 32
            y = (nits / 10000) ** m1
            return ((c1 + c2 * y) / (1 + c3 * y)) ** m2

        reference = np.ones((4, 5, 3))
        expected = 720 * abs(pq(1.1 * NITS_AT_SCALE) - pq(NITS_AT_SCALE))
        assert delta_e_itp(reference, 1.1 * reference) == pytest.approx(expected, rel=1e-6)

    def test_delta_e_itp_scale_invariant(self, rgb_pair):
        reference, test = rgb_pair
        assert delta_e_itp(1000 * reference, 1000 * test) == pytest.approx(
            delta_e_itp(reference, test), rel=1e-9
        )

    def test_flip_is_positive_bounded_and_scale_invariant(self, rgb_pair):
        reference, test = rgb_pair
        value = flip(reference, test)
        assert 0 < value < 1
        assert flip(1000 * reference, 1000 * test) == pytest.approx(value, rel=1e-4)
        assert flip(reference, 2 * reference) > value

    def test_ztest_simple(self):
        # |d| / sigma = 0, 2, 3, 4 against z = 3: the first three pass.
        r = np.zeros(4)
        t = np.array([0.0, 2.0, 3.0, 4.0])
        assert ztest_pass_rate(r, t, reference_variance=np.ones(4)) == 0.75
        assert ztest_pass_rate(r, t, reference_variance=np.ones(4), z=1.5) == 0.25
        # The test's variance adds: sigma = sqrt(1 + 3) = 2.
        assert ztest_pass_rate(
            r, t, reference_variance=np.ones(4), test_variance=np.full(4, 3.0)
        ) == 1.0

    def test_ztest_zero_variance_passes_only_exact(self):
        r = np.array([1.0, 2.0, 3.0])
        t = np.array([1.0, 2.0 + 1e-12, 3.0])
        assert ztest_pass_rate(r, t, reference_variance=np.zeros(3)) == pytest.approx(2 / 3)

    def test_ztest_mask_excludes(self):
        r = np.zeros(4)
        t = np.array([0.0, 10.0, 0.0, 10.0])
        mask = np.array([False, True, False, False])
        assert ztest_pass_rate(r, t, reference_variance=np.ones(4), mask=mask) == pytest.approx(
            2 / 3
        )
        with pytest.raises(ValueError, match="excludes every element"):
            ztest_pass_rate(r, t, reference_variance=np.ones(4), mask=np.ones(4, bool))

    def test_ztest_per_pixel_variance_and_mask(self):
        r = np.zeros((2, 2, 3))
        t = np.zeros((2, 2, 3))
        t[0, 0] = 10.0
        per_pixel = np.ones((2, 2))
        assert ztest_pass_rate(r, t, reference_variance=per_pixel) == pytest.approx(3 / 4)
        mask = np.zeros((2, 2), bool)
        mask[0, 0] = True
        assert ztest_pass_rate(r, t, reference_variance=per_pixel, mask=mask) == 1.0
        assert ztest_pass_rate(r, t, reference_variance=1.0) == pytest.approx(3 / 4)

    def test_ztest_gaussian_noise(self):
        # An unbiased estimate with Gaussian error of known variance passes
        # the 3-sigma test with probability erf(3 / sqrt(2)) = 0.99730.
        rng = np.random.default_rng(2024)
        truth = rng.uniform(0.0, 10.0, size=(500, 400, 3))
        variance = rng.uniform(0.01, 4.0, size=truth.shape)
        reference = truth + rng.normal(size=truth.shape) * np.sqrt(variance)
        expected = math.erf(3 / math.sqrt(2))
        assert ztest_pass_rate(reference, truth, reference_variance=variance) == pytest.approx(
            expected, abs=0.002
        )
        # Both noisy: split the variance between reference and test.
        test = truth + rng.normal(size=truth.shape) * np.sqrt(variance)
        rate = ztest_pass_rate(
            reference, test, reference_variance=variance, test_variance=variance
        )
        assert rate == pytest.approx(expected, abs=0.002)


# ---------------------------------------------------------- scale handling


class TestScale:
    def test_reference_scale_percentile_of_channel_values(self):
        assert reference_scale(np.arange(101.0)) == pytest.approx(99.0)
        rgb = np.zeros((10, 10, 3))
        rgb[..., 2] = np.arange(100.0).reshape(10, 10)
        # 300 channel values, 200 of them 0: the percentile of all of them.
        assert reference_scale(rgb) == pytest.approx(np.percentile(rgb, 99))

    def test_reference_scale_uses_magnitudes(self):
        assert reference_scale(-np.arange(101.0)) == pytest.approx(99.0)

    def test_reference_scale_falls_back_to_max(self):
        r = np.zeros(1000)
        r[3] = 7.0
        assert reference_scale(r) == 7.0

    def test_reference_scale_all_zero(self):
        assert reference_scale(np.zeros((4, 4, 3))) == 1.0

    @pytest.mark.parametrize("name", ["relmse", "mape", "smape"])
    def test_normalised_metrics_are_scale_free(self, name, rgb_pair):
        reference, test = rgb_pair
        value = compute(name, reference, test)
        assert compute(name, 1000 * reference, 1000 * test) == pytest.approx(value, rel=1e-9)
        assert compute(name, 1e-3 * reference, 1e-3 * test) == pytest.approx(value, rel=1e-9)

    def test_unnormalised_relmse_depends_on_scale(self, rgb_pair):
        reference, test = rgb_pair
        assert relmse(reference, test, normalise=False) != pytest.approx(
            relmse(1000 * reference, 1000 * test, normalise=False), rel=1e-3
        )

    def test_relmse_not_zero_at_black_reference(self):
        reference = np.zeros(1000)
        reference[0] = 1.0
        test = reference.copy()
        test[5] = 0.1  # reference is black there
        # Scale = the max (>99% of values are 0) = 1: one term 0.1^2 / 0.01.
        assert reference_scale(reference) == 1.0
        assert relmse(reference, test) == pytest.approx(1.0 / 1000)
        assert mape(reference, test) == pytest.approx(10.0 / 1000)
        assert smape(reference, test) == pytest.approx(2 * 0.1 / 0.11 / 1000)

    def test_all_black_reference(self):
        reference = np.zeros(5)
        test = np.full(5, 0.1)
        assert relmse(reference, test) == pytest.approx(1.0)  # scale 1


# ------------------------------------------------------------ identical input


class TestIdentical:
    @pytest.mark.parametrize("name", ERROR_METRICS)
    def test_zero_error(self, name, rgb_pair):
        reference, _ = rgb_pair
        assert compute(name, reference, reference.copy()) == pytest.approx(0.0, abs=1e-12)

    def test_bias_and_ztest(self, rgb_pair):
        reference, _ = rgb_pair
        assert bias_percent(reference, reference) == 0.0
        assert ztest_pass_rate(reference, reference, reference_variance=0.0) == 1.0


# ------------------------------------------------------------- n-d input


class TestShapes:
    @pytest.mark.parametrize("name", ELEMENTWISE)
    @pytest.mark.parametrize("shape", [(60,), (6, 10), (2, 3, 5, 2)])
    def test_nd_equals_flat(self, name, shape):
        rng = np.random.default_rng(3)
        reference = rng.uniform(-1.0, 4.0, size=shape)
        test = reference + rng.normal(scale=0.3, size=shape)
        assert compute(name, reference, test) == pytest.approx(
            compute(name, reference.ravel(), test.ravel()), rel=1e-12
        )

    @pytest.mark.parametrize("shape", [(60,), (6, 10), (2, 3, 5, 2)])
    def test_ztest_nd(self, shape):
        reference = np.zeros(shape)
        test = np.zeros(shape)
        test.flat[:6] = 10.0
        assert ztest_pass_rate(reference, test, reference_variance=np.ones(shape)) == (
            pytest.approx(1 - 6 / 60)
        )

    def test_bias_nd(self):
        rng = np.random.default_rng(4)
        reference = rng.uniform(0.1, 1.0, size=(2, 3, 4, 3))
        assert bias_percent(reference, 1.1 * reference) == pytest.approx(10.0)
        assert bias_percent(reference[0, 0, 0], 1.1 * reference[0, 0, 0]) == pytest.approx(10.0)

    @pytest.mark.parametrize("name", ["flip", "delta_e_itp"])
    @pytest.mark.parametrize("shape", [(30,), (6, 5), (6, 5, 4), (2, 6, 5, 3)])
    def test_image_metrics_need_hxwx3(self, name, shape):
        with pytest.raises(ValueError, match="HxWx3"):
            compute(name, np.ones(shape), np.ones(shape))

    @pytest.mark.parametrize("shape", [(30,), (6, 5), (6, 5, 4)])
    def test_bias_needs_rgb_axis(self, shape):
        with pytest.raises(ValueError, match="trailing RGB axis"):
            bias_percent(np.ones(shape), np.ones(shape))

    def test_luminance_needs_rgb_axis(self):
        with pytest.raises(ValueError, match="trailing RGB axis"):
            luminance(np.ones((4, 4)))

    @pytest.mark.parametrize("name", list(METRICS))
    def test_shape_mismatch(self, name):
        with pytest.raises(ValueError, match=r"reference \(4, 4, 3\) and test \(4, 5, 3\)"):
            compute(name, np.ones((4, 4, 3)), np.ones((4, 5, 3)), **_extra(name))

    def test_empty(self):
        with pytest.raises(ValueError, match="empty"):
            rmse(np.zeros(0), np.zeros(0))


# ---------------------------------------------------------- invalid values


class TestInvalid:
    @pytest.mark.parametrize("name", list(METRICS))
    @pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
    def test_non_finite_test(self, name, bad):
        reference = np.ones((4, 4, 3))
        test = np.ones((4, 4, 3))
        test[0, 0, :] = bad
        with pytest.raises(ValueError, match="test image has 3 NaN/inf values"):
            compute(name, reference, test, **_extra(name))

    @pytest.mark.parametrize("name", list(METRICS))
    def test_non_finite_reference(self, name):
        reference = np.ones((4, 4, 3))
        reference[1, 2, 0] = np.nan
        with pytest.raises(ValueError, match="reference image has 1 NaN/inf value "):
            compute(name, reference, np.ones((4, 4, 3)), **_extra(name))

    def test_non_finite_both_named(self):
        reference = np.array([np.nan, 1.0])
        test = np.array([np.inf, np.nan])
        with pytest.raises(ValueError, match="reference image has 1 .*test image has 2"):
            rmse(reference, test)

    @pytest.mark.parametrize("name", ["flip", "delta_e_itp"])
    def test_negative_refused_by_colour_metrics(self, name):
        reference = np.ones((4, 4, 3))
        test = np.ones((4, 4, 3))
        test[2, 2, 1] = -0.5
        with pytest.raises(ValueError, match="test image has 1 negative value"):
            compute(name, reference, test)

    @pytest.mark.parametrize("name", ELEMENTWISE)
    def test_negative_allowed_elementwise(self, name):
        assert compute(name, np.array([-1.0, 2.0]), np.array([-1.5, 2.0])) > 0

    def test_flip_black_reference_raises_instead_of_exiting(self):
        # flip_evaluator calls std::exit on a black reference; we must refuse it.
        with pytest.raises(ValueError, match="black reference"):
            flip(np.zeros((4, 4, 3)), np.ones((4, 4, 3)))

    def test_bias_zero_reference(self):
        with pytest.raises(ValueError, match="mean luminance is 0"):
            bias_percent(np.zeros((2, 3)), np.ones((2, 3)))

    def test_ztest_needs_reference_variance(self):
        with pytest.raises(ValueError, match="reference_variance"):
            ztest_pass_rate(np.zeros(3), np.zeros(3))

    @pytest.mark.parametrize("variance", [-1.0, np.nan, np.inf])
    def test_ztest_bad_variance(self, variance):
        with pytest.raises(ValueError, match="reference_variance has 1"):
            ztest_pass_rate(np.zeros(3), np.zeros(3), reference_variance=[1.0, variance, 1.0])

    def test_ztest_variance_shape(self):
        with pytest.raises(ValueError, match="does not match"):
            ztest_pass_rate(np.zeros((4, 3)), np.zeros((4, 3)), reference_variance=np.ones(5))


# ----------------------------------------------------------------- registry


class TestRegistry:
    def test_names(self):
        assert list(METRICS) == [
            "rmse",
            "relmse",
            "mape",
            "smape",
            "flip",
            "delta_e_itp",
            "bias_percent",
            "ztest_pass_rate",
        ]
        assert set(metrics.__all__) >= set(METRICS)

    def test_every_metric_has_a_docstring_with_formula(self):
        for function in METRICS.values():
            assert function.__doc__ and ".. math::" in function.__doc__

    def test_unknown_name(self):
        with pytest.raises(ValueError, match="unknown metric 'psnr'.*rmse, relmse"):
            compute("psnr", np.ones(3), np.ones(3))
        with pytest.raises(ValueError, match="unknown metric 'psnr'"):
            evaluate(np.ones(3), np.ones(3), names=["rmse", "psnr"])

    def test_compute_passes_kwargs(self):
        r, t = np.array([0.0, 10.0]), np.array([1.0, 10.0])
        expected = relmse(r, t, normalise=False)
        assert compute("relmse", r, t, normalise=False) == pytest.approx(expected)
        assert expected == pytest.approx(0.5 * 1.0 / 0.01)

    def test_evaluate_selection_1d(self):
        assert list(evaluate(np.ones(5), np.ones(5))) == list(ELEMENTWISE)

    def test_evaluate_selection_rgb(self, rgb_pair):
        reference, test = rgb_pair
        assert list(evaluate(reference, test)) == [n for n in METRICS if n != "ztest_pass_rate"]
        results = evaluate(reference, test, reference_variance=0.01, z=2.0)
        assert list(results) == list(METRICS)
        for name, value in results.items():
            kwargs = {"reference_variance": 0.01, "z": 2.0} if name == "ztest_pass_rate" else {}
            assert value == compute(name, reference, test, **kwargs)

    def test_evaluate_skips_bias_of_black_reference(self):
        results = evaluate(np.zeros((3, 3)), np.ones((3, 3)))
        assert "bias_percent" not in results

    def test_evaluate_routes_kwargs(self, rgb_pair):
        reference, test = rgb_pair
        results = evaluate(reference, test, names=["relmse", "rmse"], normalise=False)
        assert list(results) == ["relmse", "rmse"]
        assert results["relmse"] == relmse(reference, test, normalise=False)
        assert results["rmse"] == rmse(reference, test)

    def test_evaluate_unknown_keyword(self):
        with pytest.raises(ValueError, match="unknown keyword.*normalize"):
            evaluate(np.ones(3), np.ones(3), normalize=False)

    def test_evaluate_explicit_inapplicable_raises(self):
        with pytest.raises(ValueError, match="HxWx3"):
            evaluate(np.ones(5), np.ones(5), names=["flip"])


# --------------------------------------------------------------- properties

_value = st.one_of(
    st.just(0.0),
    st.floats(1e-6, 1e6),
    st.floats(-1e6, -1e-6),
)
_pairs = st.integers(1, 40).flatmap(
    lambda n: st.tuples(
        hnp.arrays(np.float64, n, elements=_value),
        hnp.arrays(np.float64, n, elements=_value),
    )
)


class TestProperties:
    @settings(max_examples=60, deadline=None)
    @given(_pairs, st.booleans())
    def test_bounds(self, pair, normalise):
        reference, test = pair
        assert relmse(reference, test, normalise=normalise) >= 0
        assert mape(reference, test, normalise=normalise) >= 0
        assert 0 <= smape(reference, test, normalise=normalise) <= 2
        assert rmse(reference, test) == pytest.approx(rmse(test, reference))
        assert smape(reference, test, normalise=False) == pytest.approx(
            smape(test, reference, normalise=False)
        )

    @settings(max_examples=60, deadline=None)
    @given(_pairs, st.floats(1e-3, 1e3))
    def test_normalised_scale_invariance(self, pair, factor):
        reference, test = pair
        assume(np.any(reference != 0))  # an all-black reference has no scale (s = 1)
        for function in (relmse, mape, smape):
            assert function(factor * reference, factor * test) == pytest.approx(
                function(reference, test), rel=1e-9, abs=1e-12
            )

    @settings(max_examples=40, deadline=None)
    @given(_pairs)
    def test_ztest_rate_in_unit_interval(self, pair):
        reference, test = pair
        rate = ztest_pass_rate(reference, test, reference_variance=np.abs(reference))
        assert 0 <= rate <= 1
