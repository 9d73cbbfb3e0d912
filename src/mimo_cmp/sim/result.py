"""The result of a closed-loop simulation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mimo_cmp.units import kpa_to_psi


@dataclass(frozen=True, eq=False)
class SimResult:
    """Time-major record of one run, or of a batch of runs.

    Arrays are time-major: ``(n, 4)`` for one run, ``(n, B, 4)`` for a batch
    of ``B`` runs (index a batch with ``res[i]`` to get one run).

    Attributes
    ----------
    t : (n,) ndarray, s
        Sample instants.
    y : ndarray, kPa
        Measured pressures (sensor noise and A/D included): what the
        controller saw.
    p : ndarray, kPa
        True chamber pressures at the samples.
    u : ndarray, V
        Commands returned by the controller.
    u_valve : ndarray, V
        Commands the valves acted on (D/A quantisation and dead band applied).
    r : ndarray, kPa
        Set pressures.
    x : ndarray or None
        Full plant state ``(n, [B,] 15)`` if recorded.
    step_time : (n,) ndarray, s
        Wall time of each controller step (for the whole batch).
    status : (n,) ndarray of str
        Controller status per step (``"ok"`` or a solver status).
    fallback : (n,) bool ndarray
        A fallback command was applied.
    flags : dict of str -> ndarray
        Per-zone flags the controller reported (``StepInfo.flags``: a supervisor's detections and
        interventions), ``(n, 4)`` or ``(n, B, 4)`` bool each; empty when it reported none.
    meta : dict
        Scenario, controller and plant description (for manifests).
    p0 : ndarray or None, kPa
        The scenario's initial pressures ``(4,)`` or ``(B, 4)``: what the run started holding, as set
        pressures (the set point "before" a step at t = 0). The true pressure at t = 0 differs from
        it by the sensor's error under a feedback controller (the loop held the reading at ``p0``).
        ``None``: unknown (then metrics take ``p[0]``).
    """

    t: np.ndarray
    y: np.ndarray
    p: np.ndarray
    u: np.ndarray
    u_valve: np.ndarray
    r: np.ndarray
    x: np.ndarray | None = None
    step_time: np.ndarray | None = None
    status: np.ndarray | None = None
    fallback: np.ndarray | None = None
    flags: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    p0: np.ndarray | None = None

    @property
    def batch_size(self) -> int | None:
        """Number of runs in a batch, ``None`` for a single run."""
        return None if self.y.ndim == 2 else self.y.shape[1]

    @property
    def dt(self) -> float:
        """Sample time, s."""
        return float(self.t[1] - self.t[0]) if self.t.size > 1 else float(self.meta.get("dt", 0.01))

    def __len__(self):
        if self.batch_size is None:
            raise TypeError("a single-run SimResult has no length; use .t.size for the samples")
        return self.batch_size

    def __getitem__(self, i) -> "SimResult":
        if self.batch_size is None:
            raise TypeError("a single-run SimResult cannot be indexed")
        pick = lambda a: None if a is None else a[:, i]  # noqa: E731
        return SimResult(
            t=self.t, y=pick(self.y), p=pick(self.p), u=pick(self.u), u_valve=pick(self.u_valve),
            r=pick(self.r), x=pick(self.x), step_time=self.step_time, status=self.status,
            fallback=self.fallback, flags={k: pick(v) for k, v in self.flags.items()},
            meta={**self.meta, "batch_index": int(i)}, p0=None if self.p0 is None else self.p0[i],
        )

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def to_pandas(self):
        """Wide ``pandas.DataFrame`` of one run: ``t`` plus, per zone, ``y``, ``p``, ``r`` (kPa) and ``u`` (V).

        Column names carry the unit: ``y1_kpa``, ``u1_v``, ...; psi columns
        ``y1_psi`` are added for reading.
        """
        import pandas as pd

        if self.batch_size is not None:
            raise TypeError("to_pandas() is for one run; use res[i].to_pandas()")
        cols = {"t_s": self.t}
        for z in range(self.y.shape[-1]):
            cols[f"r{z + 1}_kpa"] = self.r[:, z]
            cols[f"y{z + 1}_kpa"] = self.y[:, z]
            cols[f"p{z + 1}_kpa"] = self.p[:, z]
            cols[f"y{z + 1}_psi"] = kpa_to_psi(self.y[:, z])
            cols[f"u{z + 1}_v"] = self.u[:, z]
        return pd.DataFrame(cols)

    def plot(self, *, unit="psi", zones=None, axes=None, label=None, true_pressure=False):
        """Plot pressures (with set pressures) and commands of one run.

        Parameters
        ----------
        unit : {"psi", "kPa"}
        zones : iterable of int, optional
            Zones to show, 1-based (default all).
        axes : (2,) sequence of matplotlib Axes, optional
        label : str, optional
            Prefix of the legend entries.
        true_pressure : bool
            Plot the true pressures instead of the sensor readings.

        Returns
        -------
        (2,) array of matplotlib Axes
        """
        import matplotlib.pyplot as plt

        if self.batch_size is not None:
            raise TypeError("plot() is for one run; use res[i].plot()")
        if unit not in ("psi", "kPa"):
            raise ValueError("unit must be 'psi' or 'kPa'")
        conv = kpa_to_psi if unit == "psi" else (lambda v: v)
        zones = range(1, self.y.shape[-1] + 1) if zones is None else list(zones)
        if axes is None:
            _, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
        pre = f"{label} " if label else ""
        sig = self.p if true_pressure else self.y
        for z in zones:
            (line,) = axes[0].plot(self.t, conv(sig[:, z - 1]), label=f"{pre}zone {z}")
            axes[0].plot(self.t, conv(self.r[:, z - 1]), ls="--", lw=0.8, color=line.get_color())
            axes[1].plot(self.t, self.u[:, z - 1], color=line.get_color(), label=f"{pre}zone {z}")
        axes[0].set_ylabel(f"pressure [{unit}]")
        axes[1].set_ylabel("command [V]")
        axes[1].set_xlabel("t [s]")
        axes[0].legend(fontsize="small")
        return np.asarray(axes)
