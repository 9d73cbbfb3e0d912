"""Disturbances and faults that happen during a scenario.

An event is a small frozen dataclass handed to :class:`~mimo_cmp.sim.scenario.Scenario`
(``events=(...)``). The simulator applies it; no controller is told about it (they are
unmeasured disturbances and undetected faults). Chambers are numbered 1..4 as in the
paper (1 the centre); times are seconds from the start of the scenario; an event is
active on the samples ``t_k`` with ``t_start <= t_k < t_end`` (to ``1e-9 dt`` of rounding).

Physical disturbances (they change the plant's equations, :func:`mimo_cmp.plants.head.dynamics`):

* :class:`SupplyDrop` -- the supply behind the regulators falls: each regulator's gain
  ``K`` and its fill capacity ``fill_max`` are scaled by ``1 - fraction`` (venting is
  unaffected). A simplification of a pressure regulator whose output, and the flow it
  can deliver, shrink with its supply.
* :class:`Leak` -- an extra outflow ``conductance * p`` (standard cm^3/s) from one chamber
  to the atmosphere (a worn seal or a cracked fitting).
* :class:`PadLoad` -- the pad pushes the diaphragm in: each chamber's volume falls by
  ``volume`` cm^3, linearly over ``ramp`` s (gas is compressed, pressure rises until the
  controller vents it). Within a sample the displaced volume is interpolated linearly
  between its values at the two sample instants, so a ramp that starts and ends on
  samples is exact and a shorter one is spread over one sample.

Faults (they change what the controller reads or what the valve does):

* :class:`SensorFreeze` -- the reading of one chamber stays at its last value before ``t_start``;
* :class:`SensorDropout` -- the reading is replaced by ``value`` kPa (signal loss; 0 by default);
* :class:`SensorBias` -- the reading is offset by ``bias`` kPa (a step in the sensor's offset);
* :class:`SensorDrift` -- the reading drifts away at ``rate`` kPa/s from ``t_start`` on;
* :class:`NoiseBurst` -- the sensor noise of one chamber is ``factor`` times its nominal level
  (a loose connector, electromagnetic interference);
* :class:`ValveStick` -- one valve keeps the command it saw on the sample before ``t_start``;
* :class:`SupplyLoss` -- the supply behind the regulators is lost: no regulator can fill, and
  each regulator's output falls to atmosphere (gain and fill capacity 0), so the chambers vent
  through their valves unless something closes them.

The simulator records what the controller *read* in ``SimResult.y`` (faulty during a
sensor fault) and the true pressures in ``SimResult.p``: judge sensor-fault scenarios
on ``signal="true"``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from mimo_cmp import validation

__all__ = ["Event", "SupplyDrop", "SupplyLoss", "Leak", "PadLoad", "SensorFreeze", "SensorDropout", "SensorBias",
           "SensorDrift", "NoiseBurst", "ValveStick", "EventSchedule", "check_events", "SENSOR_FAULTS"]


def _time(name, v, *, allow_inf=False):
    return validation.nonnegative(name, v, unit="s", allow_inf=allow_inf)


def _chamber(v):
    return validation.integer("chamber (1 = centre)", v, lo=1, hi=4)


@dataclass(frozen=True, kw_only=True)
class Event:
    """Base of every event: active on ``t_start <= t < t_end`` (s)."""

    t_start: float
    t_end: float = math.inf

    def __post_init__(self):
        object.__setattr__(self, "t_start", _time("t_start", self.t_start))
        object.__setattr__(self, "t_end", _time("t_end", self.t_end, allow_inf=True))
        if not self.t_end > self.t_start:
            raise validation.InputValueError(f"t_end ({self.t_end:g} s) must be later than t_start "
                                             f"({self.t_start:g} s)")

    def to_dict(self) -> dict:
        """``{"kind": class name, **fields}`` (arrays as lists, ``inf`` as the string ``"inf"``)."""
        d = {"kind": type(self).__name__}
        for k, v in asdict(self).items():
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, float) and math.isinf(v):
                v = "inf"
            d[k] = v
        return d

    def active(self, t, dt):
        """Boolean mask over the sample instants ``t`` (s)."""
        eps = 1e-9 * dt
        t = np.asarray(t, dtype=float)
        return (t + eps >= self.t_start) & (t + eps < self.t_end)


@dataclass(frozen=True, kw_only=True)
class SupplyDrop(Event):
    """Supply pressure drop: regulator gains and fill capacities times ``1 - fraction``.

    Parameters
    ----------
    t_start, t_end : float, s
    fraction : float in (0, 1)
        Relative loss of the supply.
    """

    fraction: float = 0.2

    def __post_init__(self):
        super().__post_init__()
        f = validation.real("fraction", self.fraction, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
        object.__setattr__(self, "fraction", f)


@dataclass(frozen=True, kw_only=True)
class SupplyLoss(Event):
    """The supply is lost: every regulator's gain and fill capacity are 0 while active (venting still works).

    Parameters
    ----------
    t_start, t_end : float, s
    """


@dataclass(frozen=True, kw_only=True)
class Leak(Event):
    """Slow leak from one chamber: extra outflow ``conductance * p`` (standard cm^3/s).

    Parameters
    ----------
    chamber : int, 1..4
    t_start, t_end : float, s
    conductance : float, cm^3/s per kPa, > 0
    """

    chamber: int = 1
    conductance: float = 0.2

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "chamber", _chamber(self.chamber))
        g = validation.positive("conductance", self.conductance, unit="cm^3/s per kPa")
        object.__setattr__(self, "conductance", g)


@dataclass(frozen=True, kw_only=True)
class PadLoad(Event):
    """A step in pad load: the diaphragm is pushed in by ``volume`` cm^3 per chamber.

    Parameters
    ----------
    t_start : float, s
        Start of the ramp. (``t_end`` is not used: the load stays.)
    volume : float or (4,) array_like, cm^3
        Volume lost by each chamber (negative: the load is relieved).
    ramp : float, s, > 0
        Duration of the linear ramp.
    """

    volume: float | tuple = 1.0
    ramp: float = 0.05

    def __post_init__(self):
        super().__post_init__()
        v = validation.per_element("volume", self.volume, 4, unit="cm^3")
        object.__setattr__(self, "volume", tuple(v.tolist()))
        object.__setattr__(self, "ramp", validation.positive("ramp", self.ramp, unit="s"))

    def displaced(self, t):
        """Displaced volume at instants ``t`` (s), cm^3, shape ``(len(t), 4)``."""
        frac = np.clip((np.asarray(t, dtype=float) - self.t_start) / self.ramp, 0.0, 1.0)
        return frac[:, None] * np.array(self.volume)[None, :]


@dataclass(frozen=True, kw_only=True)
class SensorFreeze(Event):
    """The reading of ``chamber`` stays at its last value before ``t_start``."""

    chamber: int = 1

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "chamber", _chamber(self.chamber))


@dataclass(frozen=True, kw_only=True)
class SensorDropout(Event):
    """The reading of ``chamber`` is replaced by ``value`` (kPa) while active."""

    chamber: int = 1
    value: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "chamber", _chamber(self.chamber))
        object.__setattr__(self, "value", validation.real("value", self.value, unit="kPa"))


@dataclass(frozen=True, kw_only=True)
class SensorBias(Event):
    """The reading of ``chamber`` is offset by ``bias`` kPa while active (before clipping and the A/D)."""

    chamber: int = 1
    bias: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "chamber", _chamber(self.chamber))
        object.__setattr__(self, "bias", validation.real("bias", self.bias, unit="kPa"))


@dataclass(frozen=True, kw_only=True)
class SensorDrift(Event):
    """The reading of ``chamber`` drifts at ``rate`` kPa/s from ``t_start`` (offset ``rate (t - t_start)``)."""

    chamber: int = 1
    rate: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "chamber", _chamber(self.chamber))
        object.__setattr__(self, "rate", validation.real("rate", self.rate, unit="kPa/s"))


@dataclass(frozen=True, kw_only=True)
class NoiseBurst(Event):
    """The sensor noise of ``chamber`` is ``factor`` times its nominal standard deviation while active."""

    chamber: int = 1
    factor: float = 10.0

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "chamber", _chamber(self.chamber))
        object.__setattr__(self, "factor", validation.positive("factor", self.factor))


@dataclass(frozen=True, kw_only=True)
class ValveStick(Event):
    """Valve ``chamber`` keeps the command it saw on the sample before ``t_start``."""

    chamber: int = 1

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "chamber", _chamber(self.chamber))


#: the events that change what a sensor reads (judge those scenarios on the true pressures)
SENSOR_FAULTS = ("SensorFreeze", "SensorDropout", "SensorBias", "SensorDrift", "NoiseBurst")


def check_events(events) -> tuple:
    """Validate a sequence of events; returns them as a tuple.

    Parameters
    ----------
    events : Event, sequence of Event, or None

    Returns
    -------
    tuple of Event

    Raises
    ------
    TypeError
        Something that is not a sequence of :class:`Event` subclasses (a string, a dict,
        the base class ``Event`` itself, an event class instead of an instance).
    """
    kinds = ", ".join(__all__[1:11])
    if events is None:
        return ()
    if isinstance(events, Event):
        events = (events,)
    if isinstance(events, (str, bytes, dict)):
        raise validation.InputTypeError(f"events must be a sequence of Event objects ({kinds}), "
                                        f"got a {type(events).__name__}: {events!r:.60}")
    try:
        events = tuple(events)
    except TypeError:
        raise validation.InputTypeError(f"events must be a sequence of Event objects ({kinds}), "
                                        f"got {type(events).__name__}") from None
    for e in events:
        if not isinstance(e, Event) or type(e) is Event:
            hint = " (a class: call it, e.g. Leak(t_start=1.0))" if isinstance(e, type) else ""
            raise validation.InputTypeError(f"events must be Event objects ({kinds}), got {e!r:.60}{hint}")
    return events


@dataclass
class EventSchedule:
    """The events of a batch as per-sample arrays (built by the simulator).

    Attributes (``n`` samples, ``B`` runs; ``None`` where no run has such an event)
    ----------
    valve_scale, fill_scale : (n, B, 4) ndarray
        Factors on the regulator gain and the fill capacity.
    leak : (n, B, 4) ndarray, cm^3/s/kPa
    pad_volume : (n + 1, B, 4) ndarray, cm^3
        Displaced volume at the sample instants (and at the end of the last sample).
    freeze, dropout, stick : (n, B, 4) bool ndarray
    dropout_value : (n, B, 4) ndarray, kPa
    sensor_offset : (n, B, 4) ndarray, kPa
        Added to the true pressure before the sensor reads it (bias and drift).
    noise_scale : (n, B, 4) ndarray
        Factor on the sensor noise (noise bursts).
    """

    valve_scale: np.ndarray | None = None
    fill_scale: np.ndarray | None = None
    leak: np.ndarray | None = None
    pad_volume: np.ndarray | None = None
    freeze: np.ndarray | None = None
    dropout: np.ndarray | None = None
    dropout_value: np.ndarray | None = None
    stick: np.ndarray | None = None
    sensor_offset: np.ndarray | None = None
    noise_scale: np.ndarray | None = None
    kinds: set = field(default_factory=set)

    @property
    def physical(self) -> bool:
        return any(a is not None for a in (self.valve_scale, self.leak, self.pad_volume))

    @classmethod
    def build(cls, event_lists, t, dt):
        """Per-sample arrays for ``event_lists`` (one tuple of events per run) at samples ``t``."""
        n, B = len(t), len(event_lists)
        out = cls()
        t_ext = np.append(t, t[-1] + dt) if n else np.array([0.0])

        def arr(name, fill, dtype=float, length=n):
            if getattr(out, name) is None:
                setattr(out, name, np.full((length, B, 4), fill, dtype=dtype))
            return getattr(out, name)

        for b, events in enumerate(event_lists):
            for e in events:
                out.kinds.add(type(e).__name__)
                on = e.active(t, dt)
                if isinstance(e, SupplyDrop):
                    arr("valve_scale", 1.0)[on, b, :] *= 1.0 - e.fraction
                    arr("fill_scale", 1.0)[on, b, :] *= 1.0 - e.fraction
                elif isinstance(e, SupplyLoss):
                    arr("valve_scale", 1.0)[on, b, :] = 0.0
                    arr("fill_scale", 1.0)[on, b, :] = 0.0
                elif isinstance(e, Leak):
                    arr("leak", 0.0)[on, b, e.chamber - 1] += e.conductance
                elif isinstance(e, PadLoad):
                    arr("pad_volume", 0.0, length=n + 1)[:, b, :] += e.displaced(t_ext)
                elif isinstance(e, SensorFreeze):
                    arr("freeze", False, bool)[on, b, e.chamber - 1] = True
                elif isinstance(e, SensorDropout):
                    arr("dropout", False, bool)[on, b, e.chamber - 1] = True
                    arr("dropout_value", 0.0)[on, b, e.chamber - 1] = e.value
                elif isinstance(e, ValveStick):
                    arr("stick", False, bool)[on, b, e.chamber - 1] = True
                elif isinstance(e, SensorBias):
                    arr("sensor_offset", 0.0)[on, b, e.chamber - 1] += e.bias
                elif isinstance(e, SensorDrift):
                    arr("sensor_offset", 0.0)[on, b, e.chamber - 1] += e.rate * (t[on] - e.t_start)
                elif isinstance(e, NoiseBurst):
                    arr("noise_scale", 1.0)[on, b, e.chamber - 1] *= e.factor
        return out
