"""
HDR Image Comparison Metrics
============================

One registry of the metrics that compare a rendered *test* image with a
*reference* (the Mitsuba 3 ground truth, or the quadrature oracle), and one
dispatcher:

-   :func:`rmse`: root-mean-square error, in the images' own units.
-   :func:`relmse`: relative mean-square error with a pinned epsilon.
-   :func:`mape`: mean absolute percentage error (as a fraction).
-   :func:`smape`: symmetric mean absolute percentage error, in [0, 2].
-   :func:`flip`: mean HDR-FLIP (:mod:`flip_evaluator`), in [0, 1].
-   :func:`delta_e_itp`: mean :math:`\\Delta E_{ITP}` (*ITU-R BT.2124*) after
    a documented scene-to-nits scale.
-   :func:`bias_percent`: mean-luminance bias, in percent.
-   :func:`ztest_pass_rate`: fraction of elements whose difference is within
    :math:`z` standard deviations of the Monte Carlo noise.

-   :attr:`METRICS`: name -> function.
-   :func:`compute`: compute one metric by name.
-   :func:`evaluate`: compute every applicable metric, as a dict.

Conventions
-----------
-   ``reference`` and ``test`` are arrays of the same shape, any number of
    dimensions (``HxWx3`` typical). The element-wise metrics (*rmse*,
    *relmse*, *mape*, *smape*, *ztest_pass_rate*) accept any shape; the
    colour metrics (*bias_percent*) want a trailing axis of size 3 (linear
    *Rec. 709* / linear *sRGB* RGB, channels last); *flip* and *delta_e_itp*
    want exactly ``HxWx3``.
-   NaN or infinite values in either input raise :class:`ValueError`, never
    a NaN result: a renderer that produces NaN has failed, and a metric
    that averages the NaN away would hide it.
-   Every metric is averaged over **all** elements. Nothing is zeroed or
    masked where the reference is black: shadows are exactly where a
    volumetric-shadow method fails (only :func:`ztest_pass_rate` takes a
    ``mask``, for pixels whose variance is known to be unreliable).
-   Scale normalisation: the relative metrics (*relmse*, *mape*, *smape*)
    use an absolute epsilon :attr:`RELMSE_EPS`, which alone would make them
    depend on the scene's brightness. Both images are therefore divided by
    one robust scale of the reference, :func:`reference_scale` (the 99th
    percentile of its channel values) first; then one threshold means the
    same on every scene. The same scale sets the nits of
    :func:`delta_e_itp` and the float32 range handed to HDR-FLIP.
-   Computation is in float64; every metric returns a Python :class:`float`.

This module needs only :mod:`numpy`, :mod:`colour` and
:mod:`flip_evaluator`; the last two are imported on first use.

References
----------
-   :cite:`Andersson2021` : Andersson, P., Nilsson, J., Shirley, P., &
    Akenine-Möller, T. (2021). Visualizing Errors in Rendered High Dynamic
    Range Images. Eurographics 2021 Short Papers.
-   :cite:`Rousselle2011` : Rousselle, F., Knaus, C., & Zwicker, M. (2011).
    Adaptive Sampling and Reconstruction using Greedy Error Minimization.
    ACM Transactions on Graphics, 30(6) (relMSE).
-   :cite:`ITU2019` : International Telecommunication Union. (2019).
    Recommendation ITU-R BT.2124-0 - Objective metric for the assessment of
    the potential visibility of colour differences in television.
"""

from __future__ import annotations

import functools
import inspect
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "RELMSE_EPS",
    "SCALE_PERCENTILE",
    "NITS_AT_SCALE",
    "Z_CRIT",
    "LUMINANCE_WEIGHTS",
    "reference_scale",
    "luminance",
    "RGB_to_ICtCp_scene",
    "rmse",
    "relmse",
    "mape",
    "smape",
    "flip",
    "delta_e_itp",
    "bias_percent",
    "ztest_pass_rate",
    "METRICS",
    "compute",
    "evaluate",
]

RELMSE_EPS: float = 1e-2
"""
Epsilon of :func:`relmse`, :func:`mape` and :func:`smape`, pinned. It is
added in units of :func:`reference_scale` (the images are normalised first),
so in :func:`relmse` (added to :math:`r^2`) relative errors are measured
against at least :math:`\\sqrt{0.01} = 10\\%` of the scale, and in
:func:`mape` / :func:`smape` (added to :math:`|r|`) against at least
:math:`1\\%` of the scale.
"""

SCALE_PERCENTILE: float = 99.0
"""Percentile of the reference's channel values used by :func:`reference_scale`."""

NITS_AT_SCALE: float = 100.0
"""
Absolute luminance, in :math:`cd/m^2`, that :func:`delta_e_itp` assigns to
the reference's :func:`reference_scale` (a value of 1 after normalisation):
the 99th percentile is displayed at SDR reference white.
"""

Z_CRIT: float = 3.0
"""
Default critical value of :func:`ztest_pass_rate`; for Gaussian noise the
expected pass rate is :math:`\\operatorname{erf}(3/\\sqrt{2}) \\approx 0.9973`.
"""

LUMINANCE_WEIGHTS: NDArray[np.float64] = np.array([0.2126, 0.7152, 0.0722])
"""*Rec. 709* luminance weights of linear RGB (the *Y* row of RGB -> XYZ)."""


# ------------------------------------------------------------------ helpers


def _count(n: int, what: str) -> str:
    return f"{n} {what}" + ("" if n == 1 else "s")


def _nonfinite_message(name: str, array: NDArray) -> str | None:
    bad = ~np.isfinite(array)
    n_bad = int(np.count_nonzero(bad))
    if n_bad == 0:
        return None
    n_nan = int(np.count_nonzero(np.isnan(array)))
    return (
        f"{name} image has {_count(n_bad, 'NaN/inf value')} "
        f"({n_nan} NaN, {n_bad - n_nan} inf)"
    )


def _as_float_array(value: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} cannot be read as a float array: {error}") from error


def _check_pair(
    reference: ArrayLike,
    test: ArrayLike,
    *,
    metric: str,
    rgb: bool = False,
    image: bool = False,
    non_negative: bool = False,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """
    Check a pair of images and return them as float64 arrays.

    Parameters
    ----------
    reference, test
        Arrays of the same shape.
    metric
        Name of the calling metric, for the error messages.
    rgb
        Require a trailing axis of size 3 (channels last).
    image
        Require exactly ``HxWx3``.
    non_negative
        Require every value to be :math:`\\geq 0`.

    Raises
    ------
    ValueError
        On different shapes, empty input, NaN/inf values (naming the input
        and the count), a missing colour axis, or negative values where they
        are refused.
    """

    reference = _as_float_array(reference, "reference")
    test = _as_float_array(test, "test")

    if reference.shape != test.shape:
        raise ValueError(
            f"{metric}: reference and test must have the same shape, got "
            f"reference {reference.shape} and test {test.shape}"
        )
    if reference.size == 0:
        raise ValueError(f"{metric}: empty images (shape {reference.shape})")

    problems = [
        message
        for message in (
            _nonfinite_message("reference", reference),
            _nonfinite_message("test", test),
        )
        if message is not None
    ]
    if problems:
        raise ValueError(f"{metric}: " + "; ".join(problems))

    if image and (reference.ndim != 3 or reference.shape[-1] != 3):
        raise ValueError(
            f"{metric} needs HxWx3 RGB images (channels last), got shape "
            f"{reference.shape}"
        )
    if rgb and (reference.ndim < 1 or reference.shape[-1] != 3):
        raise ValueError(
            f"{metric} needs a trailing RGB axis of size 3 (channels last), "
            f"got shape {reference.shape}"
        )

    if non_negative:
        for name, array in (("reference", reference), ("test", test)):
            n_negative = int(np.count_nonzero(array < 0))
            if n_negative:
                raise ValueError(
                    f"{metric} needs non-negative radiance: {name} image has "
                    f"{_count(n_negative, 'negative value')} "
                    f"(min {array.min():.6g})"
                )

    return reference, test


def _broadcast_to_image(
    value: ArrayLike, shape: tuple[int, ...], name: str, dtype: Any
) -> NDArray:
    """
    Broadcast a per-element, per-pixel (``shape[:-1]``) or scalar array to
    ``shape``.
    """

    array = np.asarray(value, dtype=dtype)
    if array.shape != shape and len(shape) >= 2 and array.shape == shape[:-1]:
        array = array[..., np.newaxis]
    try:
        return np.broadcast_to(array, shape)
    except ValueError:
        raise ValueError(
            f"{name} of shape {np.shape(value)} does not match the images' "
            f"shape {shape} (give the same shape, the shape without the "
            f"channel axis {shape[:-1]}, or a broadcastable one)"
        ) from None


def reference_scale(reference: ArrayLike) -> float:
    """
    Return the robust scale of a reference image: the 99th percentile of
    its channel values.

    .. math::

        s = P_{99}\\left(\\{|r_i|\\}\\right)

    over all finite channel values :math:`r_i` of the reference (every
    element of the array, each RGB channel counted separately, not the
    luminance). The percentile ignores the few brightest pixels (the light's
    core, fireflies) that a maximum would follow.

    Fallbacks: if :math:`s = 0` (more than 99% of the values are zero, e.g. a
    dark scene with a small lit patch), the maximum :math:`\\max_i |r_i|` is
    used; if the reference is all zero (or has no finite value), :math:`s = 1`.

    Parameters
    ----------
    reference
        Reference image, any shape, in scene units.

    Returns
    -------
    :class:`float`
        Scale :math:`s > 0`, in the reference's units.

    Examples
    --------
    >>> reference_scale(np.linspace(0, 1, 101))  # doctest: +ELLIPSIS
    0.99...
    >>> reference_scale(np.zeros(10))
    1.0
    """

    values = np.abs(np.asarray(reference, dtype=np.float64)).ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        return 1.0
    scale = float(np.percentile(values, SCALE_PERCENTILE))
    if scale > 0:
        return scale
    scale = float(values.max())
    return scale if scale > 0 else 1.0


def luminance(RGB: ArrayLike) -> NDArray[np.float64]:
    """
    Return the relative luminance of linear *Rec. 709* RGB.

    .. math::

        Y = 0.2126 R + 0.7152 G + 0.0722 B

    Parameters
    ----------
    RGB
        Linear RGB, channels last (trailing axis of size 3).

    Returns
    -------
    :class:`numpy.ndarray`
        :math:`Y`, in the units of the input, shape ``RGB.shape[:-1]``.

    Raises
    ------
    ValueError
        If the trailing axis is not of size 3.

    References
    ----------
    Recommendation ITU-R BT.709-6, item 3.2.

    Examples
    --------
    >>> float(luminance([1.0, 1.0, 1.0]))  # doctest: +ELLIPSIS
    1.0...
    """

    RGB = np.asarray(RGB, dtype=np.float64)
    if RGB.ndim < 1 or RGB.shape[-1] != 3:
        raise ValueError(
            f"luminance needs a trailing RGB axis of size 3, got shape {RGB.shape}"
        )
    return RGB @ LUMINANCE_WEIGHTS


def _normalised(
    reference: NDArray[np.float64], test: NDArray[np.float64], normalise: bool
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    if not normalise:
        return reference, test
    scale = reference_scale(reference)
    with np.errstate(over="ignore"):
        reference, test = reference / scale, test / scale
    for name, array in (("reference", reference), ("test", test)):
        if not np.all(np.isfinite(array)):
            raise ValueError(
                f"dividing the {name} image by the reference scale {scale:.6g} "
                f"overflows float64: its dynamic range is beyond float64"
            )
    return reference, test


@functools.cache
def _colour() -> Any:
    """
    Import :mod:`colour`, silencing only its notices about missing optional
    dependencies.

    ``colour`` 0.4.7 warns at import, with a ``ColourUsageWarning``, that
    "*SciPy* related API features are not available" when SciPy is absent;
    under ``filterwarnings = error`` that notice would fail every test. The
    functions used here (*ICtCp*, :math:`\\Delta E_{ITP}`, RGB colourspace
    matrices) need no SciPy, so this one notice is ignored; every other
    warning still propagates.
    """

    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=r".*related API features are not available"
        )
        import colour

    return colour


@functools.cache
def _flip_evaluator() -> Any:
    import flip_evaluator

    return flip_evaluator


@functools.cache
def _matrix_BT709_to_BT2020() -> NDArray[np.float64]:
    colour = _colour()
    return np.asarray(
        colour.matrix_RGB_to_RGB(
            colour.RGB_COLOURSPACES["ITU-R BT.709"],
            colour.RGB_COLOURSPACES["ITU-R BT.2020"],
            chromatic_adaptation_transform=None,  # both D65
        ),
        dtype=np.float64,
    )


# ------------------------------------------------------------------ metrics


def rmse(reference: ArrayLike, test: ArrayLike) -> float:
    """
    Return the root-mean-square error.

    .. math::

        \\mathrm{RMSE} = \\sqrt{\\frac{1}{N}\\sum_i (t_i - r_i)^2}

    over all :math:`N` elements.

    Parameters
    ----------
    reference, test
        Arrays of the same shape, any number of dimensions.

    Returns
    -------
    :class:`float`
        RMSE :math:`\\geq 0`, in the images' own (radiance) units; it is not
        normalised and scales with the scene's brightness.

    Examples
    --------
    >>> rmse([0.0, 0.0], [3.0, 4.0])  # doctest: +ELLIPSIS
    3.5355...
    """

    reference, test = _check_pair(reference, test, metric="rmse")
    with np.errstate(over="ignore"):
        return float(np.sqrt(np.mean((test - reference) ** 2)))


def relmse(reference: ArrayLike, test: ArrayLike, *, normalise: bool = True) -> float:
    """
    Return the relative mean-square error, with a pinned epsilon.

    .. math::

        \\mathrm{relMSE} = \\frac{1}{N}\\sum_i
            \\frac{(t'_i - r'_i)^2}{r_i'^2 + \\epsilon},
        \\qquad r' = r / s, \\; t' = t / s

    with :math:`\\epsilon` = :attr:`RELMSE_EPS` = 0.01 and :math:`s` =
    :func:`reference_scale` (the reference's 99th percentile). The average
    runs over all elements: where the reference is black the error is
    :math:`t'^2 / \\epsilon`, never zeroed.

    With the normalisation the metric is invariant under a common scale of
    both images, so one threshold means the same on every scene; without it
    the absolute :math:`\\epsilon` makes the result depend on the scene's
    brightness.

    Parameters
    ----------
    reference, test
        Arrays of the same shape, any number of dimensions; negative values
        are allowed.
    normalise
        Divide both images by :func:`reference_scale` first (default). With
        ``False`` the formula is applied to the raw values (:math:`s = 1`).

    Returns
    -------
    :class:`float`
        relMSE :math:`\\geq 0`, dimensionless (``inf`` only if the ratio
        overflows float64).

    References
    ----------
    :cite:`Rousselle2011`

    Examples
    --------
    >>> relmse([1.0, 0.0], [1.1, 0.1], normalise=False)  # doctest: +ELLIPSIS
    0.504...
    """

    reference, test = _check_pair(reference, test, metric="relmse")
    reference, test = _normalised(reference, test, normalise)
    with np.errstate(over="ignore"):
        return float(np.mean((test - reference) ** 2 / (reference**2 + RELMSE_EPS)))


def mape(reference: ArrayLike, test: ArrayLike, *, normalise: bool = True) -> float:
    """
    Return the mean absolute percentage error (as a fraction).

    .. math::

        \\mathrm{MAPE} = \\frac{1}{N}\\sum_i
            \\frac{|t'_i - r'_i|}{|r'_i| + \\epsilon},
        \\qquad r' = r / s, \\; t' = t / s

    with :math:`\\epsilon` = :attr:`RELMSE_EPS` and :math:`s` =
    :func:`reference_scale`; see :func:`relmse` for the normalisation.

    Parameters
    ----------
    reference, test
        Arrays of the same shape, any number of dimensions; negative values
        are allowed.
    normalise
        Divide both images by :func:`reference_scale` first (default).

    Returns
    -------
    :class:`float`
        MAPE :math:`\\geq 0`, dimensionless (0.05 is a 5% mean error).

    Examples
    --------
    >>> mape([1.0, 2.0], [1.1, 2.0], normalise=False)  # doctest: +ELLIPSIS
    0.0495...
    """

    reference, test = _check_pair(reference, test, metric="mape")
    reference, test = _normalised(reference, test, normalise)
    with np.errstate(over="ignore"):
        return float(np.mean(np.abs(test - reference) / (np.abs(reference) + RELMSE_EPS)))


def smape(reference: ArrayLike, test: ArrayLike, *, normalise: bool = True) -> float:
    """
    Return the symmetric mean absolute percentage error.

    .. math::

        \\mathrm{SMAPE} = \\frac{1}{N}\\sum_i
            \\frac{2 |t'_i - r'_i|}{|t'_i| + |r'_i| + \\epsilon},
        \\qquad r' = r / s, \\; t' = t / s

    with :math:`\\epsilon` = :attr:`RELMSE_EPS` and :math:`s` =
    :func:`reference_scale`; see :func:`relmse` for the normalisation. The
    formula is symmetric in :math:`t` and :math:`r`; with the normalisation
    (which uses the reference's scale) the metric is symmetric only when
    both images have the same scale, e.g. with ``normalise=False``.

    Parameters
    ----------
    reference, test
        Arrays of the same shape, any number of dimensions; negative values
        are allowed.
    normalise
        Divide both images by :func:`reference_scale` first (default).

    Returns
    -------
    :class:`float`
        SMAPE in :math:`[0, 2)`, dimensionless.

    Examples
    --------
    >>> smape([1.0], [3.0], normalise=False)  # doctest: +ELLIPSIS
    0.9975...
    """

    reference, test = _check_pair(reference, test, metric="smape")
    reference, test = _normalised(reference, test, normalise)
    # Halve every term first: the ratio is unchanged and nothing can overflow,
    # since |t/2 - r/2| <= |t/2| + |r/2| <= max float.
    half_t, half_r = test / 2, reference / 2
    ratio = np.abs(half_t - half_r) / (np.abs(half_t) + np.abs(half_r) + RELMSE_EPS / 2)
    return float(2 * np.mean(ratio))


def flip(reference: ArrayLike, test: ArrayLike, *, ppd: float | None = None) -> float:
    """
    Return the mean HDR-FLIP error.

    HDR-FLIP tone-maps both images (ACES) at a range of exposures computed
    from the reference's luminance, evaluates LDR-FLIP at each and keeps the
    per-pixel maximum; this returns the mean of that error map,

    .. math::

        \\overline{F} = \\frac{1}{HW}\\sum_{x,y}
            \\max_{c \\in [c_\\mathrm{start}, c_\\mathrm{stop}]}
            \\mathrm{FLIP}_\\mathrm{LDR}(\\mathrm{tm}(2^c r),
                                         \\mathrm{tm}(2^c t))_{x,y},

    with :math:`c_\\mathrm{start} = \\log_2(x_{0.85} / Y_\\mathrm{max})`,
    :math:`c_\\mathrm{stop} = \\log_2(x_{0.85} / Y_\\mathrm{median})` of the
    reference (:cite:`Andersson2021`).

    Both images are divided by :func:`reference_scale` before they are cast
    to float32 for :func:`flip_evaluator.evaluate` (``"HDR"`` mode). HDR-FLIP
    is itself invariant under a common scale (the exposures follow the
    reference), so this changes nothing but keeps float32 away from
    underflow/overflow. The mean is taken here, in float64, from the returned
    error map (the library's own mean is a float32 sum).

    Parameters
    ----------
    reference, test
        Linear *Rec. 709* RGB images, ``HxWx3``, non-negative.
    ppd
        Pixels per degree of visual angle; ``None`` keeps FLIP's default
        (about 67, a 0.7 m wide 4K display seen from 0.7 m).

    Returns
    -------
    :class:`float`
        Mean FLIP error in [0, 1], dimensionless; 0 for identical images.

    Raises
    ------
    ValueError
        If the images are not ``HxWx3``, have negative values, or the
        reference is black (luminance below float32 epsilon everywhere):
        FLIP's exposure range is then undefined and ``flip_evaluator``
        terminates the whole process (``std::exit``) instead of raising.

    References
    ----------
    :cite:`Andersson2021`
    """

    reference, test = _check_pair(
        reference, test, metric="flip", image=True, non_negative=True
    )
    reference, test = _normalised(reference, test, True)
    with np.errstate(over="ignore"):
        reference32 = np.ascontiguousarray(reference, dtype=np.float32)
        test32 = np.ascontiguousarray(test, dtype=np.float32)
    for name, array in (("reference", reference32), ("test", test32)):
        if not np.all(np.isfinite(array)):
            raise ValueError(
                f"flip: the {name} image exceeds the float32 range after "
                f"division by the reference scale"
            )
    # flip_evaluator computes c_start from the maximum luminance and exits the
    # process when c_start > c_stop, i.e. when max Y < float32 epsilon (its
    # clamp of the median). Refuse such a reference here.
    if float(luminance(reference32).max()) < np.finfo(np.float32).eps:
        raise ValueError(
            "flip: HDR-FLIP is undefined for a black reference (its exposure "
            "range comes from the reference's luminance)"
        )
    parameters = {} if ppd is None else {"ppd": float(ppd)}
    error_map, _mean, _parameters = _flip_evaluator().evaluate(
        reference32, test32, "HDR", applyMagma=False, parameters=parameters
    )
    return float(np.mean(error_map, dtype=np.float64))


def RGB_to_ICtCp_scene(
    RGB: ArrayLike, scale: float, nits_at_scale: float = NITS_AT_SCALE
) -> NDArray[np.float64]:
    """
    Convert scene-referred linear *Rec. 709* RGB to :math:`IC_TC_P` (PQ).

    Steps:

    1.  Scene to absolute luminance:
        :math:`L = \\mathrm{RGB} \\cdot n / s` in :math:`cd/m^2`, with
        :math:`s` the given scale (normally :func:`reference_scale` of the
        reference) and :math:`n` = ``nits_at_scale`` (:attr:`NITS_AT_SCALE`,
        100 :math:`cd/m^2`).
    2.  Linear *ITU-R BT.709* to linear *ITU-R BT.2020* (both D65, no
        chromatic adaptation).
    3.  :func:`colour.RGB_to_ICtCp` (*Dolby 2016* = *ITU-R BT.2100* PQ,
        ``L_p = 10000``). In colour 0.4.7 its input is **absolute**: the
        *SMPTE ST 2084* inverse EOTF is applied to :math:`C / L_p` with
        :math:`C` in :math:`cd/m^2`, so an RGB value of 1 means
        1 :math:`cd/m^2` and 10000 is the PQ peak (checked:
        ``RGB_to_ICtCp([10000] * 3)`` gives :math:`I = 1`). Hence step 1.

    Parameters
    ----------
    RGB
        Linear *Rec. 709* RGB, channels last.
    scale
        Scene value shown at ``nits_at_scale``; :math:`> 0`.
    nits_at_scale
        Luminance, in :math:`cd/m^2`, of a scene value equal to ``scale``.

    Returns
    -------
    :class:`numpy.ndarray`
        :math:`IC_TC_P` array, same shape as ``RGB``.

    References
    ----------
    Recommendation ITU-R BT.2100-2; :cite:`ITU2019`.
    """

    RGB = np.asarray(RGB, dtype=np.float64)
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    nits = RGB * (nits_at_scale / scale)
    RGB_2020 = nits @ _matrix_BT709_to_BT2020().T
    return np.asarray(_colour().RGB_to_ICtCp(RGB_2020), dtype=np.float64)


def delta_e_itp(reference: ArrayLike, test: ArrayLike) -> float:
    """
    Return the mean colour difference :math:`\\Delta E_{ITP}`.

    .. math::

        \\Delta E_{ITP} = 720 \\sqrt{(I_t - I_r)^2
            + \\tfrac{1}{4}(T_t - T_r)^2 + (P_t - P_r)^2}

    per pixel (:func:`colour.difference.delta_E_ITP`, *ITU-R BT.2124*),
    averaged over all pixels. Both images are converted to :math:`IC_TC_P`
    with :func:`RGB_to_ICtCp_scene` using the **reference's** scale: the
    reference's 99th percentile (:func:`reference_scale`) is displayed at
    :attr:`NITS_AT_SCALE` = 100 :math:`cd/m^2`, so the metric is invariant
    under a common scale of both images.

    Parameters
    ----------
    reference, test
        Linear *Rec. 709* RGB images, ``HxWx3``, non-negative.

    Returns
    -------
    :class:`float`
        Mean :math:`\\Delta E_{ITP} \\geq 0`; 1 is roughly one
        just-noticeable difference.

    References
    ----------
    :cite:`ITU2019`
    """

    reference, test = _check_pair(
        reference, test, metric="delta_e_itp", image=True, non_negative=True
    )
    scale = reference_scale(reference)
    ICtCp_r = RGB_to_ICtCp_scene(reference, scale)
    ICtCp_t = RGB_to_ICtCp_scene(test, scale)
    d_E = _colour().difference.delta_E_ITP(ICtCp_r, ICtCp_t)
    return float(np.mean(d_E))


def bias_percent(reference: ArrayLike, test: ArrayLike) -> float:
    """
    Return the mean-luminance bias, in percent.

    .. math::

        B = 100 \\, \\frac{\\bar Y_t - \\bar Y_r}{\\bar Y_r},
        \\qquad Y = 0.2126 R + 0.7152 G + 0.0722 B

    (:func:`luminance`), the means running over all pixels. Positive: the
    test is brighter on average. Unlike the other metrics errors of opposite
    sign cancel: it measures energy conservation, not per-pixel accuracy.

    Parameters
    ----------
    reference, test
        Linear *Rec. 709* RGB, channels last (trailing axis of size 3), any
        number of leading dimensions.

    Returns
    -------
    :class:`float`
        Bias in percent (10.0 for a test 1.1 times the reference).

    Raises
    ------
    ValueError
        If the reference's mean luminance is 0.

    Examples
    --------
    >>> bias_percent([[1.0, 1.0, 1.0]], [[1.1, 1.1, 1.1]])  # doctest: +ELLIPSIS
    10.0...
    """

    reference, test = _check_pair(reference, test, metric="bias_percent", rgb=True)
    mean_r = float(np.mean(luminance(reference)))
    mean_t = float(np.mean(luminance(test)))
    if mean_r == 0:
        raise ValueError(
            "bias_percent: the reference's mean luminance is 0, the relative "
            "bias is undefined"
        )
    return 100.0 * (mean_t - mean_r) / mean_r


def ztest_pass_rate(
    reference: ArrayLike,
    test: ArrayLike,
    *,
    reference_variance: ArrayLike | None = None,
    test_variance: ArrayLike | None = None,
    z: float = Z_CRIT,
    mask: ArrayLike | None = None,
) -> float:
    """
    Return the fraction of elements that pass a two-sided z-test against the
    Monte Carlo noise.

    An element passes when

    .. math::

        |t_i - r_i| \\leq z \\sqrt{\\sigma^2_{r,i} + \\sigma^2_{t,i}},

    with :math:`\\sigma^2` the variance **of the estimate** (of the pixel
    mean, i.e. the sample variance divided by the sample count), not of one
    sample. Where the combined variance is 0 an element passes only if
    :math:`t_i = r_i` exactly. If test and reference are unbiased estimates
    of the same value with Gaussian errors, the expected pass rate is
    :math:`\\operatorname{erf}(z/\\sqrt{2})` (0.9973 for :math:`z = 3`).

    Parameters
    ----------
    reference, test
        Arrays of the same shape, any number of dimensions.
    reference_variance
        Variance of the reference estimate: same shape as the images, the
        shape without the channel axis (one variance per pixel), or
        broadcastable. Required.
    test_variance
        Variance of the test estimate, same shapes allowed; default 0 (a
        deterministic test image).
    z
        Critical value, :math:`> 0`; default :attr:`Z_CRIT` = 3.
    mask
        Boolean array, ``True`` where an element is **excluded** (the
        :mod:`numpy.ma` convention), e.g. the light's core whose variance
        estimate is unreliable; same shapes allowed as for the variances.

    Returns
    -------
    :class:`float`
        Pass fraction in [0, 1] over the elements not excluded.

    Raises
    ------
    ValueError
        If ``reference_variance`` is missing, a variance is negative or not
        finite, shapes do not match, or the mask excludes every element.

    Examples
    --------
    >>> ztest_pass_rate([0.0, 0.0], [1.0, 4.0], reference_variance=[1.0, 1.0])
    0.5
    """

    if reference_variance is None:
        raise ValueError(
            "ztest_pass_rate needs reference_variance (the variance of the "
            "reference estimate)"
        )
    if not z > 0:
        raise ValueError(f"ztest_pass_rate: z must be > 0, got {z}")
    reference, test = _check_pair(reference, test, metric="ztest_pass_rate")
    shape = reference.shape

    variance = np.zeros(shape)
    for name, value in (
        ("reference_variance", reference_variance),
        ("test_variance", test_variance),
    ):
        if value is None:
            continue
        array = _broadcast_to_image(value, shape, name, np.float64)
        n_bad = int(np.count_nonzero(~np.isfinite(array)))
        if n_bad:
            raise ValueError(
                f"ztest_pass_rate: {name} has {_count(n_bad, 'NaN/inf value')}"
            )
        n_negative = int(np.count_nonzero(array < 0))
        if n_negative:
            raise ValueError(
                f"ztest_pass_rate: {name} has "
                f"{_count(n_negative, 'negative value')}"
            )
        variance = variance + array

    with np.errstate(over="ignore"):
        passed = np.abs(test - reference) <= z * np.sqrt(variance)

    if mask is not None:
        excluded = _broadcast_to_image(mask, shape, "mask", bool)
        kept = ~excluded
        n_kept = int(np.count_nonzero(kept))
        if n_kept == 0:
            raise ValueError("ztest_pass_rate: the mask excludes every element")
        return float(np.count_nonzero(passed & kept) / n_kept)

    return float(np.count_nonzero(passed) / passed.size)


# ---------------------------------------------------------------- registry

METRICS: dict[str, Callable[..., float]] = {
    "rmse": rmse,
    "relmse": relmse,
    "mape": mape,
    "smape": smape,
    "flip": flip,
    "delta_e_itp": delta_e_itp,
    "bias_percent": bias_percent,
    "ztest_pass_rate": ztest_pass_rate,
}
"""
Supported metrics, name -> function ``f(reference, test, **kwargs) -> float``.

Lower is better for every metric except *ztest_pass_rate* (higher is better,
ideally :math:`\\operatorname{erf}(z/\\sqrt 2)`) and *bias_percent* (signed;
0 is best).
"""


def _keywords(function: Callable[..., float]) -> set[str]:
    return {
        name
        for name, parameter in inspect.signature(function).parameters.items()
        if parameter.kind is inspect.Parameter.KEYWORD_ONLY
    }


def compute(name: str, reference: ArrayLike, test: ArrayLike, **kwargs: Any) -> float:
    """
    Compute one metric by its registered name.

    Parameters
    ----------
    name
        A key of :attr:`METRICS`: ``"rmse"``, ``"relmse"``, ``"mape"``,
        ``"smape"``, ``"flip"``, ``"delta_e_itp"``, ``"bias_percent"``,
        ``"ztest_pass_rate"``.
    reference, test
        Images, see the metric.
    kwargs
        Keyword arguments of the metric (e.g. ``normalise``,
        ``reference_variance``, ``z``, ``mask``, ``ppd``).

    Returns
    -------
    :class:`float`
        The metric's value.

    Raises
    ------
    ValueError
        If ``name`` is not registered (the message lists the registered
        names), or the metric refuses its input.

    Examples
    --------
    >>> compute("rmse", [0.0, 0.0], [3.0, 4.0])  # doctest: +ELLIPSIS
    3.5355...
    """

    try:
        function = METRICS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown metric {name!r}; registered metrics: {', '.join(METRICS)}"
        ) from None
    return function(reference, test, **kwargs)


def _applicable(name: str, shape: tuple[int, ...], kwargs: Mapping[str, Any]) -> bool:
    if name in ("flip", "delta_e_itp"):
        return len(shape) == 3 and shape[-1] == 3
    if name == "bias_percent":
        return len(shape) >= 1 and shape[-1] == 3
    if name == "ztest_pass_rate":
        return kwargs.get("reference_variance") is not None
    return True


def evaluate(
    reference: ArrayLike,
    test: ArrayLike,
    names: Iterable[str] | None = None,
    **kwargs: Any,
) -> dict[str, float]:
    """
    Compute several metrics at once.

    Parameters
    ----------
    reference, test
        Images, see the metrics.
    names
        Metrics to compute, in this order; an inapplicable one raises (as
        :func:`compute` would). ``None``: every applicable metric, in
        :attr:`METRICS` order: the element-wise ones always,
        *ztest_pass_rate* only when ``reference_variance`` is given,
        *flip* and *delta_e_itp* only for ``HxWx3`` images,
        *bias_percent* only with a trailing axis of size 3 and a
        reference whose mean luminance is not 0.
    kwargs
        Keyword arguments, each passed to the metrics that accept it (e.g.
        ``normalise`` to *relmse*, *mape* and *smape*; ``reference_variance``,
        ``test_variance``, ``z`` and ``mask`` to *ztest_pass_rate*; ``ppd``
        to *flip*). A keyword no registered metric accepts raises.

    Returns
    -------
    :class:`dict`
        Metric name -> value.

    Raises
    ------
    ValueError
        On an unknown metric name or keyword, or any input error of a
        metric.

    Examples
    --------
    >>> sorted(evaluate([1.0, 2.0], [1.0, 2.0]))
    ['mape', 'relmse', 'rmse', 'smape']
    """

    known = set().union(*(_keywords(function) for function in METRICS.values()))
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise ValueError(
            f"unknown keyword(s) {', '.join(unknown)}; metrics accept "
            f"{', '.join(sorted(known))}"
        )

    if names is None:
        shape = np.shape(reference)
        selected = [name for name in METRICS if _applicable(name, shape, kwargs)]
        if "bias_percent" in selected:
            reference_array = _as_float_array(reference, "reference")
            if np.all(np.isfinite(reference_array)) and np.mean(
                luminance(reference_array)
            ) == 0:
                selected.remove("bias_percent")
    else:
        selected = [names] if isinstance(names, str) else list(names)

    results: dict[str, float] = {}
    for name in selected:
        if name not in METRICS:
            compute(name, reference, test)  # raises, listing the names
        accepted = _keywords(METRICS[name])
        results[name] = compute(
            name,
            reference,
            test,
            **{key: value for key, value in kwargs.items() if key in accepted},
        )
    return results
