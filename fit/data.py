"""Training and evaluation arrays from any ``ka.dataset/1`` file.

Nothing here assumes the simulated cell: the bottle and the squeeze profile come from
the dataset's attributes, explorations at any sampling rate are resampled to the torque
model's grid, and the measured curves use the definitions of ``ka.curves``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ka.curves import (
    FLOW_T_S,
    STACKING_WIDTHS_MM,
    measured_flow_curve,
    measured_flow_operator,
    measured_stacking_curve,
)
from ka.dataset_records import Dataset, Liquid, Trial
from ka.features import liquid_feature

EXPLORE_DT_S = 0.02  # torque-model grid: 50 Hz resolves the 0.1–2.5 Hz band and the 1 s turn
EXPLORE_DURATION_S = 11.0
# Times of the scale-volume labels, s: the rapid close and the first gradual seconds, where
# a 10 cm line is drawn and the 1 s flow knots have three points (a training label that
# the scale record holds at 5 Hz; fit.greybox_fit.FitConfig.volume_weight). Shape [20].
VOLUME_T_S = np.round(np.arange(0.2, 4.0 + 1e-9, 0.2), 6)


class FitDataError(ValueError):
    """A dataset that cannot be fitted (no train liquids, a trial too short …)."""


@dataclasses.dataclass(frozen=True)
class TrialArrays:
    """Per-trial arrays of one split, aligned on the first axis (n trials).

    Attributes:
      ids, liquid_names: trial ids and their liquids. [n]
      liquid_index: index into ``liquids`` for each trial. [n]
      liquids: the distinct liquids, sorted. [L]
      feature: the 33-D feature. [n, 33]
      liquid_mass_g: total mass minus the empty bottle. [n]
      flow_ml_s: measured flow curve at ``FLOW_T_S``. [n, 18]
      stacking_ml_cm: measured stacking curve at ``STACKING_WIDTHS_MM`` (NaN if none). [n, 10]
      has_stacking: whether the trial's liquid has a stacking curve. [n]
      angle_rad, torque_nm: exploration resampled to ``EXPLORE_DT_S``. [n, T]
      fill_ml, density_g_ml, viscosity_cp: truth from the file (scoring only). [n]
      stacking_labelled: whether each width of ``STACKING_WIDTHS_MM`` lies within the
        thickness range of the liquid's labelled streams (outside it the measured curve is
        a straight-line guess, ``ka.curves.measured_stacking_curve``); None: all widths. [n, 10]
      volume_ml: the volume on the scale at ``VOLUME_T_S`` (:func:`measured_volume_ml`);
        None: not read. [n, 20]
      flow_operator: what each trial's flow label makes of a measured flow on the model's
        time grid G (:func:`flow_grid_operator`, :func:`with_flow_operators`); None: not
        built. float32 [n, 18, G]
    """

    ids: list[str]
    liquid_names: list[str]
    liquid_index: np.ndarray
    liquids: list[str]
    feature: np.ndarray
    liquid_mass_g: np.ndarray
    flow_ml_s: np.ndarray
    stacking_ml_cm: np.ndarray
    has_stacking: np.ndarray
    angle_rad: np.ndarray
    torque_nm: np.ndarray
    fill_ml: np.ndarray
    density_g_ml: np.ndarray
    viscosity_cp: np.ndarray
    stacking_labelled: np.ndarray | None = None
    volume_ml: np.ndarray | None = None
    flow_operator: np.ndarray | None = None

    def subset(self, mask: np.ndarray) -> TrialArrays:
        """The trials where ``mask`` is true (liquids re-indexed)."""
        idx = np.flatnonzero(mask)
        names = [self.liquid_names[i] for i in idx]
        liquids = sorted(set(names))
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out: dict[str, Any] = {k: (v[idx] if isinstance(v, np.ndarray) else v) for k, v in fields.items()}
        out.update(
            ids=[self.ids[i] for i in idx],
            liquid_names=names,
            liquids=liquids,
            liquid_index=np.array([liquids.index(n) for n in names], dtype=int),
        )
        return TrialArrays(**out)


def explore_grid_s(dt_s: float = EXPLORE_DT_S, duration_s: float = EXPLORE_DURATION_S) -> np.ndarray:
    """The torque model's uniform time grid 0, dt, …, duration, s."""
    return np.arange(int(round(duration_s / dt_s)) + 1) * dt_s


def explore_grid(
    t_s: np.ndarray, values: np.ndarray, dt_s: float = EXPLORE_DT_S, duration_s: float = EXPLORE_DURATION_S
) -> np.ndarray:
    """Resample an exploration signal to :func:`explore_grid_s` (held at the record's ends)."""
    return np.interp(explore_grid_s(dt_s, duration_s), t_s, values)


def measured_volume_ml(
    scale_t_s: np.ndarray, scale_mass_g: np.ndarray, density_g_ml: float, t_s: np.ndarray = VOLUME_T_S
) -> np.ndarray:
    """Volume on the scale since the squeeze started, ml, at ``t_s`` (s): the scale mass
    interpolated linearly between its samples (held at the record's ends), less its value
    at 0 s, over the density. No derivative, so no smoothing: the scale's own lag stays in
    it, as the model's measured flow keeps its learned lag. Shape of ``t_s``."""
    t, m = np.asarray(scale_t_s, float), np.asarray(scale_mass_g, float)
    return (np.interp(t_s, t, m) - np.interp(0.0, t, m)) / density_g_ml


def flow_grid_operator(scale_t_s: np.ndarray, scale_mass_g: np.ndarray, grid_t_s: np.ndarray) -> np.ndarray:
    """The flow label of this scale record as a linear map of a model's measured flow on
    the uniform grid ``grid_t_s`` (s, from 0; the physics' ``nozzle.time_grid``), ml/s per
    ml/s: the flow summed into a volume as ``physics.nozzle.measured_volume_ml`` sums it,
    read at the record's sample times (linear between grid points, held past the grid's
    end), and differentiated by the record's own smoothing spline
    (``ka.curves.measured_flow_operator``). A model's flow is then compared with the label
    through the smoothing that made the label, not read at the knots: the spline blurs
    the rapid close over its bandwidth, and a model read pointwise must fake that blur
    with its scale lag. Shape [18, G]."""
    grid = np.asarray(grid_t_s, float)
    dt = float(grid[1] - grid[0])
    t = np.asarray(scale_t_s, float)
    spline = measured_flow_operator(t, scale_mass_g)  # [18, S] ml/s per ml
    # Interpolation weights of the grid volume at each sample time [S, G].
    pos = np.clip((t - grid[0]) / dt, 0.0, grid.size - 1.0)
    lo = np.minimum(np.floor(pos).astype(int), grid.size - 2)
    frac = pos - lo
    interp = np.zeros((t.size, grid.size))
    interp[np.arange(t.size), lo] = 1.0 - frac
    interp[np.arange(t.size), lo + 1] = frac
    per_volume = spline @ interp  # [18, G] ml/s per ml of the grid's volume
    # The volume at grid point i is dt * sum_{j <= i} q_j: a flow at j counts at every i >= j.
    return np.cumsum(per_volume[:, ::-1], axis=1)[:, ::-1] * dt


def with_flow_operators(arrays: TrialArrays, ds: Dataset, grid_t_s: np.ndarray) -> TrialArrays:
    """``arrays`` with :attr:`TrialArrays.flow_operator` on ``grid_t_s`` from the scale
    records of its trials in ``ds``; FitDataError for a record that has none."""
    ops = []
    for tid in arrays.ids:
        sq = ds.trials[tid].squeeze
        try:
            ops.append(flow_grid_operator(sq.scale_t_s, sq.scale_mass_g, grid_t_s))
        except ValueError as exc:
            raise FitDataError(f"trial {tid}: {exc}") from None
    return dataclasses.replace(arrays, flow_operator=np.asarray(ops, np.float32))


def stacking_curve_of(liquid: Liquid) -> np.ndarray | None:
    """The measured stacking curve of a liquid, or None when it has fewer than 3 streams."""
    st = liquid.stacking
    if st is None or st.thickness_mm.size < 3:
        return None
    return measured_stacking_curve(st.volume_per_length_ml_cm, st.thickness_mm)


def labelled_widths(liquid: Liquid, widths_mm: np.ndarray = STACKING_WIDTHS_MM) -> np.ndarray:
    """Whether each of ``widths_mm`` lies within the thickness range of the liquid's
    labelled streams (all False without stacking). [W] bool"""
    st = liquid.stacking
    if st is None or st.thickness_mm.size == 0:
        return np.zeros(widths_mm.size, bool)
    return (widths_mm >= st.thickness_mm.min()) & (widths_mm <= st.thickness_mm.max())


def trial_arrays(ds: Dataset, split: str | None, *, need_targets: bool = True) -> TrialArrays:
    """Arrays for the trials of ``split`` ("train", "test", or None for all).

    With ``need_targets=False`` the flow and stacking targets are NaN (prediction only).
    """
    trials: list[Trial] = [t for t in ds.trials.values() if split is None or ds.liquids[t.liquid].split == split]
    if not trials:
        raise FitDataError(
            f"the dataset has no trials of liquids with split = {split!r}; "
            f"fit needs at least one, see DATA_FORMAT.md §1"
        )
    liquids = sorted({t.liquid for t in trials})
    stacking = {name: stacking_curve_of(ds.liquids[name]) if need_targets else None for name in liquids}
    rows: dict[str, list[Any]] = {k: [] for k in ("feature", "mass", "flow", "volume", "stack", "angle", "torque")}
    for t in trials:
        liquid = ds.liquids[t.liquid]
        try:
            rows["feature"].append(liquid_feature(t.explore.t_s, t.explore.torque_nm, t.total_mass_g))
            rows["flow"].append(
                measured_flow_curve(t.squeeze.scale_t_s, t.squeeze.scale_mass_g, liquid.density_g_ml)
                if need_targets
                else np.full(FLOW_T_S.size, np.nan)
            )
        except ValueError as exc:
            raise FitDataError(f"trial {t.id}: {exc}") from None
        rows["volume"].append(
            measured_volume_ml(t.squeeze.scale_t_s, t.squeeze.scale_mass_g, liquid.density_g_ml)
            if need_targets
            else np.full(VOLUME_T_S.size, np.nan)
        )
        rows["mass"].append(t.total_mass_g - ds.bottle.mass_empty_g)
        curve = stacking[t.liquid]
        rows["stack"].append(curve if curve is not None else np.full(STACKING_WIDTHS_MM.size, np.nan))
        rows["angle"].append(explore_grid(t.explore.t_s, t.explore.angle_rad))
        rows["torque"].append(explore_grid(t.explore.t_s, t.explore.torque_nm))
    names = [t.liquid for t in trials]
    return TrialArrays(
        ids=[t.id for t in trials],
        liquid_names=names,
        liquid_index=np.array([liquids.index(n) for n in names], dtype=int),
        liquids=liquids,
        feature=np.array(rows["feature"]),
        liquid_mass_g=np.array(rows["mass"]),
        flow_ml_s=np.array(rows["flow"]),
        stacking_ml_cm=np.array(rows["stack"]),
        has_stacking=np.array([stacking[n] is not None for n in names]),
        angle_rad=np.array(rows["angle"]),
        torque_nm=np.array(rows["torque"]),
        fill_ml=np.array([t.fill_ml for t in trials]),
        density_g_ml=np.array([ds.liquids[n].density_g_ml for n in names]),
        viscosity_cp=np.array([ds.liquids[n].viscosity_cp for n in names]),
        stacking_labelled=np.array([labelled_widths(ds.liquids[n]) for n in names]).reshape(len(names), -1),
        volume_ml=np.array(rows["volume"]),
    )


@dataclasses.dataclass(frozen=True)
class Normaliser:
    """Feature standardisation learned on the training trials."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> Normaliser:
        std = x.std(axis=0)
        # Constant columns (e.g. one fill only) would divide by zero: floor at a small
        # fraction of the column's scale.
        floor = 1e-3 * np.maximum(np.abs(x).mean(axis=0), 1e-6)
        return cls(mean=x.mean(axis=0), std=np.maximum(std, floor))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) / self.std

    def inverse(self, z: np.ndarray) -> np.ndarray:
        """Back from standardised values to the original units."""
        return z * self.std + self.mean

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_json(cls, obj: dict) -> Normaliser:
        return cls(mean=np.asarray(obj["mean"], dtype=float), std=np.asarray(obj["std"], dtype=float))


def model_inputs(arrays: TrialArrays, norm: Normaliser) -> np.ndarray:
    """The encoder's input: the normalised 33-D feature (its last entry, the total mass,
    already carries the liquid mass). [n, 33] float32"""
    return norm(arrays.feature).astype(np.float32)
