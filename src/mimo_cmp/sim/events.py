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
* :class:`ValveStick` -- one valve keeps the command it saw on the sample before ``t_start``.

The simulator records what the controller *read* in ``SimResult.y`` (faulty during a
sensor fault) and the true pressures in ``SimResult.p``: judge sensor-fault scenarios
on ``signal="true"``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["Event", "SupplyDrop", "Leak", "PadLoad", "SensorFreeze", "SensorDropout", "ValveStick",
           "EventSchedule", "check_events"]


def _time(name, v, *, allow_inf=False):
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number of seconds, got {v!r}") from None
    if math.isnan(v) or v < 0 or (math.isinf(v) and not allow_inf):
        raise ValueError(f"{name} must be {'>= 0 (inf allowed)' if allow_inf else 'finite and >= 0'} s, got {v}")
    return v


def _chamber(v):
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 1 <= int(v) <= 4:
        raise ValueError(f"chamber must be an integer 1..4 (1 = centre), got {v!r}")
    return int(v)


@dataclass(frozen=True, kw_only=True)
class Event:
    """Base of every event: active on ``t_start <= t < t_end`` (s)."""

    t_start: float
    t_end: float = math.inf

    def __post_init__(self):
        object.__setattr__(self, "t_start", _time("t_start", self.t_start))
        object.__setattr__(self, "t_end", _time("t_end", self.t_end, allow_inf=True))
        if not self.t_end > self.t_start:
            raise ValueError(f"t_end ({self.t_end}) must be later than t_start ({self.t_start})")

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
        f = float(self.fraction)
        if not (0.0 < f < 1.0):
            raise ValueError(f"fraction must be in (0, 1), got {self.fraction!r}")
        object.__setattr__(self, "fraction", f)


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
        g = float(self.conductance)
        if not (np.isfinite(g) and g > 0):
            raise ValueError(f"conductance must be finite and > 0 cm^3/s/kPa, got {self.conductance!r}")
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
        v = np.array(self.volume, dtype=float).reshape(-1)
        if v.size == 1:
            v = np.full(4, v[0])
        if v.shape != (4,) or not np.all(np.isfinite(v)):
            raise ValueError(f"volume must be a finite number or 4 numbers (cm^3), got {self.volume!r}")
        object.__setattr__(self, "volume", tuple(v.tolist()))
        r = float(self.ramp)
        if not (np.isfinite(r) and r > 0):
            raise ValueError(f"ramp must be finite and > 0 s, got {self.ramp!r}")
        object.__setattr__(self, "ramp", r)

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
        v = float(self.value)
        if not np.isfinite(v):
            raise ValueError(f"value must be a finite pressure in kPa, got {self.value!r}")
        object.__setattr__(self, "value", v)


@dataclass(frozen=True, kw_only=True)
class ValveStick(Event):
    """Valve ``chamber`` keeps the command it saw on the sample before ``t_start``."""

    chamber: int = 1

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "chamber", _chamber(self.chamber))


def check_events(events) -> tuple:
    """Validate a sequence of events; returns them as a tuple."""
    if events is None:
        return ()
    if isinstance(events, Event):
        events = (events,)
    try:
        events = tuple(events)
    except TypeError:
        raise TypeError(f"events must be a sequence of Event objects, got {type(events).__name__}") from None
    for e in events:
        if not isinstance(e, Event) or type(e) is Event:
            raise TypeError(f"events must be SupplyDrop, Leak, PadLoad, SensorFreeze, SensorDropout or ValveStick "
                            f"objects, got {e!r}")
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
    """

    valve_scale: np.ndarray | None = None
    fill_scale: np.ndarray | None = None
    leak: np.ndarray | None = None
    pad_volume: np.ndarray | None = None
    freeze: np.ndarray | None = None
    dropout: np.ndarray | None = None
    dropout_value: np.ndarray | None = None
    stick: np.ndarray | None = None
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
        return out
