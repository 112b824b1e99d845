"""The Mitsuba integrator plugin ``epipolar``, registered by ``import epi_scatter``.

``<integrator type="epipolar"/>`` in a scene, then ``mi.render(scene)``: the HxWx3 TensorXf
(linear RGB) of ``epi_scatter.render(scene, settings).image``. Its properties are the fields
of ``Settings``, under the same names and with the same defaults; ``slices`` 0 is automatic
(None) and ``kernel_grid`` is a string "64x64". ``aovs`` adds channels after the colour,
spelt as by Mitsuba's ``aov`` integrator, "name:type,...", type one of ``AOVS``: the tensor
is then developed by the sensor's film, whose ``bitmap()`` names them ("name.R", "name.T", or
per light "name.<light id>"; an ``rgba`` film adds alpha 1 after the colour; without AOVs the
film is left alone, which saves 3-7 ms at 512^2 here). ``spp`` = n^2
renders n x n subpixel rays per pixel (``Settings.subpixels``; per-ray AOVs are their mean);
0 (the default) keeps the ``subpixels`` property; the seed is unused (the algorithm is
deterministic). ``render``'s warnings go to Mitsuba's log.
"""
from __future__ import annotations

import dataclasses
import math
import re

import mitsuba as mi
import numpy as np

from .pipeline import Settings, render

TYPE = "epipolar"
# AOV types: Result's colour terms, and per-ray stages (one channel per light pass)
AOVS = {"inscatter": "the in-scatter alone (Result.inscatter)",
        "surface": "the surface term alone (Result.surface)",
        "depth": "camera ray length to the surface or far clip, world units",
        "intervals": "lit intervals along the ray (per light)",
        "slice": "epipolar slice coordinate of the ray (per light)"}
# Mitsuba integrators that render what the algorithm does, at max_depth 2 (single scattering
# and direct surface light), by class name -> plugin name
VOLUMETRIC = {"VolumetricPathIntegrator": "volpath", "VolpathMisIntegratorImpl": "volpathmis",
              "PRBVolpathIntegrator": "prbvolpath"}
SURFACE = {"PathIntegrator": "path", "DirectIntegrator": "direct", "PRBIntegrator": "prb",
           "BasicPRBIntegrator": "prb_basic"}


def kernel_grid(text: str) -> tuple[int, int]:
    """``Settings.kernel_grid`` from its spelling "KxK" (e.g. "64x64")."""
    try:
        kb, ku = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"kernel_grid {text!r}: expected e.g. 64x64") from None
    return kb, ku


def properties(settings: Settings) -> dict:
    """``settings`` as the plugin's properties (a ``mi.load_dict`` entry, with "type")."""
    out = {"type": TYPE}
    for name, value in dataclasses.asdict(settings).items():
        out[name] = (0 if value is None else "x".join(map(str, value))
                     if isinstance(value, tuple) else value)
    return out


def settings_of(props: mi.Properties) -> Settings:
    """The Settings that the plugin's ``props`` spell; an unknown name or a wrong type raises
    ValueError naming the property, a wrong value the error of ``Settings``."""
    fields = {f.name: f.default for f in dataclasses.fields(Settings)}
    kw = {}
    for name in props.keys():
        if name == "aovs":
            continue
        if name not in fields:
            raise ValueError(f"{TYPE} integrator: unknown property {name!r}; known: "
                             f"{', '.join(fields)}, aovs")
        value, default = props[name], fields[name]
        kind = (int if default is None else str if isinstance(default, tuple)
                else type(default))
        if not (type(value) is kind or kind is float and type(value) is int):
            raise ValueError(f"{TYPE} integrator: property {name!r} = {value!r} has type "
                             f"{type(value).__name__}, expected {kind.__name__}")
        kw[name] = (None if default is None and value == 0 else kernel_grid(value)
                    if isinstance(default, tuple) else kind(value))
    return Settings(**kw)


def parse_aovs(text: str) -> tuple[tuple[str, str], ...]:
    """(name, type) pairs of the ``aovs`` property "name:type,..." (Mitsuba's spelling)."""
    pairs = tuple(tuple(x.strip() for x in item.split(":")) for item in text.split(",")
                  if item.strip())
    for pair in pairs:
        if len(pair) != 2 or not pair[0] or pair[1] not in AOVS:
            raise ValueError(f"{TYPE} integrator: aovs {text!r}: expected \"name:type,...\" "
                             f"with type one of {', '.join(AOVS)}")
    return pairs


def aov_channels(result, aovs) -> list[tuple[str, np.ndarray]]:
    """(channel name, HxW float32) of each AOV (``parse_aovs``) of a Result: per-ray stages
    averaged over a pixel's subpixel rays; a per-light type has one channel per light pass
    ("<light id>/<r|g|b>/" prefixes of ``Result.stages`` become ".<light id>.<r|g|b>"), none
    where no light pass ran."""
    out = []
    for name, kind in aovs:
        if kind in ("inscatter", "surface"):
            image = getattr(result, kind)
            out += [(f"{name}.{c}", image[..., i]) for i, c in enumerate("RGB")]
            continue
        for key in (k for k in result.stages if k == kind or k.endswith("/" + kind)):
            a = result.stages[key]
            suffix = key[:-len(kind)].rstrip("/").replace("/", ".") or "T"
            out.append((f"{name}.{suffix}", (a.mean(axis=2) if a.ndim == 3 else a)
                        .astype(np.float32)))
    return out


def developed(film: mi.Film, image: np.ndarray, channels) -> mi.TensorXf:
    """``film``'s developed tensor of ``image`` (HxWx3) and the AOV ``channels``
    (``aov_channels``), at weight 1: the values themselves, which ``film.bitmap()`` names."""
    base = film.prepare([name for name, _ in channels]) - len(channels)   # R G B (A) W
    planes = [image, np.ones((*image.shape[:2], base - 3), np.float32),
              *(a[..., None] for _, a in channels)]
    film.put_block(mi.ImageBlock(mi.TensorXf(np.concatenate(planes, axis=2)),
                                 offset=film.crop_offset()))     # the film's crop window
    return film.develop()


def settings_in(scene: mi.Scene) -> Settings | None:
    """The settings of ``scene``'s integrator when it is this plugin, else None."""
    own = scene.integrator()
    return own.settings if isinstance(own, EpipolarIntegrator) else None


def difference(integrator) -> str | None:
    """Why the image of ``integrator`` (a scene's) differs from the algorithm's, or None
    (this plugin, none, or a volumetric path tracer at max_depth 2)."""
    if integrator is None or isinstance(integrator, EpipolarIntegrator):
        return None
    cls = integrator.class_name()
    found = re.search(r"max_depth = (-?\d+)", str(integrator))
    depth = int(found[1]) if found else None
    depth = -1 if depth == 0xFFFFFFFF else depth     # Mitsuba holds "unlimited" as uint32 -1
    what = f"{VOLUMETRIC.get(cls) or SURFACE.get(cls) or cls}" + (
        f" with max_depth {depth}" if depth is not None else "")
    if cls in VOLUMETRIC:
        if depth == 2:
            return None
        differs = ("it also renders multiple scattering and indirect surface light"
                   if depth < 0 or depth > 2 else "it renders no scattered light (and delta "
                   "lights, which camera rays never see, leave it black)")
    elif cls in SURFACE:
        differs = "it ignores participating media: no in-scatter and no attenuation by the fog"
    else:
        differs = "its image may differ"
    return (f"the scene's integrator is {what}: {differs}; epi_scatter renders single "
            "scattering and direct surface light, as volpath with max_depth 2")


class EpipolarIntegrator(mi.SamplingIntegrator):
    """``epi_scatter.render`` as a Mitsuba integrator (module docstring)."""

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self.settings = settings_of(props)
        self.aovs = parse_aovs(props.get("aovs", ""))

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        """The image, HxWx3 TensorXf, then the AOVs; ``spp`` = n^2: n x n subpixel rays (0:
        the setting)."""
        if not develop:
            raise ValueError(f"{TYPE} integrator: renders the developed image only "
                             "(develop=True)")
        settings = self.settings
        if spp:
            n = max(math.isqrt(spp), 1)
            if n * n != spp:
                mi.Log(mi.LogLevel.Warn, f"{TYPE} integrator: spp={spp} is not a square; "
                                         f"rendering {n} x {n} = {n * n} rays per pixel")
            settings = dataclasses.replace(settings, subpixels=n)
        sensor = scene.sensors()[sensor] if isinstance(sensor, int) else sensor
        result = render(scene, settings, sensor=sensor)
        for name, why in result.warnings.items():
            mi.Log(mi.LogLevel.Warn, f"{TYPE} integrator, {name}: {why}")
        channels = aov_channels(result, self.aovs)
        missing = [n for n, _ in self.aovs
                   if not any(c.startswith(n + ".") for c, _ in channels)]
        if missing:
            mi.Log(mi.LogLevel.Warn, f"{TYPE} integrator: no channel for aovs "
                                     f"{', '.join(missing)}: no light pass ran "
                                     f"({'; '.join(result.skipped.values())})")
        return (developed(sensor.film(), result.image, channels) if self.aovs
                else mi.TensorXf(result.image))

    def to_string(self):
        aovs = ",".join(":".join(pair) for pair in self.aovs)
        return f"{type(self).__name__}[\n" + "".join(
            f"  {k} = {v!r},\n" for k, v in properties(self.settings).items()
            if k != "type") + (f"  aovs = {aovs!r},\n" if aovs else "") + "]"


mi.register_integrator(TYPE, EpipolarIntegrator)
