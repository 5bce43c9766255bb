"""Build a :class:`drivers.rig.Rig` from a station profile.

The profile chooses each device once (simulated or real); this module is the
only place that maps profile keys onto driver constructors, so the daemon,
``relief capture`` and ``relief devices`` all get the same rig.
"""

from __future__ import annotations

from algorithms.lights import LightModel
from drivers.cameras.base import Imager
from drivers.rig import LightController, Rig, SequenceConfig
from server.profiles import StationProfile, load_profile

__all__ = ["build_rig", "build_lights", "build_imager", "sequence_config"]


def build_lights(profile: StationProfile) -> LightController:
    """The profile's light controller (not opened)."""
    cfg = profile.lights
    if cfg.kind == "simulated":
        from drivers.lights.simulated import SimulatedLightController

        return SimulatedLightController()
    from drivers.lights.serial import SerialLightController

    return SerialLightController(cfg.port, baudrate=cfg.baud, timeout=cfg.timeout_s,
                                 watchdog_ms=int(round(cfg.watchdog_s * 1000)))


def build_imager(profile: StationProfile, lights: LightController, geometry: LightModel | None = None) -> Imager:
    """The profile's imager (not opened); a simulated camera watches ``lights``.

    A simulated camera renders under ``geometry`` if given, else under the
    profile's true lights (:meth:`StationProfile.true_light_model`: the
    nominal geometry with ``[simulation]`` deviations).
    """
    cfg = profile.imager
    roi = None if cfg.roi is None else tuple(cfg.roi)
    if cfg.kind == "simulated":
        from algorithms.render import carton_surface
        from drivers.cameras.simulated import SimulatedCamera, render_shape

        sim = profile.simulation
        w, h = cfg.size
        rh, rw = render_shape((h, w))  # big sensors: a smaller render (same field of view), up-sampled
        ps = profile.geometry.pixel_size_mm * w / rw
        parts = None
        if sim.defects is not None:  # a seeded mix of bad parts (algorithms/render/defects.py)
            from algorithms.render.defects import PartLine

            parts = PartLine((rh, rw), sim.defects.mix(), pixel_size_mm=ps, foil_shape=sim.foil_shape,
                             foil_offset_mm=tuple(sim.foil_offset_mm), print_seed=sim.seed)
            surface = parts.good
        else:
            surface = carton_surface((rh, rw), pixel_size_mm=ps, foil_shape=sim.foil_shape,
                                     foil_offset_mm=tuple(sim.foil_offset_mm), seed=sim.seed)
        return SimulatedCamera(surface, geometry or profile.true_light_model(), profile.channels, lights.state,
                               exposure_ms=cfg.exposure, gain=cfg.gain, bits=cfg.bits, noise_sigma=sim.noise_sigma,
                               full_well=sim.full_well, black_level=sim.black_level, roi=roi, seed=sim.seed,
                               sensor_shape=(h, w), parts=parts)
    if cfg.kind == "replay":
        from drivers.cameras.replay import ReplayCamera

        return ReplayCamera(cfg.path, roi=roi, exposure_ms=cfg.exposure)
    if cfg.kind == "opencv":
        from drivers.cameras.opencv import OpenCVCamera

        return OpenCVCamera(cfg.device, roi=roi, exposure_ms=cfg.exposure, gain=cfg.gain,
                            flush_frames=cfg.flush_frames, colour=cfg.mode == "Color")
    if cfg.kind == "aravis":
        from drivers.cameras.aravis import AravisCamera

        return AravisCamera(None if cfg.device is None else str(cfg.device), exposure_us=cfg.exposure * 1000.0,
                            gain=cfg.gain, pixel_format=cfg.genicam_pixel_format(), trigger=cfg.trigger,
                            trigger_pulse=lights.trigger if cfg.trigger == "line1" else None,
                            packet_size=cfg.packet_size, timeout_s=profile.sequence.grab_timeout_s, roi=roi)
    from drivers.scanner.sane import SaneScanner

    return SaneScanner(None if cfg.device is None else str(cfg.device), resolution_dpi=cfg.resolution_dpi or 200,
                       mode=cfg.mode, bits=16 if cfg.bits > 8 else 8, roi=roi or (0, 0, 800, 800),
                       options=dict(cfg.options))


def sequence_config(profile: StationProfile) -> SequenceConfig:
    """``[sequence]`` + ``[lights]`` as the rig's :class:`~drivers.rig.SequenceConfig`."""
    s = profile.sequence
    return SequenceConfig(
        channels=tuple(profile.channels), level=profile.lights.level, exposure_ms=tuple(profile.exposures()),
        settle_ms=s.settle_ms, dark_frame=s.dark_frame, ambient_frame=s.ambient_frame,
        grab_timeout_s=s.grab_timeout_s, timeout_s=s.timeout_s, retries=s.retries,
    )


def build_rig(profile: StationProfile | str, *, lights: LightController | None = None,
              imager: Imager | None = None) -> Rig:
    """A rig for ``profile`` (a profile or a name/path for :func:`~server.profiles.load_profile`).

    Parameters
    ----------
    lights, imager : optional
        Use these devices instead of the profile's (e.g. a serial controller
        on a simavr pty with the simulated camera).
    """
    if isinstance(profile, str):
        profile = load_profile(profile)
    geometry = profile.geometry.light_model()
    lights = lights if lights is not None else build_lights(profile)
    imager = imager if imager is not None else build_imager(profile, lights)
    return Rig(lights, imager, geometry, sequence_config(profile), name=profile.name,
               pixel_size_mm=profile.geometry.pixel_size_mm,
               meta={"profile": profile.name, "simulated": profile.is_simulated})
