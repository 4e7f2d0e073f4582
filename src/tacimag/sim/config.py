"""Simulator configuration: typed, with the ``quick`` (default) and ``paper`` presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

SENSOR_SIDES = ("left", "right", "both")
CALIBRATIONS = ("gelsight", "gelsight_mini")


@dataclass(frozen=True)
class SimConfig:
    """Everything about the simulator that is not the task.

    Attributes:
        camera_height, camera_width: scene camera images (``rgb_wrist``,
            ``rgb_front``), pixels.
        tactile_height, tactile_width: ``tactile_rgb`` image, pixels. The image
            always covers the sensor's whole field of view (about 14.2 x 18.9 mm
            for the GelSight R1.5 calibration); the resolution only sets the
            sampling.
        control_hz: policy steps per second; each step runs
            ``round(1 / (control_hz * physics_dt))`` physics steps.
        physics_dt: MuJoCo timestep, seconds.
        sensor_side: which finger carries a sensor: ``left``, ``right`` or
            ``both`` (both adds ``tactile_rgb_right`` / ``tactile_ff_right``).
        calibration: Taxim calibration used to shade TacRGB.
        render_cameras: render ``rgb_wrist`` and ``rgb_front`` (off only for
            tactile-only experiments and tests).
        gel_max_indentation_mm: deepest press of the gel (Taxim's press depth).
        gel_saturation_force_n: normal force at which the indentation reaches
            76% (tanh(1)) of its maximum; indentation = max * tanh(F / F_sat).
    """

    camera_height: int = 96
    camera_width: int = 96
    tactile_height: int = 120
    tactile_width: int = 160
    control_hz: float = 20.0
    physics_dt: float = 0.002
    sensor_side: str = "left"
    calibration: str = "gelsight"
    render_cameras: bool = True
    gel_max_indentation_mm: float = 1.2
    gel_saturation_force_n: float = 8.0

    @classmethod
    def quick(cls, **overrides) -> SimConfig:
        """Small images for CPU work (the default)."""
        return replace(cls(), **overrides)

    @classmethod
    def paper(cls, **overrides) -> SimConfig:
        """The paper's resolutions: 256x256 cameras, 240x320 TacRGB."""
        base = cls(camera_height=256, camera_width=256, tactile_height=240, tactile_width=320)
        return replace(base, **overrides)

    @classmethod
    def preset(cls, name: str, **overrides) -> SimConfig:
        presets = {"quick": cls.quick, "paper": cls.paper}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return presets[name](**overrides)

    @property
    def substeps(self) -> int:
        return max(1, round(1.0 / (self.control_hz * self.physics_dt)))

    def validate(self) -> None:
        """Raise ValueError naming the first impossible setting."""
        for name in ("camera_height", "camera_width", "tactile_height", "tactile_width"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not 8 <= value <= 4096:
                raise ValueError(f"impossible resolution {name}={value!r}: need an int in 8..4096")
        if self.tactile_height < 10 or self.tactile_width < 14:
            raise ValueError("tactile resolution must be at least 10x14 (the TacFF grid)")
        if not 1.0 <= self.control_hz <= 500.0:
            raise ValueError(f"control_hz={self.control_hz!r} out of range 1..500")
        if not 1e-4 <= self.physics_dt <= 0.01:
            raise ValueError(f"physics_dt={self.physics_dt!r} out of range 1e-4..1e-2 s")
        if self.sensor_side not in SENSOR_SIDES:
            raise ValueError(f"sensor_side={self.sensor_side!r}; choose one of {SENSOR_SIDES}")
        if self.calibration not in CALIBRATIONS:
            raise ValueError(f"calibration={self.calibration!r}; choose one of {CALIBRATIONS}")

    def to_dict(self) -> dict:
        return asdict(self)
