"""Visual conditions: MuJoCo lighting plus sensor models, mirroring the seeds' CARLA weathers.

A condition has three parts, each applied where it physically acts:

* :class:`Lighting` changes the MuJoCo model's lights (ambient / diffuse / specular of every
  light and of the headlight) and sets the scene's overall light level ``illuminance``.
  MuJoCo's shading is linear in light intensity, so scaling every light by ``k`` scales the
  rendered radiance of lit surfaces by ``k`` (tested to 1 DN on untextured geoms; textured
  ones deviate by a few DN where OpenGL clamps summed lighting at 1 before texturing). mmds
  applies that factor in floating point after the render instead of inside OpenGL, so that it
  is not clamped at 1 or quantised to 8 bits before the sensors see it (a real scene has no
  such clamp either). The skybox, an unlit emitter in MuJoCo, is scaled by the same factor:
  a night sky is dark too.
* the RGB and depth sensor models of :mod:`mmds.sensors.imaging` (exposure clipping, noise,
  glare, 8-bit quantisation);
* the event camera sees the radiance *before* the RGB sensor's clipping and quantisation,
  so in ``midnight`` events keep the contrast that RGB loses.

Occlusion (DDM's setting) masks a random rectangle of ``occlusion`` x the image area in one
randomly chosen image stream (RGB, depth or events of one camera) at every step.

Conditions compose with ``+``: ``"midnight+occlusion"``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from mmds.errors import MmdsError, choose
from mmds.sensors.imaging import DepthSensor, RGBSensor


@dataclass(frozen=True)
class Lighting:
    """Changes to the MuJoCo model's lights, and the overall light level."""

    illuminance: float = 1.0  # scene light level relative to the stock model (radiance factor)
    ambient: float = 1.0  # factor on every light's and the headlight's ambient term
    diffuse: float = 1.0  # factor on diffuse terms
    specular: float = 1.0  # factor on specular terms (glints, glare)

    def apply_to_model(self, model) -> None:
        """Scale the lights of a dm_control / MuJoCo model in place (call once per model)."""
        for attr, k in (("ambient", self.ambient), ("diffuse", self.diffuse), ("specular", self.specular)):
            if k != 1.0:
                getattr(model, f"light_{attr}")[:] *= k
                head = getattr(model.vis.headlight, attr)
                head[:] = np.clip(head * k, 0.0, 1.0)


@dataclass(frozen=True)
class Condition:
    """A named visual condition; see the module docstring."""

    name: str = "normal"
    lighting: Lighting = field(default_factory=Lighting)
    rgb: RGBSensor = field(default_factory=RGBSensor)
    depth: DepthSensor = field(default_factory=DepthSensor)
    event_noise_hz: float = 0.0  # extra background-activity events per pixel per second
    occlusion: float = 0.0  # masked fraction of one image stream's area per step (0 = off)
    layouts: str = ""  # nav tasks: which layout set (train | test | a seed); "" = the task's own

    def to_dict(self) -> dict:
        return asdict(self)


#: The built-in conditions. ``midnight``: 2% of the light, no ambient, ISO gain 4 on a small
#: full well (dark and noisy). ``dazzling``: 4x light with strong speculars, 20% lens flare
#: (DDM Table A6's Lens_flare_intensity) and clipping. ``noisy``: shot / read noise on RGB,
#: axial noise on depth, background activity on events, same light.
CONDITIONS: dict[str, Condition] = {
    "normal": Condition(),
    "midnight": Condition(
        name="midnight",
        lighting=Lighting(illuminance=0.02, ambient=0.0),
        rgb=RGBSensor(gain=4.0, full_well=2000.0, read_noise=3.0),
    ),
    "dazzling": Condition(
        name="dazzling",
        lighting=Lighting(illuminance=4.0, specular=6.0),
        rgb=RGBSensor(glare=0.2),
    ),
    "noisy": Condition(
        name="noisy",
        rgb=RGBSensor(full_well=300.0, read_noise=8.0),
        depth=DepthSensor(noise_coeff=0.01),
        event_noise_hz=2.0,
    ),
    "occlusion": Condition(name="occlusion", occlusion=0.2),
}


def get_condition(spec: str | Condition, occlusion: float | None = None) -> Condition:
    """Resolve ``"midnight"`` or ``"midnight+occlusion"``; ``occlusion`` overrides the ratio."""
    if isinstance(spec, Condition):
        cond = spec
    else:
        parts = [p.strip() for p in str(spec).split("+") if p.strip()]
        if not parts:
            raise MmdsError("empty condition: choose one of " + ", ".join(CONDITIONS))
        cond = Condition()
        layouts = ""
        for part in parts:
            if part.startswith("layouts="):  # nav: held-out layouts, measured like held-out lighting
                layouts = part.split("=", 1)[1]
                if not layouts:
                    raise MmdsError("layouts= needs a value: layouts=train, layouts=test or layouts=SEED")
                cond = replace(cond, name="+".join(parts), layouts=layouts)
                continue
            if part not in CONDITIONS:
                raise choose("condition", part, list(CONDITIONS), "combine with '+', e.g. midnight+occlusion")
            c = CONDITIONS[part]
            cond = Condition(
                name="+".join(parts),
                lighting=c.lighting if c.lighting != Lighting() else cond.lighting,
                rgb=c.rgb if c.rgb != RGBSensor() else cond.rgb,
                depth=c.depth if c.depth != DepthSensor() else cond.depth,
                event_noise_hz=max(c.event_noise_hz, cond.event_noise_hz),
                occlusion=max(c.occlusion, cond.occlusion),
                layouts=layouts,
            )
    if occlusion is not None:
        cond = replace(cond, occlusion=float(occlusion))
    if not 0.0 <= cond.occlusion < 1.0:
        raise MmdsError(f"occlusion ratio must be in [0, 1), got {cond.occlusion}")
    return cond


def occlusion_rect(rng: np.random.Generator, height: int, width: int, ratio: float) -> tuple[int, int, int, int]:
    """A random rectangle (y0, x0, h, w) covering ``ratio`` of a ``height`` x ``width`` image.

    Aspect ratio is drawn log-uniformly in [1/2, 2] (as in random erasing); sides are rounded
    so the area is as close to ``ratio`` as integer sides allow.
    """
    area = ratio * height * width
    aspect = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    h = int(np.clip(round(np.sqrt(area * aspect)), 1, height))
    w = int(np.clip(round(area / h), 1, width))
    y0 = int(rng.integers(0, height - h + 1))
    x0 = int(rng.integers(0, width - w + 1))
    return y0, x0, h, w
