"""The lights a scene holds, one small module per kind (what differs between kinds: how the
emitter is read, the weight of each light ray, whether the light reaches a region).

Every light but the sun is a point-like source at ``position`` with radiant intensity
``intensity`` (RGB, W/sr) times a weight per light-ray direction (``weight``: Dr.Jit,
``falloff``: numpy); the sun (``DirectionalLight``) has an ``axis`` and its irradiance as
``intensity``.
"""
from __future__ import annotations

import mitsuba as mi
import numpy as np

from ..scene import SceneError
from .directional import DirectionalLight
from .point import PointLight
from .spot import SpotLight
from .textured import TexturedLight

KINDS = {"PointLight": PointLight, "SpotLight": SpotLight, "Projector": TexturedLight,
         "DirectionalEmitter": DirectionalLight}
SUPPORTED = "'point', 'spot' (with or without a texture), 'projector', 'directional'"
Light = PointLight       # the base of every kind


def light_ids(emitters) -> list[str]:
    """The emitters' ids, made unique: an empty or repeated id becomes ``<kind><index>``."""
    ids, seen = [], set()
    for i, e in enumerate(emitters):
        name = e.id()
        if not name or name in seen:
            name = f"{e.class_name().lower().replace('light', '')}{i}"
        seen.add(name)
        ids.append(name)
    return ids


def extract_lights(scene, source: str, ignore_unsupported: bool = False
                   ) -> tuple[tuple[Light, ...], tuple[str, ...]]:
    """(lights, ignored) of a Mitsuba scene, in the scene's order. An emitter of another kind
    raises ``SceneError`` naming it, or, with ``ignore_unsupported``, is listed in ``ignored``
    ("'sky' (EnvironmentMapEmitter)")."""
    emitters = scene.emitters()
    lights, ignored = [], []
    for e, name in zip(emitters, light_ids(emitters)):
        kind = KINDS.get(e.class_name())
        if kind is None:
            if ignore_unsupported:
                ignored.append(f"'{name}' ({e.class_name()})")
                continue
            raise SceneError(f"{source}: emitter '{name}' is a {e.class_name()}; supported: "
                        f"{SUPPORTED} (Settings.unsupported_emitters='ignore' renders the "
                        "others and names it in the warnings)")
        params = mi.traverse(e)
        textured = kind is TexturedLight or any(k.startswith("texture.") and k != "texture.value"
                                                for k in params.keys())
        light = (TexturedLight.from_emitter(name, "spot" if kind is SpotLight else "projector",
                                            e, params) if textured
                 else kind.from_params(name, params, scene.bbox()) if kind is DirectionalLight
                 else kind.from_params(name, params))
        if not np.all(np.isfinite(light.intensity)) or np.any(light.intensity < 0):
            raise SceneError(f"{source}: emitter '{name}' intensity must be finite and >= 0, got "
                        f"{light.intensity}")
        for what in ("position", "axis"):
            v = getattr(light, what, None)
            if v is not None and not np.all(np.isfinite(v)):
                raise SceneError(f"{source}: emitter '{name}' {what} must be finite, got {v}")
        lights.append(light)
    if not lights:
        raise SceneError(f"{source}: no emitter to render (found {len(emitters)}" + (
            ": " + ", ".join(e.class_name() for e in emitters) if emitters else "")
            + f"); supported: {SUPPORTED}")
    return tuple(lights), tuple(ignored)


__all__ = ["KINDS", "DirectionalLight", "Light", "PointLight", "SpotLight", "TexturedLight",
           "extract_lights", "light_ids"]
