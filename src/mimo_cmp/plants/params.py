"""Parameters of the polishing head, its valves and its sensors.

Three frozen, validated dataclasses, stored together in one TOML file:

* :class:`HeadParams`: the physics (chambers, shared walls, membrane creep,
  valve dynamics). Chamber arrays have shape ``(4,)``, wall arrays ``(3,)``
  (walls between zones (1,2), (2,3), (3,4)).
* :class:`ActuatorParams`: the D/A converter and the command range of the
  electro-pneumatic proportional valves.
* :class:`SensorParams`: the pressure sensors and their A/D converter.

:class:`Plant` bundles the three.

One default head: every field's default is the calibrated value shipped with the
package (``data/default_head.toml``, written by ``mimo-cmp run calibration --install``),
so ``Plant()``, ``Plant.default()``, ``HeadParams()`` and a parameter file that gives only
some keys all mean the calibrated head (a partial file changes only what it names). The
assumptions the calibration starts from are :data:`HEAD_ASSUMPTIONS`, used only there.
A parameter file with no parameter at all is refused (an empty file is a mistake).

Units: kPa (gauge) for pressures, s, V, cm^3 for volumes and standard cm^3/s
for flows (gas volume at ``p_atm``).
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path

import numpy as np

from mimo_cmp import validation
from mimo_cmp.units import P_ATM_KPA

if sys.version_info >= (3, 11):  # pragma: no cover - version switch
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

N_ZONES = 4
N_WALLS = N_ZONES - 1
#: Rated command range of the proportional valves, V. A parameter file may
#: narrow it but never exceed it.
VALVE_RATED_RANGE_V = (0.0, 10.0)
#: Assumed decay time constant of a sealed chamber through its leak, s (``docs/model.md``): the
#: documented leak assumption, ``leak_i = volume_i / (p_atm * LEAK_DECAY_TAU_S)``.
LEAK_DECAY_TAU_S = 300.0

DEFAULT_PARAMS_FILE = "default_head.toml"
#: The documented variant heads shipped next to the default (partial files: the default with some keys
#: changed, each meeting every calibration target; ``docs/variants.md``): name -> file in ``mimo_cmp.data``.
VARIANTS = {"damped_outer": "variant_damped_outer.toml", "stiff_walls": "variant_stiff_walls.toml"}

#: The documented assumptions the calibration starts from (``mimo_cmp.calibration.fit``), before
#: the flow resistances, the valve lag and the fill/vent limits are fitted; every other value of the
#: shipped default is one of these. Units as in :class:`HeadParams`.
HEAD_ASSUMPTIONS = {
    "volume": [70.0, 50.0, 40.0, 15.0],
    "compliance": [0.05, 0.04, 0.03, 0.01],
    "resistance": [0.4, 0.5, 0.55, 1.0],
    "fill_max": [60.0, 45.0, 36.0, 14.0],
    "vent_max": [60.0, 45.0, 36.0, 14.0],
    "creep_gain": [0.5, 0.35, 0.28, 0.1],
    "creep_tau": 1.5,
    "wall_max": [0.5, 1.0, 0.5],
    "wall_psat": [4.5, 4.5, 4.5],
    "wall_tau": 0.02,
    "valve_gain": [10.0, 10.0, 10.0, 10.0],
    "valve_tau": [0.033, 0.033, 0.033, 0.033],
    "leak": [v / (P_ATM_KPA * LEAK_DECAY_TAU_S) for v in (70.0, 50.0, 40.0, 15.0)],
    "p_atm": P_ATM_KPA,
}


@functools.lru_cache(maxsize=1)
def _shipped() -> dict:
    """The sections of the shipped parameter file, as plain values (read once)."""
    ref = resources.files("mimo_cmp.data").joinpath(DEFAULT_PARAMS_FILE)
    with ref.open("rb") as fh:
        data = tomllib.load(fh)
    return {k: v for k, v in data.items() if k != "meta"}


def _calibrated(section: str, name: str):
    """``default_factory`` of a field: its calibrated value in the shipped file (a fresh copy)."""
    v = _shipped()[section][name]
    return list(v) if isinstance(v, list) else v


def _as_array(name, value, length, *, positive=False, nonnegative=False):
    lo = 0.0 if (positive or nonnegative) else None
    return validation.per_element(name, value, length, lo=lo, lo_open=positive)


def _as_scalar(name, value, *, positive=False, nonnegative=False):
    lo = 0.0 if (positive or nonnegative) else None
    return validation.real(name, value, lo=lo, lo_open=positive)


def _as_bits(name, value):
    return validation.integer(name, value, lo=0, hi=24)


class _ParamsMixin:
    """Shared dict/TOML round trip and array-aware equality."""

    def to_dict(self) -> dict:
        """Plain-Python dictionary (lists for arrays), suitable for TOML/JSON."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    @classmethod
    def from_dict(cls, d: dict):
        """Build from a dictionary, rejecting unknown keys (typos hide bugs)."""
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown parameter(s) {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)

    def replace(self, **changes):
        """Copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self)
        )

    __hash__ = None


@dataclass(frozen=True, eq=False)
class HeadParams(_ParamsMixin):
    """Physical parameters of the four-chamber head (the plant's truth).

    Parameters
    ----------
    volume : (4,) array, cm^3
        Chamber volume ``V0_i`` at zero gauge pressure, walls straight.
    compliance : (4,) array, cm^3/kPa
        Fast elastic growth of the chamber's own membrane with its gauge
        pressure.
    resistance : (4,) array, kPa s / cm^3
        Linear flow resistance between valve outlet and chamber
        (``q = (p_valve - p) / R``, ``q`` in standard cm^3/s).
    fill_max, vent_max : (4,) array, cm^3/s
        Limits on the fill and vent flow (supply and orifice capacity).
    creep_gain : (4,) array, cm^3/kPa
        Amplitude of the slow membrane creep: steady-state extra volume per
        kPa of gauge pressure.
    creep_tau : float, s
        Time constant ``tau_v`` of the creep (paper Eq. (1)).
    wall_max : (3,) array, cm^3
        Largest volume a shared wall displaces when it reaches its support.
    wall_psat : (3,) array, kPa
        Pressure difference scale of the wall's saturation:
        ``w_eq = wall_max * tanh((p_i - p_j) / wall_psat)``.
    wall_tau : float, s
        Time constant of the fast elastic wall deflection.
    valve_gain : (4,) array, kPa/V
        Static gain of the proportional valves.
    valve_tau : (4,) array, s
        First-order lag of the valves (0.1 s response time = 3 tau).
    leak : (4,) array, cm^3/s per kPa
        Conductance of each chamber's small leak to the atmosphere (seals, fittings, the
        rotary union): extra outflow ``leak * p`` (standard cm^3/s). The valve supplies it in
        steady state, so holding ``p`` takes ``(1 + R leak) p / K`` volts.
    p_atm : float, kPa (absolute)
        Ambient pressure.
    """

    volume: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "volume"))
    compliance: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "compliance"))
    resistance: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "resistance"))
    fill_max: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "fill_max"))
    vent_max: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "vent_max"))
    creep_gain: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "creep_gain"))
    creep_tau: float = field(default_factory=functools.partial(_calibrated, "head", "creep_tau"))
    wall_max: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "wall_max"))
    wall_psat: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "wall_psat"))
    wall_tau: float = field(default_factory=functools.partial(_calibrated, "head", "wall_tau"))
    valve_gain: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "valve_gain"))
    valve_tau: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "valve_tau"))
    leak: np.ndarray = field(default_factory=functools.partial(_calibrated, "head", "leak"))
    p_atm: float = field(default_factory=functools.partial(_calibrated, "head", "p_atm"))

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen)
        for name in ("volume", "resistance", "fill_max", "vent_max", "valve_gain", "valve_tau"):
            set_(name, _as_array(name, getattr(self, name), N_ZONES, positive=True))
        for name in ("compliance", "creep_gain", "leak"):
            set_(name, _as_array(name, getattr(self, name), N_ZONES, nonnegative=True))
        set_("wall_max", _as_array("wall_max", self.wall_max, N_WALLS, nonnegative=True))
        set_("wall_psat", _as_array("wall_psat", self.wall_psat, N_WALLS, positive=True))
        for name in ("creep_tau", "wall_tau", "p_atm"):
            set_(name, _as_scalar(name, getattr(self, name), positive=True))
        # A wall may not displace more than half the smaller neighbour: beyond that
        # the model (and the real diaphragm) is outside its range.
        vmin = np.minimum(self.volume[:-1], self.volume[1:])
        if np.any(self.wall_max >= 0.5 * vmin):
            raise ValueError(
                f"wall_max {self.wall_max.tolist()} cm^3 must stay below half the smaller adjacent "
                f"chamber volume {(0.5 * vmin).tolist()} cm^3"
            )

    @property
    def n_zones(self) -> int:
        """Number of chambers (4)."""
        return N_ZONES


@dataclass(frozen=True, eq=False)
class ActuatorParams(_ParamsMixin):
    """D/A converter, command range and minimum response of the valves.

    Parameters
    ----------
    u_min, u_max : float, V
        Command range; must lie inside the valves' rated 0..10 V.
    dac_bits : int
        Resolution of the D/A converter over ``[u_min, u_max]``; 0 disables
        quantisation.
    deadband : float, V
        Resolution (minimum response): a command change smaller than this does not move
        the valve (solenoid inertia, spring preload, friction; paper section 4; the
        "sensitivity" of a regulator's datasheet).
    hysteresis : float, V
        Width of the valve's hysteresis band: the output follows the command on the rising
        branch and lags it by up to ``hysteresis`` volts when the command falls (the
        difference between the rising and falling characteristics of a datasheet). At the
        bottom of the command range the valve vents whatever its history.
    """

    u_min: float = field(default_factory=functools.partial(_calibrated, "actuator", "u_min"))
    u_max: float = field(default_factory=functools.partial(_calibrated, "actuator", "u_max"))
    dac_bits: int = field(default_factory=functools.partial(_calibrated, "actuator", "dac_bits"))
    deadband: float = field(default_factory=functools.partial(_calibrated, "actuator", "deadband"))
    hysteresis: float = field(default_factory=functools.partial(_calibrated, "actuator", "hysteresis"))

    def __post_init__(self):
        lo, hi = VALVE_RATED_RANGE_V
        u_min = _as_scalar("u_min", self.u_min)
        u_max = _as_scalar("u_max", self.u_max)
        if not (lo <= u_min < u_max <= hi):
            raise ValueError(
                f"valve command range [{u_min}, {u_max}] V must satisfy {lo} <= u_min < u_max <= {hi} V "
                "(the valves' rated range)"
            )
        object.__setattr__(self, "u_min", u_min)
        object.__setattr__(self, "u_max", u_max)
        object.__setattr__(self, "dac_bits", _as_bits("dac_bits", self.dac_bits))
        db = _as_scalar("deadband", self.deadband, nonnegative=True)
        if db >= 0.1 * (u_max - u_min):
            raise ValueError(f"deadband {db} V is implausibly large (>= 10 % of the command range)")
        object.__setattr__(self, "deadband", db)
        hy = _as_scalar("hysteresis", self.hysteresis, nonnegative=True)
        if hy >= 0.1 * (u_max - u_min):
            raise ValueError(f"hysteresis {hy} V is implausibly large (>= 10 % of the command range)")
        object.__setattr__(self, "hysteresis", hy)


@dataclass(frozen=True, eq=False)
class SensorParams(_ParamsMixin):
    """Pressure sensors and their A/D converter.

    Parameters
    ----------
    noise_std : float, kPa
        Standard deviation of the white measurement noise.
    adc_bits : int
        A/D resolution over ``[p_min, p_max]``; 0 disables quantisation.
    p_min, p_max : float, kPa (gauge)
        Measuring range; readings are clipped to it. The range reaches a little
        below 0 so that noise on a vented chamber is not rectified into a bias.
    offset_max : float, kPa
        Half-width of the sensor's zero error at the time of a run (its accuracy class):
        each run and zone draws an offset uniformly in ``[-offset_max, offset_max]``
        (a rectangular distribution, as for a tolerance with nothing else known).
    span_max : float
        Half-width of the relative span (gain) error, drawn in the same way: the reading
        is ``(1 + span) p + offset``.
    drift_max : float, kPa/s
        Half-width of the slow zero drift during a run (warm-up, thermal zero shift): the
        offset moves at a rate drawn uniformly in ``[-drift_max, drift_max]``.

    The three errors of a run are drawn from the run's noise seed (a stream of their own,
    :func:`mimo_cmp.plants.actuators.sensor_errors`), so controllers compared on the same
    seed see the same sensor.
    """

    noise_std: float = field(default_factory=functools.partial(_calibrated, "sensor", "noise_std"))
    adc_bits: int = field(default_factory=functools.partial(_calibrated, "sensor", "adc_bits"))
    p_min: float = field(default_factory=functools.partial(_calibrated, "sensor", "p_min"))
    p_max: float = field(default_factory=functools.partial(_calibrated, "sensor", "p_max"))
    offset_max: float = field(default_factory=functools.partial(_calibrated, "sensor", "offset_max"))
    span_max: float = field(default_factory=functools.partial(_calibrated, "sensor", "span_max"))
    drift_max: float = field(default_factory=functools.partial(_calibrated, "sensor", "drift_max"))

    def __post_init__(self):
        object.__setattr__(self, "noise_std", _as_scalar("noise_std", self.noise_std, nonnegative=True))
        object.__setattr__(self, "adc_bits", _as_bits("adc_bits", self.adc_bits))
        p_min = _as_scalar("p_min", self.p_min)
        p_max = _as_scalar("p_max", self.p_max)
        if not p_min < p_max:
            raise ValueError(f"sensor range must have p_min < p_max, got [{p_min}, {p_max}] kPa")
        object.__setattr__(self, "p_min", p_min)
        object.__setattr__(self, "p_max", p_max)
        object.__setattr__(self, "offset_max", _as_scalar("offset_max", self.offset_max, nonnegative=True))
        span = validation.real("span_max", self.span_max, lo=0.0, hi=0.05)
        object.__setattr__(self, "span_max", span)
        object.__setattr__(self, "drift_max", _as_scalar("drift_max", self.drift_max, nonnegative=True))

    @property
    def ideal(self) -> bool:
        """No noise, no quantisation, no offset, span error or drift (the reading is the pressure)."""
        return (self.noise_std == 0 and self.adc_bits == 0 and self.offset_max == 0 and self.span_max == 0
                and self.drift_max == 0)


@dataclass(frozen=True, eq=False)
class Plant(_ParamsMixin):
    """The complete plant: head physics, actuators and sensors."""

    head: HeadParams = field(default_factory=HeadParams)
    actuator: ActuatorParams = field(default_factory=ActuatorParams)
    sensor: SensorParams = field(default_factory=SensorParams)

    def __post_init__(self):
        for name, cls in (("head", HeadParams), ("actuator", ActuatorParams), ("sensor", SensorParams)):
            v = getattr(self, name)
            if isinstance(v, dict):
                object.__setattr__(self, name, cls.from_dict(v))
            elif not isinstance(v, cls):
                raise TypeError(f"{name} must be a {cls.__name__} or a dict, got {type(v).__name__}")

    def to_dict(self) -> dict:
        return {"head": self.head.to_dict(), "actuator": self.actuator.to_dict(), "sensor": self.sensor.to_dict()}

    @classmethod
    def from_dict(cls, d: dict):
        unknown = set(d) - {"head", "actuator", "sensor", "meta"}
        if unknown:
            raise ValueError(f"unknown section(s) {sorted(unknown)} in plant parameters")
        return cls(
            head=HeadParams.from_dict(d.get("head", {})),
            actuator=ActuatorParams.from_dict(d.get("actuator", {})),
            sensor=SensorParams.from_dict(d.get("sensor", {})),
        )

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return self.head == other.head and self.actuator == other.actuator and self.sensor == other.sensor

    __hash__ = None

    # --- TOML -----------------------------------------------------------
    @classmethod
    def from_toml(cls, path) -> "Plant":
        """Load from a TOML file with sections ``[head]``, ``[actuator]``, ``[sensor]``.

        A ``[meta]`` section (provenance written by the calibration) is
        allowed and ignored. Missing keys take the calibrated defaults (see the
        module docstring); a file without any parameter is refused.
        """
        path = Path(path)
        with path.open("rb") as fh:
            try:
                data = tomllib.load(fh)
            except tomllib.TOMLDecodeError as exc:
                raise ValueError(f"{path}: not valid TOML ({exc})") from exc
        try:
            plant = cls.from_dict(data)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: {exc}") from exc
        if not any(data.get(sec) for sec in ("head", "actuator", "sensor")):
            raise ValueError(f"{path}: no parameter in the file (sections [head], [actuator], [sensor] are empty or "
                             f"missing); give at least one, the others keep their calibrated defaults")
        return plant

    def to_toml(self, path, *, meta: dict | None = None) -> None:
        """Write to a TOML file (floats written with full precision: lossless)."""
        Path(path).write_text(dumps_toml(self.to_dict(), meta=meta))

    @classmethod
    def default(cls) -> "Plant":
        """The calibrated default plant shipped with the package (the same as ``Plant()``)."""
        return cls()


def variant_file(name: str) -> Path:
    """Path of a shipped variant head (:data:`VARIANTS`), for ``Plant.from_toml`` or ``--params``.

    Raises ``KeyError`` naming the known variants.
    """
    if name not in VARIANTS:
        raise KeyError(f"unknown variant head {name!r}; known: {', '.join(VARIANTS)}")
    return Path(str(resources.files("mimo_cmp.data").joinpath(VARIANTS[name])))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(sections: dict, *, meta: dict | None = None) -> str:
    """Write a two-level dictionary ``{section: {key: value}}`` as TOML."""
    lines = []
    if meta:
        sections = {"meta": meta, **sections}
    for sec, d in sections.items():
        lines.append(f"[{sec}]")
        for k, v in d.items():
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)
