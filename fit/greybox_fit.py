"""Fitting the grey-box model: system identification, encoder, end-to-end.

Three stages, each one jitted optax loop over the whole training set (vmap over
trials):
1. **System identification** — physical parameters of every train liquid (yield stress,
   consistency, flow index, density, wetting height; the fill of each trial follows from
   its mass) and the cell constants (nozzle, slosh, bead), fitted to the measured flow
   curves, stacking curves and exploration features through the physics alone.
2. **Encoder** — regresses the identified raw parameters from the 33-D feature.
3. **End to end** — encoder, cells and the bounded residual MLPs together on the curve
   losses and the feature reconstruction, anchored to the identified parameters;
   early stopping on held-out train liquids.

Stages 1 and 3 are one loss (:func:`stage_loss`) whose :class:`Stage` weights say what
each trains, so they run one compiled step: compiling it is a quarter of a fit.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Generic, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm import tqdm

from fit.bands import BandCalibration
from fit.bands import calibrate as calibrate_bands
from fit.data import EXPLORE_DT_S, VOLUME_T_S, Normaliser, TrialArrays, explore_grid_s, model_inputs
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.features import feature_matrices
from physics import greybox, nozzle, slosh
from physics.params import Geometry, Liquid, LiquidRaw, bounds_of, raw_values

_P = TypeVar("_P")  # a jitted program, or a tuple holding one

# Loss scales: the paper's metric magnitudes (0.1 ml/s, 0.04 ml/cm), so each term is ~1
# when a curve is off by a typical error.
FLOW_SCALE_ML_S = 0.1
STACKING_SCALE_ML_CM = 0.02
# The flow knots of the squeeze's first seconds, s (inclusive): the rapid close, when the flow
# rises fastest and a short line is laid.
EARLY_FLOW_T_S = (1.0, 3.0)
VISCOMETER_SCALE_LOG10 = 0.1  # a viscosity off by 10^0.1 (26 %) costs as much as a typical curve error
DENSITY_SCALE = 0.03  # a density off by 3 % costs as much as a typical curve error
VOLUME_SCALE_ML = 0.2  # a scale volume off by 0.2 ml (0.1 ml/s for 2 s) costs as much as a typical curve error
# A stacking label pairs a whole stream's dispensed volume over its length (DATA_FORMAT.md
# §1: a 10 cm stream) with the width read in its middle. What lands at the stream's ends
# beyond the middle's share (the onset before the nozzle moves, the drip while the fingers
# open, a tail carried past the end) makes the label say more volume per length than the
# middle's bead holds (FitConfig.stream_excess). Its range per liquid, ml: labels that read
# a little wide to three millilitres of drip.
STREAM_LENGTH_CM = 10.0
STREAM_EXCESS_ML = (-0.5, 3.0)
# ... and how far one liquid's excess may stray from the liquids' mean, ml (a Gaussian prior:
# the excess comes mostly from the cell's protocol, its drip and onset, and a liquid's labels
# alone cannot tell its excess from its wetting height).
STREAM_EXCESS_SPREAD_ML = 0.3
LIQUID_RAW_SIZE = len(dataclasses.fields(LiquidRaw))


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Hyper-parameters (all with units where they have one)."""

    seed: int = 0
    sysid_steps: int = 300
    sysid_lr: float = 0.03
    encoder_steps: int = 1500
    encoder_lr: float = 3e-3
    # 20 liquids are few: keep the encoder smooth. AdamW's decay 1 (0.01 barely regularised:
    # 2.3 % shrink over stage 2) drew the held-out lines 40.6 / 36.8 / 48.4 % off against
    # 47.1 / 42.8 / 45.2 % (fit seed 1: 43.9 / 37.7 / 52.4 against 47.4 / 49.2 / 50.7), flow
    # level or better (bench/results/worlds_selection.json, three folds, docs/model.md).
    encoder_weight_decay: float = 1.0
    finetune_steps: int = 300
    finetune_lr: float = 3e-3
    holdout_fraction: float = 0.15
    anchor_weight: float = 0.1
    residual_weight: float = 1e-3
    patience_evals: int = 6
    eval_every: int = 25
    batch_size: int = 64  # trials per step of stages 1 and 3 (the physics is the cost)
    feature_weight: float = 0.3  # weight of the exploration-feature reconstruction (scaled L1)
    # Weight of stacking-curve points outside the labelled streams' thickness range (there
    # the measured curve is a straight-line extension, not a measurement).
    stacking_extrapolated_weight: float = 0.0
    # Weight of the flow knots of EARLY_FLOW_T_S (the rapid close, where a 10 cm line is
    # drawn) relative to the others' in the flow loss; 3 scored worse on every world's held-out
    # liquids with one fit seed, beyond the spread of fit seeds 0-2 on the reference world only
    # (bench/results/worlds_selection.json).
    early_flow_weight: float = 1.0
    # Weight of the volume on the scale at fit.data.VOLUME_T_S (0.2 .. 4 s, the raw scale
    # record, no derivative) against the model's measured volume, per VOLUME_SCALE_ML of
    # error: the rapid close, where a 10 cm line is drawn, seen at 5 Hz instead of at the
    # three 1 s flow knots 0, 1, 2 s. 0: not used. Off: at 1 (with plan_outflow) the
    # held-out train liquids' lines drew 52.8 / 67.9 / 59.0 % off against 43.4 / 61.2 /
    # 52.9 % without it (worlds_selection.json); on the working fit (fb28f12, three folds)
    # 43.1 / 52.2 / 64.2 % at 1 and 37.8 / 50.8 / 76.6 % at 3 against 40.6 / 36.8 / 48.4 %:
    # the other worlds' scales are not the model's first-order lag.
    volume_weight: float = 0.0
    # Weight of the train liquids' viscometer readings (DATA_FORMAT.md §1: a training label)
    # on the identified and encoded viscosity at 10 1/s, per VISCOMETER_SCALE_LOG10 of error.
    # The defaults below were chosen on held-out train liquids of every world
    # (bench/results/worlds_selection.json, docs/benchmarks.md), never on test sauces.
    viscometer_weight: float = 1.0
    # Weight of the train liquids' known densities (DATA_FORMAT §1: the density the flow
    # labels are divided by) on the identified and encoded density, per DENSITY_SCALE of
    # relative error; the fill of a train trial follows from it and the weighed mass.
    # Off: at 1 the held-out liquids' fill error fell from 12.1 / 11.6 / 13.5 to 7.2 / 9.2 /
    # 4.2 %, but their lines drew 63.0 / 76.4 / 70.8 % off against 64.2 / 64.6 / 60.9 %
    # (worlds_selection.json, one fit each; three members: 69.3 / 62.2 / 58.4 against
    # 62.3 / 53.6 / 67.7 %): the flow physics had been making up for the fill, and with the
    # fill right its own shape errors show.
    density_weight: float = 0.0
    # Amortised inversion: synthetic liquids drawn over the identified parameters' range,
    # run through the fitted exploration physics, that the encoder also learns from (0: none),
    # and the weight of their loss beside the real trials'.
    synthetic_liquids: int = 0
    synthetic_weight: float = 1.0
    # The uncertainty bands' half-widths over the held-out liquids' error quantiles (fit.bands):
    # the smallest factors with which every world's bands hold 80 % of its held-out train
    # liquids' curve points (three folds pooled; python bench/band_selection.py,
    # bench/results/band_selection.json). With 1.3 / 2.9 (chosen at d0d14b7, on a model much
    # changed since) they held 0.83 / 0.89 / 0.91 of the flow points and 0.95 / 0.98 / 0.99 of
    # the stacking points (reference / springback / meniscus; commit 388aefb); with these
    # 0.80 / 0.85 / 0.88 and 0.80 / 0.80 / 0.87.
    band_widen_flow: float = 1.11
    band_widen_stacking: float = 1.73
    # The residuals' bounds (physics.greybox.ResidualBounds): wide enough to correct blocks
    # that do not describe a world's physics.
    flow_residual_ml_s: float = 1.0
    stacking_residual_log: float = 1.0
    # Fits with seeds seed, seed + 1, ... averaged (fit.model.EnsembleModel; ``fit.train
    # --ensemble K``). 3 scored better than its members' mean on every world's held-out
    # liquids (flow, stacking and width; docs/model.md): the fit seed alone moves one fit's
    # held-out width error by up to 19 points, and averaging removes that part. The members
    # fit at once (fit.train): 39 s warm, 67 s cold for three on a 2-core CPU, against 25 /
    # 49 s for one (bench/fit_bench.py, docs/model.md; a fit is meant to take 60 s). The
    # reduced fit (``--fast``, fit.train.greybox_config) stays one member.
    ensemble_members: int = 3
    # Members after the first start from the first's system identification (stage 1 uses
    # every train liquid whatever the held-out split, so it differs between members only by
    # its seed), and run their own encoder and end-to-end stages: about a third of a fit
    # each instead of a whole one. Off: on the held-out train liquids of every world it
    # drew wider of the target than the ensemble of whole fits (65.8 / 56.3 / 72.7 against
    # 62.3 / 53.6 / 67.7 %; flow 0.109 / 0.097 / 0.103 against 0.110 / 0.100 / 0.104 ml/s;
    # bench/results/worlds_selection.json): the members' own identifications are part of
    # what the averaging removes.
    ensemble_shared_sysid: bool = False
    # The flow indices n that system identification's start grid tries for every liquid
    # (with each START_YIELD_STRESS_PA x START_CONSISTENCY_PA_SN). From the one start 0.6
    # the reference world's train liquids are identified at n 0.4-0.8 whatever their true
    # n (0.25-1.0), and a strongly shear-thinning sauce (ketchup, n 0.25, read 0.53) then
    # misses its spike at the end of the rapid close. With (0.3, 0.6, 1.0) ketchup is read
    # 0.24, but pastes that barely flow jump to ~1; on the held-out train liquids (three
    # members) the widths were 50.7 / 61.4 / 113.3 % against 62.3 / 53.6 / 67.7 % (reference /
    # springback / meniscus; meniscus's identified viscosities fell to 0.21 |log10| off its
    # readings): off (worlds_selection.json).
    start_flow_indices: tuple[float, ...] = (0.6,)
    # Each start candidate of a liquid with a viscometer reading moved to the reading (its
    # consistency set so that its viscosity at 10 1/s is the reading; fit.greybox_fit.
    # at_viscosity): the start grid then tries yield stresses and flow indices at the
    # liquid's own viscosity. Off: on the held-out train liquids (three members) the widths
    # were 76.6 / 63.2 / 70.3 % against 62.3 / 53.6 / 67.7 % (reference / springback /
    # meniscus), and 76.1 / 55.2 / 64.9 % with start_flow_indices (0.3, 0.6, 1.0) as well
    # (worlds_selection.json): a start at the right viscosity is not a better start.
    start_at_viscometer: bool = False
    # Predictions averaged over this many raw parameter vectors around the encoder's
    # estimate, spread as the encoder's error on the held-out liquids (the second moment of
    # encoder − identified raw parameters; fit.model.GreyBoxModel): the exploration tells
    # the flow index and the yield stress poorly, and a curve at the point estimate can be
    # far from the curves of the sauces that explore alike. 0: the point estimate alone.
    # Off: on the held-out train liquids of every world, 16 samples (flow only) cut the
    # flow-curve error (0.090 / 0.098 / 0.105 against 0.113 / 0.109 / 0.107 ml/s) but drew
    # wider of the target (68.8 / 64.7 / 63.8 against 64.2 / 64.6 / 60.9 %): the mean of
    # peaked curves is flatter in the first seconds, where short lines are drawn; with the
    # stacking curve averaged too, stacking is worse as well (worlds_selection.json).
    predictive_samples: int = 0
    # ... the stacking curve averaged too (else the point estimate's).
    predictive_stacking: bool = False
    # The planner's flow (the fine grid, fit.model.physics_flow_at) is the physics' outflow
    # plus the residual correction, not the scale's reading of it: the lines are drawn with
    # what leaves the nozzle, and the scale (its lag, the stream's fall, the smoothed
    # derivative of the 1 s knots) reads the rapid close late. On the reference world's
    # train liquids the measured flow had delivered 0.44 of the true volume by 1 s and 0.46
    # by 2 s (median), the outflow 1.30 and 1.03 (bench/scale_lag.py; the learned scale lag
    # is 0.55-0.6 s). On
    # the held-out train liquids (three members) the lines drew 43.4 / 61.2 / 52.9 % off
    # against 62.3 / 53.6 / 67.7 % (reference / springback / meniscus; worlds_selection.json):
    # on springback the model's outflow starts too early (its bottle's pad play, quadratic
    # wall and forming slip layer delay the onset, which the model's lag stands in for).
    # On the other held-out liquids (bench/worlds.py --fold 1 / 2) the outflow plan is better
    # on every world: 51.2 / 45.5 / 40.3 against 62.2 / 49.5 / 71.4 %, 65.0 / 23.5 / 67.6
    # against 108.5 / 51.5 / 88.3 %. On the working fit (fb28f12, three folds) planned with the
    # measured flow: 62.8 / 53.5 / 77.0 % against 40.6 / 36.8 / 48.4 %. The contract's 1 s knots
    # stay the measured flow (predict_outflow).
    plan_outflow: bool = True
    # The planning flow (not the contract's knots) averaged over a Gaussian of this standard
    # deviation in time, s; 0: off. A line laid in the rapid close follows the flow's spike
    # (sriracha's calibrated flow: 8.7 ml/s two seconds in, the nozzle at up to 196 mm/s), and a
    # sauce that comes out 0.1 s later than the model says (test lines read such delays,
    # docs/model.md "What the scale's mass stands for") then lays a thin middle and a heavy
    # end. If the true flow is the predicted one at an uncertain delay, the speed that lays
    # the target volume per length on average is the predicted flow averaged over that
    # delay's spread, not the flow itself. Off: on the held-out train liquids (three folds,
    # worlds_selection.json) 0.1 s drew the calibrated lines with a test line 14.1 / 16.1 /
    # 16.1 % off (another fill 18.4 / 20.3 / 21.9) against 14.7 / 17.9 / 16.6 (18.8 / 18.6 /
    # 21.8), 0.2 s 15.1 / 20.2 / 16.3 (18.2 / 19.8 / 20.7); open loop 48.4 / 42.2 / 46.9 and
    # 48.3 / 43.2 / 46.4 against 48.3 / 41.3 / 46.7 %: within a third of a point on the mean.
    plan_flow_blur_s: float = 0.0
    # ... and the contract's 1 s knots too (fit.predict's flow curve): the outflow plus the
    # residual correction there. Off: on the held-out train liquids the flow curves were
    # 0.098 / 0.108 / 0.102 against 0.110 / 0.100 / 0.104 ml/s off the truth, worse on
    # springback for the same reason (worlds_selection.json).
    predict_outflow: bool = False
    # The planning flow (not the contract's knots) passed through this share of the model's
    # learned scale lag (a first-order lag of share × scale_lag_s); 0: the outflow itself
    # (plan_outflow), 1: the scale's reading of it, as plan_outflow off. The learned lag stands
    # for the scale's and for any slowness of the bottle the model lacks (springback's pads and
    # slip layer: docs/model.md), and the data cannot tell the two apart; a share between
    # plans as if part of it were the bottle's. Off: on the held-out train liquids (three
    # folds, worlds_selection.json) 0.25 drew the calibrated lines with a test line 12.3 / 14.3
    # / 19.9 % off against 14.3 / 16.5 / 17.1 %, open loop 42.5 / 34.8 / 46.2 against 41.4 /
    # 35.5 / 39.8 %; 0.5 worse still on meniscus (docs/model.md "Calibration on one squeeze").
    plan_lag_share: float = 0.0
    # The scale's time constant, s, held at this value instead of learned (0: learned). The
    # learned lag stands for the scale's and for any slowness of the bottle the model lacks,
    # and the outflow the planner reads starts too early where the bottle is slow; held at
    # what the scale itself takes, the rest has to come from the bottle's own physics. Off: at
    # 0.25 s (what each world's scale takes) the held-out lines were worse open loop on every
    # world (44.2 / 36.8 / 42.0 against 41.4 / 35.5 / 39.8 %) and mixed calibrated
    # (worlds_selection.json, docs/model.md "Calibration on one squeeze").
    scale_lag_s: float = 0.0
    # Compare the model's flow with each train trial's label through that trial's own
    # smoothing spline (fit.data.flow_grid_operator: the measured flow summed into the
    # scale's volume, read at the record's sample times and differentiated as the label
    # was) instead of reading the measured flow at the knots: the spline blurs the rapid
    # close and the release over its bandwidth, and a model read pointwise must fake that
    # blur. Needs the arrays' flow_operator (fit.train builds it). Off: on the held-out train
    # liquids (three members) the lines drew 45.9 / 52.4 / 52.3 % off against 43.4 / 61.2 /
    # 52.9 % (fit seed 1: 45.3 / 62.1 / 53.2), but the flow curves were 0.096 / 0.114 / 0.146
    # ml/s off the truth against 0.110 / 0.100 / 0.104 and the stacking curves 0.116 / 0.101
    # / 0.131 ml/cm against 0.091 / 0.114 / 0.119 (reference / springback / meniscus;
    # worlds_selection.json). Held-out liquids of fold 1 (bench/worlds.py --fold 1): 52.6 /
    # 37.2 / 62.9 % against 51.2 / 45.5 / 40.3 %, flow 0.072 / 0.112 / 0.149 against 0.082 /
    # 0.081 / 0.065 ml/s: better lines on springback, flow on meniscus twice as far off, on
    # both folds. The learned scale lag barely moved (reference 0.52 against 0.57 s: one
    # fit_greybox run each, ensemble_members=1, seed 0; a scratch script, docs/model.md):
    # it stands in for the bottle's own slowness, not for the spline.
    spline_observation: bool = False
    # Read each train liquid's stacking labels as they were made: the stream's label is its
    # middle's volume per length plus an excess volume (ml, per liquid, fitted beside its
    # parameters in stages 1 and 3, STREAM_EXCESS_ML) over the stream's length, so that the
    # bead law learns the middle's bead (what a line is drawn with, and the truth is scored
    # on) instead of the whole stream's average. A training nuisance only: the predicted
    # stacking curve is the law's, and a saved model does not change form. On: on the
    # held-out train liquids of three folds (bench/worlds.py --validate --fold K, commits
    # 696bcac + this code and cdbfa9a; worlds_selection.json) the stacking curves came 0.058 /
    # 0.095 / 0.078 ml/cm off the truth against 0.061 / 0.114 / 0.101, the open-loop lines
    # 40.0 / 35.6 / 40.1 % off against 41.8 / 37.2 / 48.7 % (reference / springback /
    # meniscus), flow level but for one held-out springback trial whose squeeze blew up
    # (0.207 against 0.095 ml/s on that fold; bounded since ef7db6e, physics.nozzle); calibrated
    # on a squeeze (fold 0 at commit ad1dd92, folds 1-2 at c17c756; means of the folds) 17.9 /
    # 23.6 / 24.3 against 17.9 / 20.9 / 30.5 %, at another fill 20.6 / 24.2 / 29.1 against 17.7 /
    # 24.7 / 35.3 %: better on meniscus, worse on springback (calibrated) and the reference
    # world (at another fill). A fit whose arithmetic differs only in float rounding (c17c756,
    # a nil kinetic loss, since reverted) moved a fold's open-loop width by up to 4 points
    # (meniscus fold 1: 34.3 at cdbfa9a and 2e35d00, 38.4 at c17c756).
    stream_excess: bool = True
    # Where each liquid's stream excess starts system identification, ml. The labels do not
    # identify the excess's level (the bead law's own freedom takes the rest): one meniscus fit
    # (ensemble_members=1, a scratch script) identified 0.42 ml (0.37-0.49) from 0 and 0.83 ml
    # (0.78-0.89) from 1, against the 0.94 +- 0.51 ml its streams carry (bench/stream_labels.py).
    # On held-out train liquids of three folds (commit 84de804, worlds_selection.json), starts
    # 0 / 0.5 / 1 ml: stacking vs truth 0.058 / 0.058 / 0.056, 0.094 / 0.088 / 0.085, 0.080 /
    # 0.069 / 0.066 ml/cm (reference / springback / meniscus) and flow level, but the lines
    # 41.4 / 39.1 / 39.9, 35.5 / 34.7 / 38.7, 39.7 / 47.6 / 42.0 %, and calibrated (fold 0, start 1
    # against 0) 20.9 / 32.4 / 21.0 against 18.1 / 27.7 / 21.5 %: curves nearer the truth, lines
    # not (a too-high stacking curve had been making up for a flow that runs early). Stays 0.
    stream_excess_start_ml: float = 0.0

    @property
    def bounds(self) -> greybox.ResidualBounds:
        return greybox.ResidualBounds(self.flow_residual_ml_s, self.stacking_residual_log)


@struct.dataclass
class Batch:
    """Device arrays of the training trials (a pytree: passed to the jitted step as an
    argument, never closed over, so XLA does not fold megabytes of constants)."""

    x: jax.Array
    mass_g: jax.Array
    flow: jax.Array
    flow_weight: jax.Array  # [n, 18] weight of each flow knot in the trial's flow loss
    stack: jax.Array
    stack_mask: jax.Array
    stack_weight: jax.Array
    angle: jax.Array
    feature: jax.Array
    # [n, F] the feature normaliser's std, the same row for every trial: data, not a
    # constant of the compiled loss, so fits with other normalisers (an ensemble's members,
    # another dataset of the same cell) run one compilation, from JAX's cache.
    feature_std: jax.Array
    liquid_index: jax.Array
    viscosity_log10: jax.Array  # log10 of the liquid's viscometer reading, cP (0 where none)
    viscosity_mask: jax.Array  # 1 where the liquid has a reading
    density_log: jax.Array  # log of the liquid's known density, g/ml (0 where none)
    density_mask: jax.Array  # 1 where the liquid has one
    volume: jax.Array  # [n, K] volume on the scale at VOLUME_T_S, ml (0 where not read)
    volume_mask: jax.Array  # 1 where the trial's volume was read
    # [n, 18, G] each trial's flow label as a map of the model's measured flow on its grid
    # (fit.data.flow_grid_operator); [n, 18, 0] where not built (FitConfig.spline_observation).
    flow_operator: jax.Array

    @property
    def size(self) -> int:
        return int(self.x.shape[0])

    def take(self, idx: jax.Array | np.ndarray) -> Batch:
        """The trials at ``idx``: inside jit a gather; outside it, with numpy indices,
        indexed on the host (the same values, without compiling a gather for every array's
        shape)."""
        if isinstance(idx, np.ndarray):
            return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[idx]), self)
        return jax.tree_util.tree_map(lambda a: a[idx], self)

    @classmethod
    def of(
        cls,
        arrays: TrialArrays,
        norm: Normaliser,
        extrapolated_weight: float = 1.0,
        early_flow_weight: float = 1.0,
        through_spline: bool = False,
    ) -> Batch:
        """The device arrays of ``arrays``; ``through_spline``: with its flow operators
        (FitConfig.spline_observation; ValueError when the arrays have none)."""
        if through_spline and arrays.flow_operator is None:
            raise ValueError(
                "FitConfig.spline_observation needs the trials' flow operators: build them with "
                "fit.data.with_flow_operators (fit.train.fit_model does)"
            )
        labelled = (
            np.ones(arrays.stacking_ml_cm.shape, bool) if arrays.stacking_labelled is None else arrays.stacking_labelled
        )
        weight = np.where(labelled, 1.0, extrapolated_weight)
        reading = np.asarray(arrays.viscosity_cp, float)
        has_reading = np.isfinite(reading) & (reading > 0)
        density = np.asarray(arrays.density_g_ml, float)
        has_density = np.isfinite(density) & (density > 0)
        volume = np.full((arrays.feature.shape[0], VOLUME_T_S.size), np.nan)
        if arrays.volume_ml is not None:
            volume = np.asarray(arrays.volume_ml, float)
        has_volume = np.all(np.isfinite(volume), axis=1)
        return cls(
            x=jnp.asarray(model_inputs(arrays, norm)),
            mass_g=_on_device_f32(arrays.liquid_mass_g),
            flow=_on_device_f32(arrays.flow_ml_s),
            flow_weight=jnp.asarray(np.broadcast_to(flow_knot_weights(early_flow_weight), arrays.flow_ml_s.shape)),
            stack=_on_device_f32(np.nan_to_num(arrays.stacking_ml_cm)),
            stack_mask=_on_device_f32(arrays.has_stacking),
            stack_weight=_on_device_f32(weight),
            angle=_on_device_f32(arrays.angle_rad),
            feature=_on_device_f32(arrays.feature),
            feature_std=_on_device_f32(np.broadcast_to(norm.std, arrays.feature.shape)),
            liquid_index=jnp.asarray(arrays.liquid_index),
            viscosity_log10=_on_device_f32(np.log10(np.where(has_reading, reading, 1.0))),
            viscosity_mask=_on_device_f32(has_reading),
            density_log=_on_device_f32(np.log(np.where(has_density, density, 1.0))),
            density_mask=_on_device_f32(has_density),
            volume=_on_device_f32(np.where(has_volume[:, None], volume, 0.0)),
            volume_mask=_on_device_f32(has_volume),
            flow_operator=_on_device_f32(
                arrays.flow_operator if through_spline else np.zeros((arrays.feature.shape[0], FLOW_T_S.size, 0))
            ),
        )


def _on_device_f32(values: Any) -> jax.Array:
    """``values`` as a float32 device array, cast on the host: ``jnp.asarray(values,
    jnp.float32)`` of a float64 array compiles a conversion for every shape (a second or
    so of a fit's start-up over its batches), and both round to nearest."""
    return jnp.asarray(np.asarray(values, np.float32))


class Physics:
    """The physics of one cell, closed over its static geometry and grids."""

    def __init__(self, geom: Geometry, norm: Normaliser) -> None:
        self.geom = geom
        self.command = jnp.asarray(nozzle.command_on_grid(geom), jnp.float32)
        # Converted to JAX arrays once, not at every trace.
        self.ops = slosh.feature_ops_jax(feature_matrices(explore_grid_s()))
        # For numpy work only: the compiled losses take the std as data (Batch.feature_std,
        # the refiner's argument), never from here.
        self.normaliser = norm

    def curves(self, params: greybox.GreyBoxParams, liquid) -> tuple[jax.Array, jax.Array]:
        return greybox.physics_curves(params, liquid, self.geom, self.command, FLOW_T_S, STACKING_WIDTHS_MM)

    def curves_and_scale_flow(self, params: greybox.GreyBoxParams, liquid) -> tuple[jax.Array, jax.Array, jax.Array]:
        """:meth:`curves` and the measured flow on the rollout's grid [T], ml/s, from one squeeze."""
        return greybox.physics_curves_and_scale_flow(
            params, liquid, self.geom, self.command, FLOW_T_S, STACKING_WIDTHS_MM
        )

    def feature(self, params: greybox.GreyBoxParams, liquid, angle: jax.Array, total_mass_g: jax.Array) -> jax.Array:
        return slosh.torque_feature(params.slosh, liquid, self.geom, angle, EXPLORE_DT_S, self.ops, total_mass_g)


def knot_volume_matrix(volume_t_s: np.ndarray = VOLUME_T_S, dt_s: float = nozzle.DT_S) -> np.ndarray:
    """[K, 18]: the volume by each of ``volume_t_s`` (s) that a flow correction at the knots
    ``FLOW_T_S`` adds when it is interpolated linearly between them and summed on the
    physics' grid as its volume is (``physics.nozzle.measured_volume_ml``), ml per ml/s."""
    t = np.arange(int(round(float(np.max(volume_t_s)) / dt_s)) + 1) * dt_s
    basis = np.stack([np.interp(t, FLOW_T_S, e) for e in np.eye(FLOW_T_S.size)])  # [18, G]
    return (np.cumsum(basis, axis=1) * dt_s)[:, nozzle.grid_index(volume_t_s, t.size, dt_s)].T


def flow_knot_weights(early_weight: float) -> np.ndarray:
    """Weights [18] of the flow knots in the flow loss, mean 1: ``early_weight`` times the
    others' for the knots of :data:`EARLY_FLOW_T_S` (where short lines are drawn)."""
    w = np.where((FLOW_T_S >= EARLY_FLOW_T_S[0]) & (FLOW_T_S <= EARLY_FLOW_T_S[1]), early_weight, 1.0)
    return (w / w.mean()).astype(np.float32)


def _curve_losses(
    q: jax.Array,
    lam: jax.Array,
    b_flow: jax.Array,
    flow_weight: jax.Array,
    b_stack: jax.Array,
    mask: jax.Array,
    weight: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Scaled L1 of one trial's curves; the flow knots weighted by ``flow_weight`` (mean 1),
    the stacking points by ``weight``."""
    flow = jnp.mean(flow_weight * jnp.abs(q - b_flow)) / FLOW_SCALE_ML_S
    stack = mask * jnp.sum(weight * jnp.abs(lam - b_stack)) / jnp.maximum(jnp.sum(weight), 1e-6) / STACKING_SCALE_ML_CM
    return flow, stack


def stream_excess_ml(raw: jax.Array) -> jax.Array:
    """A liquid's stream excess, ml (:attr:`FitConfig.stream_excess`), from its raw value:
    a sigmoid scaled to :data:`STREAM_EXCESS_ML`. Shape of ``raw``."""
    lo, hi = STREAM_EXCESS_ML
    return lo + (hi - lo) * jax.nn.sigmoid(raw)


def with_stream_excess(raw: jax.Array, start_ml: float = 0.0) -> jax.Array:
    """The per-liquid table of system identification with a stream-excess column: raw
    liquid parameters [L, 5] and, last, each liquid's raw excess at ``start_ml`` ml. [L, 6]"""
    lo, hi = STREAM_EXCESS_ML
    # sigmoid(start) = (start_ml - lo) / (hi - lo)
    start = float(np.log((start_ml - lo) / (hi - start_ml)))
    return jnp.concatenate([raw, jnp.full((raw.shape[0], 1), start, raw.dtype)], axis=1)


def split_table(rows: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(raw liquid parameters [..., 5], offset of the stacking labels, ml/cm [...]) of rows
    of the per-liquid table: the excess over :data:`STREAM_LENGTH_CM`, 0 for a table
    without the excess column (:func:`with_stream_excess`)."""
    raw = rows[..., :LIQUID_RAW_SIZE]
    if rows.shape[-1] == LIQUID_RAW_SIZE:
        return raw, jnp.zeros(rows.shape[:-1], rows.dtype)
    return raw, stream_excess_ml(rows[..., LIQUID_RAW_SIZE]) / STREAM_LENGTH_CM


def stream_excess_prior(table: jax.Array) -> jax.Array:
    """Mean squared distance of the liquids' stream excesses from their mean, in units of
    :data:`STREAM_EXCESS_SPREAD_ML`, of a per-liquid table with the excess column [L, 6]."""
    excess = stream_excess_ml(table[:, LIQUID_RAW_SIZE])
    return jnp.mean(((excess - jnp.mean(excess)) / STREAM_EXCESS_SPREAD_ML) ** 2)


def train_step(loss_fn: Callable, weight_decay: float = 0.0) -> tuple[optax.GradientTransformation, Callable]:
    """AdamW without its learning rate, and one jitted step
    ``(params, state, data, idx, lr, *args) -> (params, state, loss, parts)`` of
    ``loss_fn(params, data, idx, *args)``. The learning rate is an argument, not a schedule
    inside the step, so that stages with other rates and lengths run the same compiled
    step (system identification and the end-to-end stage: one compilation instead of
    two)."""
    opt = optax.chain(optax.clip_by_global_norm(10.0), optax.scale_by_adam(), optax.add_decayed_weights(weight_decay))

    @jax.jit
    def step(p, s, data, idx, lr, *args):
        (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(p, data, idx, *args)
        new_updates, new_s = opt.update(grads, s, p)
        new_p = optax.apply_updates(p, jax.tree_util.tree_map(lambda u: -lr * u, new_updates))
        # A minibatch whose loss or gradient is not finite (the physics' integrators can
        # overflow at the edge of the parameter box) is skipped, not allowed to poison every
        # parameter and the optimiser's moments.
        finite = jnp.isfinite(loss) & jnp.all(
            jnp.array([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)])
        )
        keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
        parts = {**parts, "skipped": jnp.where(finite, 0.0, 1.0)}
        return jax.tree.map(keep, new_p, p), jax.tree.map(keep, new_s, s), loss, parts

    return opt, step


def skipped_steps(log: Mapping[str, Sequence[Mapping[str, float]]]) -> dict[str, int]:
    """Steps of each stage of a fit's ``log`` (stage name -> :func:`_optimise`'s entries) that
    :func:`train_step` skipped on a non-finite loss or gradient; 0 for a log from before the
    count was kept."""
    return {stage: int(entries[-1].get("skipped", 0)) if entries else 0 for stage, entries in log.items()}


@dataclasses.dataclass(frozen=True)
class OptimiseConfig:
    """How one stage runs :func:`_optimise`.

    Attributes:
      steps: optimiser steps (fewer when early stopping ends it).
      lr: initial learning rate, decayed along a cosine to 5 % of it.
      batch_size: trials per step (fewer when the pool is smaller).
      seed: seed of the minibatch draws.
      desc: label of the progress bar.
      eval_every: steps between calls of ``evaluate`` (early stopping).
      patience: evaluations without improvement before stopping.
    """

    steps: int
    lr: float
    batch_size: int
    seed: int
    desc: str = "fit"
    eval_every: int = 25
    patience: int = 6


def _optimise(
    trainer: tuple[optax.GradientTransformation, Callable],
    params: Any,
    data: Any,
    items: int | np.ndarray,
    run: OptimiseConfig,
    evaluate: Callable[[Any], Any] | None = None,
    args: tuple = (),
) -> tuple[Any, list[dict[str, float]]]:
    """``run.steps`` of ``trainer`` (:func:`train_step`) from a fresh optimiser state, each
    on a random minibatch of the trials ``items`` (indices into ``data``, or a count: the
    first ``items``); ``args`` go to the loss. Returns the best parameters by ``evaluate``
    (lower is better; or the last) and a log of the loss terms every 10 steps, each entry
    with ``skipped``: how many steps so far had a non-finite loss or gradient
    (:func:`train_step` leaves the parameters as they were on those)."""
    opt, step = trainer
    schedule = np.asarray(optax.cosine_decay_schedule(run.lr, run.steps, 0.05)(np.arange(run.steps)), np.float32)
    state = opt.init(params)
    rng = np.random.default_rng(run.seed)
    pool = np.arange(int(items)) if np.ndim(items) == 0 else np.asarray(items)
    size = min(run.batch_size, pool.size)

    log: list[dict[str, float]] = []
    best, best_score, stale = params, np.inf, 0
    skipped = jnp.zeros(())  # summed on the device: read with the log, not every step
    bar = tqdm(range(run.steps), desc=run.desc, unit="step", leave=False, mininterval=1.0)
    for i in bar:
        idx = jnp.asarray(pool[rng.choice(pool.size, size=size, replace=False)])
        params, state, loss, parts = step(params, state, data, idx, schedule[i], *args)
        skipped = skipped + parts.pop("skipped", 0.0)
        if i % 10 == 0 or i == run.steps - 1:
            entry = {"step": i, "loss": float(loss), **{k: float(v) for k, v in parts.items()}}
            entry["skipped"] = int(skipped)
            if evaluate is not None and (i % run.eval_every == 0 or i == run.steps - 1):
                entry["holdout"] = score = float(evaluate(params))
                if score < best_score - 1e-4:
                    best, best_score, stale = params, score, 0
                else:
                    stale += 1
            log.append(entry)
            bar.set_postfix({k: f"{v:.3g}" for k, v in entry.items() if k != "step"}, refresh=False)
            if evaluate is not None and stale >= run.patience:
                break
    return (best if evaluate is not None else params), log


@struct.dataclass
class Stage:
    """What a stage of :func:`stage_loss` trains, as traced values, so that system
    identification and the end-to-end stage share one compiled step."""

    use_encoder: jax.Array  # bool: raw parameters from the encoder, else from the per-liquid table
    use_residuals: jax.Array  # bool: the residual MLPs correct the physics curves
    anchor_weight: jax.Array  # pull of the encoder's raw parameters to the table's
    residual_weight: jax.Array  # regulariser of the residuals' size

    @classmethod
    def for_system_identification(cls) -> Stage:
        return cls(jnp.asarray(False), jnp.asarray(False), jnp.asarray(0.0), jnp.asarray(0.0))

    @classmethod
    def for_end_to_end(cls, cfg: FitConfig) -> Stage:
        return cls(
            jnp.asarray(True), jnp.asarray(True), jnp.asarray(cfg.anchor_weight), jnp.asarray(cfg.residual_weight)
        )


def viscometer_loss(physics: Physics, raw: jax.Array, b: Batch) -> jax.Array:
    """Per-trial |log10| error of the viscosity at 10 1/s of raw liquid parameters [n, 5]
    against the liquid's viscometer reading, in units of ``VISCOMETER_SCALE_LOG10`` (0 where
    the liquid has no reading; smoothed at 0 so its gradient is defined). [n]"""
    liquid = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw, b.mass_g, physics.geom)
    log_cp = jnp.log10(liquid.apparent_viscosity_pa_s(10.0) * 1000.0)
    err = (log_cp - b.viscosity_log10) / VISCOMETER_SCALE_LOG10
    return b.viscosity_mask * jnp.sqrt(err**2 + 1e-4)


def density_loss(physics: Physics, raw: jax.Array, b: Batch) -> jax.Array:
    """Per-trial relative error of the density of raw liquid parameters [n, 5] against the
    liquid's known density (the dataset's, which its flow labels are divided by), in units
    of ``DENSITY_SCALE`` (0 where none; smoothed at 0). [n]"""
    liquid = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw, b.mass_g, physics.geom)
    err = (jnp.log(liquid.density_g_ml) - b.density_log) / DENSITY_SCALE
    return b.density_mask * jnp.sqrt(err**2 + 1e-4)


def stage_loss(
    physics: Physics,
    feature_weight: float,
    fit_cells: bool = True,
    viscometer_weight: float = 0.0,
    density_weight: float = 0.0,
    volume_weight: float = 0.0,
    fixed_scale_lag: bool = False,
) -> Callable:
    """``loss_fn((table, model), data, idx, stage)`` of stages 1 and 3 on the trials ``idx``
    of the :class:`Batch` ``data``: scaled flow and stacking losses, the feature
    reconstruction (weight ``feature_weight``), the viscometer readings (weight
    ``viscometer_weight``), the scale volumes (weight ``volume_weight``; not computed at 0)
    and, as ``stage`` says, the anchor of the encoder to the per-liquid raw parameters
    ``table`` [L, 5] and the residuals' size; a table with a stream-excess column [L, 6]
    (:func:`with_stream_excess`) also reads each liquid's stacking labels as its curve plus
    its excess over the stream's length. With ``fit_cells`` False the cells get no
    gradient; with ``fixed_scale_lag`` the nozzle cell's scale lag gets none
    (``FitConfig.scale_lag_s``)."""

    def loss_fn(p, data, idx, stage: Stage):
        table, model = p
        model = model if fit_cells else jax.lax.stop_gradient(model)
        if fixed_scale_lag:
            lag = jax.lax.stop_gradient(model.nozzle.scale_lag)
            model = dataclasses.replace(model, nozzle=dataclasses.replace(model.nozzle, scale_lag=lag))
        b = data.take(idx)
        table_raw, stack_offset = split_table(table[b.liquid_index])
        raw = jnp.where(stage.use_encoder, jax.vmap(lambda x: greybox.encode(model, x))(b.x), table_raw)
        flow, stack, recon, residual, volume = _trial_losses(
            physics, model, raw, b, stage.use_residuals, with_volume=volume_weight > 0, stack_offset_ml_cm=stack_offset
        )
        anchored = jnp.mean((raw - jax.lax.stop_gradient(table_raw)) ** 2)
        stack_mean = stack.sum() / jnp.maximum(b.stack_mask.sum(), 1.0)
        visc = viscometer_loss(physics, raw, b).sum() / jnp.maximum(b.viscosity_mask.sum(), 1.0)
        dens = density_loss(physics, raw, b).sum() / jnp.maximum(b.density_mask.sum(), 1.0)
        total = (
            flow.mean()
            + stack_mean
            + feature_weight * recon.mean()
            + viscometer_weight * visc
            + density_weight * dens
            + stage.anchor_weight * anchored
            + stage.residual_weight * residual.mean()
        )
        parts = {"flow": flow.mean(), "stack": stack_mean, "feature": recon.mean(), "anchor": anchored}
        if table.shape[1] > LIQUID_RAW_SIZE:  # static: the table's shape says
            parts["excess"] = stream_excess_prior(table)
            total = total + parts["excess"]
        if volume_weight > 0:
            volume_mean = volume.sum() / jnp.maximum(b.volume_mask.sum(), 1.0)
            total = total + volume_weight * volume_mean
            parts["volume"] = volume_mean
        return total, parts | ({"visc": visc} if viscometer_weight else {}) | (
            {"density": dens} if density_weight else {}
        )

    return loss_fn


# The Physics the shared programs below close over: their losses take the feature std from
# the batch (Batch.feature_std), never from a normaliser, so they have none; an empty one
# fails loudly if anything ever calls it.
_NO_NORMALISER = Normaliser(mean=np.zeros(0), std=np.ones(0))


class shared_program(Generic[_P]):
    """``functools.lru_cache`` for the builders of the fit's jitted programs, made safe for
    an ensemble's members fitting at once in threads (fit.train): the first caller builds
    the program, the others wait for it and get the same object. A jitted function
    compiles once however many threads call it together, so the members then share one
    compilation; lru_cache alone lets each thread build, trace and compile its own (three
    13 s compilations of the stage step at once instead of one)."""

    def __init__(self, build: Callable[..., _P]) -> None:
        self._cached = functools.lru_cache(maxsize=8)(build)
        self._lock = threading.Lock()
        functools.update_wrapper(self, build)

    def __call__(self, *args: Any, **kwargs: Any) -> _P:
        with self._lock:
            return self._cached(*args, **kwargs)

    def cache_clear(self) -> None:
        with self._lock:
            self._cached.cache_clear()


def with_scale_lag(cell: nozzle.NozzleCell, scale_lag_s: float) -> nozzle.NozzleCell:
    """``cell`` with its scale lag at ``scale_lag_s``, s (within the field's bounds)."""
    raw = bounds_of(nozzle.NozzleCellPhysical)["scale_lag_s"].to_raw(scale_lag_s)
    return dataclasses.replace(cell, scale_lag=jnp.asarray(raw, jnp.asarray(cell.scale_lag).dtype))


@shared_program
def stage_trainer(
    geom: Geometry,
    feature_weight: float,
    fit_cells: bool = True,
    viscometer_weight: float = 0.0,
    density_weight: float = 0.0,
    volume_weight: float = 0.0,
    fixed_scale_lag: bool = False,
) -> tuple[optax.GradientTransformation, Callable]:
    """The :func:`train_step` of :func:`stage_loss` for the cell ``geom`` and these loss
    weights, built once per process: every fit of that cell with them (an ensemble's
    members, a benchmark's folds) runs one compiled step instead of tracing and compiling its
    own, 15 s each for the reduced fit on a 2-core CPU. The compiled loss does not depend on
    the fit's feature normaliser (``test_the_compiled_loss_does_not_depend_on_the_normaliser``),
    so one program serves every fit."""
    physics = Physics(geom, _NO_NORMALISER)
    return train_step(
        stage_loss(
            physics, feature_weight, fit_cells, viscometer_weight, density_weight, volume_weight, fixed_scale_lag
        )
    )


def stage_trainer_of(
    geom: Geometry, cfg: FitConfig, fit_cells: bool = True
) -> tuple[optax.GradientTransformation, Callable]:
    """:func:`stage_trainer` with the loss weights (and the held scale lag) of ``cfg``."""
    return stage_trainer(
        geom,
        cfg.feature_weight,
        fit_cells,
        cfg.viscometer_weight,
        cfg.density_weight,
        cfg.volume_weight,
        cfg.scale_lag_s > 0,
    )


def system_identification(
    physics: Physics,
    full: Batch,
    n_liquids: int,
    params: greybox.GreyBoxParams,
    cfg: FitConfig,
    fit_cells: bool = True,
    trainer=None,
) -> tuple[jax.Array, greybox.GreyBoxParams, list]:
    """Stage 1: the per-liquid table, raw parameters [L, 5] (with ``cfg.stream_excess``
    and each liquid's raw stream excess last, [L, 6]: :func:`split_table`), and (unless
    ``fit_cells`` is False) the cells, physics only, from the best start of
    :func:`initial_raw_per_liquid`. ``trainer``: the :func:`train_step` of
    :func:`stage_loss` to run (:func:`stage_trainer`'s if None)."""
    raw0 = initial_raw_per_liquid(
        physics,
        full,
        n_liquids,
        params,
        cfg.feature_weight,
        cfg.start_flow_indices,
        cfg.start_at_viscometer,
        cfg.volume_weight,
    )
    trainer = trainer or stage_trainer_of(physics.geom, cfg, fit_cells)
    if cfg.stream_excess:
        raw0 = with_stream_excess(raw0, cfg.stream_excess_start_ml)
    run = OptimiseConfig(cfg.sysid_steps, cfg.sysid_lr, cfg.batch_size, cfg.seed, "system id")
    (table, params), log = _optimise(
        trainer, (raw0, params), full, full.size, run, args=(Stage.for_system_identification(),)
    )
    return table, params, log


def _trial_losses(
    physics: Physics,
    model: greybox.GreyBoxParams,
    raw: jax.Array,
    b: Batch,
    use_residuals: bool | jax.Array = False,
    with_volume: bool = False,
    stack_offset_ml_cm: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Per-trial scaled losses [n] (flow, stacking, feature reconstruction), the size of
    the residual corrections [n] and (``with_volume``, else zeros) the scaled L1 of the
    scale volumes [n] for raw liquid parameters [n, 5], one row per trial of ``b``; the
    curves with the residual MLPs where ``use_residuals``, else the physics alone; the flow
    read through each trial's smoothing spline where ``b`` carries its operators
    (``Batch.of(through_spline=True)``), else at the knots; each trial's stacking label
    compared with its curve plus ``stack_offset_ml_cm`` [n] (ml/cm; None: 0)."""
    liquid = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw, b.mass_g, physics.geom)
    through_spline = b.flow_operator.shape[-1] > 0  # static: the batch's shape says
    if with_volume or through_spline:
        q_phys, lam_phys, scale_flow = jax.vmap(physics.curves_and_scale_flow, (None, 0))(model, liquid)
    else:
        q_phys, lam_phys = jax.vmap(physics.curves, (None, 0))(model, liquid)
    q_res, lam_res = jax.vmap(greybox.with_residuals, (None, 0, 0, 0))(model, b.x, q_phys, lam_phys)
    q, lam = jnp.where(use_residuals, q_res, q_phys), jnp.where(use_residuals, lam_res, lam_phys)
    # The label's reading of the model's flow; the residual's correction is added at the knots.
    q_read = jnp.einsum("nkg,ng->nk", b.flow_operator, scale_flow) + (q - q_phys) if through_spline else q
    lam_read = lam if stack_offset_ml_cm is None else lam + stack_offset_ml_cm[:, None]
    flow, stack = jax.vmap(_curve_losses)(
        q_read, lam_read, b.flow, b.flow_weight, b.stack, b.stack_mask, b.stack_weight
    )
    volume = jnp.zeros_like(flow)
    if with_volume:
        # The residual's correction of the flow, interpolated between the knots, adds its volume.
        v_phys = jax.vmap(nozzle.measured_volume_ml, (0, None))(scale_flow, VOLUME_T_S)
        v = v_phys + (q - q_phys) @ jnp.asarray(knot_volume_matrix(), jnp.float32).T
        volume = b.volume_mask * jnp.mean(jnp.abs(v - b.volume), axis=-1) / VOLUME_SCALE_ML
    feat = jax.vmap(physics.feature, (None, 0, 0, 0))(model, liquid, b.angle, b.feature[:, -1])
    recon = jnp.mean(jnp.abs(feat - b.feature) / b.feature_std, axis=-1)
    residual = jnp.mean((q - q_phys) ** 2, axis=-1) / FLOW_SCALE_ML_S**2 + jnp.mean(
        jnp.log(lam / lam_phys) ** 2, axis=-1
    )
    return flow, stack, recon, residual, volume


# Starts of system identification: every combination of these (physical units). Water
# to pastes (PHYSICS_NOTES §1); gradients cannot carry a liquid across the whole range —
# an overdamped slosh has no gradient towards the sloshing it should show — so each
# liquid starts from the candidate that explains its trials best.
START_YIELD_STRESS_PA = (0.01, 1.0, 30.0)
START_CONSISTENCY_PA_SN = (0.002, 0.05, 1.0, 10.0)
START_FLOW_INDEX = (0.6,)  # the default of FitConfig.start_flow_indices
START_TRIALS_PER_LIQUID = 3


def sauce_raw(
    yield_stress_pa: float,
    consistency_pa_sn: float,
    flow_index: float,
    density_g_ml: float = 1.1,
    puddle_mm: float = 2.0,
) -> np.ndarray:
    """Raw parameters [5] (:class:`physics.params.LiquidRaw`'s fields, in order) of a sauce
    given in physical units (Pa, Pa·s^n, -, g/ml, mm)."""
    raw = raw_values(
        Liquid,
        {
            "yield_stress_pa": yield_stress_pa,
            "consistency_pa_sn": consistency_pa_sn,
            "flow_index": flow_index,
            "density_g_ml": density_g_ml,
            "wetting_height_mm": puddle_mm,
        },
    )
    return np.array([raw[f.name] for f in dataclasses.fields(LiquidRaw)], dtype=float)


def start_candidates(flow_indices: Sequence[float] = START_FLOW_INDEX) -> np.ndarray:
    """Raw parameters [C, 5] of the start grid (density 1.1 g/ml, puddle 2 mm), with each
    of ``flow_indices`` (-)."""
    return np.array(
        [sauce_raw(ty, k, n) for ty in START_YIELD_STRESS_PA for k in START_CONSISTENCY_PA_SN for n in flow_indices]
    )


def at_viscosity(candidates_raw: np.ndarray, viscosity_cp: float) -> np.ndarray:
    """The start candidates [C, 5] (raw) moved to a liquid's viscometer reading, cP at
    10 1/s: each keeps its flow index and takes the consistency K that gives the reading
    with its yield stress, tau_y / 10 + K 10^(n - 1); a yield stress that alone would give
    more than 90 % of it is lowered to half of it. Raw [C, 5]."""
    bounds = bounds_of(Liquid)
    eta_pa_s = viscosity_cp / 1000.0
    out = np.array(candidates_raw, dtype=float)
    for row in out:
        tau_y = float(bounds["yield_stress_pa"].to_physical(row[0]))
        n = float(bounds["flow_index"].to_physical(row[2]))
        if tau_y / 10.0 > 0.9 * eta_pa_s:
            tau_y = 5.0 * eta_pa_s
            row[0] = bounds["yield_stress_pa"].to_raw(tau_y)
        row[1] = bounds["consistency_pa_sn"].to_raw((eta_pa_s - tau_y / 10.0) / 10.0 ** (n - 1.0))
    return out


def initial_raw_per_liquid(
    physics: Physics,
    full: Batch,
    n_liquids: int,
    params: greybox.GreyBoxParams,
    feature_weight: float,
    flow_indices: Sequence[float] = START_FLOW_INDEX,
    at_reading: bool = False,
    volume_weight: float = 0.0,
) -> jax.Array:
    """Raw start [L, 5] of each liquid: the candidate of :func:`start_candidates` (with
    ``flow_indices``) with the lowest physics loss over (up to) its first
    ``START_TRIALS_PER_LIQUID`` trials, with the cells as they are: the curve losses, the
    feature's (weight ``feature_weight``) and the scale volumes' (weight ``volume_weight``;
    not computed at 0), as the stage loss weighs them. With ``at_reading``, a liquid with a
    viscometer reading tries the candidates moved to it (:func:`at_viscosity`)."""
    index = np.asarray(full.liquid_index)
    picked = np.concatenate([np.flatnonzero(index == i)[:START_TRIALS_PER_LIQUID] for i in range(n_liquids)])
    b = full.take(picked)
    grid = start_candidates(flow_indices)
    per_liquid = np.repeat(grid[None], n_liquids, axis=0)  # [L, C, 5]
    if at_reading:
        mask, log_cp = np.asarray(full.viscosity_mask), np.asarray(full.viscosity_log10)
        for i in range(n_liquids):
            rows = np.flatnonzero(index == i)
            if rows.size and mask[rows[0]] > 0:
                per_liquid[i] = at_viscosity(grid, float(10.0 ** log_cp[rows[0]]))
    candidates = jnp.asarray(per_liquid, jnp.float32)
    trial_liquid = index[picked]

    per_candidate = _candidate_loss(physics.geom, feature_weight, volume_weight)
    losses = np.stack(
        [np.asarray(per_candidate(candidates[trial_liquid, j], params, b)) for j in range(grid.shape[0])]
    )  # [C, n]
    by_liquid = np.stack([losses[:, trial_liquid == i].mean(axis=1) for i in range(n_liquids)])  # [L, C]
    return candidates[jnp.arange(n_liquids), jnp.asarray(np.argmin(by_liquid, axis=1))]


@shared_program
def _candidate_loss(geom: Geometry, feature_weight: float, volume_weight: float) -> Callable:
    """``(raw [n, 5], params, batch) -> loss [n]``: each trial's physics loss at raw liquid
    parameters, as :func:`stage_loss` weighs it, jitted once per cell and weights (the trials
    and parameters are arguments: every fit of the cell runs the same program;
    :func:`stage_trainer`)."""
    physics = Physics(geom, _NO_NORMALISER)

    @jax.jit
    def per_candidate(raw, params, b):
        flow, stack, recon, _, volume = _trial_losses(physics, params, raw, b, with_volume=volume_weight > 0)
        return flow + stack + feature_weight * recon + volume_weight * volume

    return per_candidate


def _initial_raw() -> np.ndarray:
    """Raw parameters of a middling sauce (tau_y 1 Pa, K 1 Pa·s^n, n 0.6, rho 1.1,
    puddle 2 mm): an uninformed guess, one of the start grid's candidates
    (:func:`start_candidates`; system identification picks per liquid among them)."""
    return sauce_raw(1.0, 1.0, 0.6)


# Synthetic liquids reach this far (raw units, about a factor e in yield stress and
# consistency) past the identified liquids' range on every side.
SYNTHETIC_MARGIN_RAW = 1.0


def synthetic_pairs(
    physics: Physics, model: greybox.GreyBoxParams, full: Batch, table_raw: jax.Array, n: int, seed: int
) -> tuple[jax.Array, jax.Array]:
    """``n`` synthetic (normalised feature [n, F], raw parameters [n, 5]) pairs for the
    encoder: raw parameters uniform over the box of the identified ones ``table_raw`` [L, 5]
    widened by :data:`SYNTHETIC_MARGIN_RAW` (density and wetting within the identified
    range), fills uniform over the train trials', each explored with a train trial's measured
    rotation through the fitted torque model, plus noise with the spread per feature of
    what that model leaves unexplained on the real trials (sensor noise and model mismatch,
    so that the encoder does not trust a feature more than the physics explains it)."""
    rng = np.random.default_rng([seed, 7])
    table = np.asarray(table_raw, float)
    lo, hi = table.min(axis=0), table.max(axis=0)
    margin = np.array([SYNTHETIC_MARGIN_RAW] * 3 + [0.0, 0.0])
    raw = jnp.asarray(rng.uniform(lo - margin, hi + margin, (n, table.shape[1])), jnp.float32)
    geom = physics.geom
    real = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(table_raw[full.liquid_index], full.mass_g, geom)
    fill_ml = np.asarray(real.fill_ml)
    fills = rng.uniform(fill_ml.min(), fill_ml.max(), n)
    rho = np.asarray(jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw, jnp.ones(n), geom).density_g_ml)
    mass_g = jnp.asarray(fills * rho, jnp.float32)
    liquid = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(raw, mass_g, geom)
    angle = full.angle[jnp.asarray(rng.integers(0, full.size, n))]
    total_g = mass_g + geom.bottle_mass_kg * 1000.0
    explore = jax.jit(jax.vmap(physics.feature, (None, 0, 0, 0)))  # one program (a shape each)
    feature = explore(model, liquid, angle, total_g)
    explained = explore(model, real, full.angle, full.feature[:, -1])
    spread = np.std(np.asarray(full.feature) - np.asarray(explained), axis=0)
    noisy = np.asarray(feature) + spread * rng.standard_normal(np.shape(feature))
    return jnp.asarray(physics.normaliser(noisy), jnp.float32), raw


def fit_encoder(
    batch: Batch,
    target_raw: jax.Array,
    params: greybox.GreyBoxParams,
    cfg: FitConfig,
    synthetic: tuple[jax.Array, jax.Array] | None = None,
) -> tuple[greybox.GreyBoxParams, list]:
    """Stage 2: the encoder regresses the identified raw parameters of each trial's liquid,
    and of the ``synthetic`` (normalised feature, raw) pairs (:func:`synthetic_pairs`) with
    ``cfg.synthetic_weight`` when given."""
    target = target_raw[batch.liquid_index]
    params = dataclasses.replace(params, encoder_bias=jnp.mean(target_raw, axis=0))
    x_all, y_all = batch.x, target
    weight = jnp.ones(batch.size)
    if synthetic is not None:
        x_syn, y_syn = synthetic
        x_all, y_all = jnp.concatenate([x_all, x_syn]), jnp.concatenate([y_all, y_syn])
        # Each group's mean loss, the synthetic one scaled by its weight.
        weight = jnp.concatenate([weight, jnp.full(x_syn.shape[0], cfg.synthetic_weight * batch.size / x_syn.shape[0])])
    n = int(x_all.shape[0])
    run = OptimiseConfig(cfg.encoder_steps, cfg.encoder_lr, n, cfg.seed, "encoder")
    data = (x_all, y_all, weight, params)
    enc, log = _optimise(encoder_trainer(cfg.encoder_weight_decay), params.encoder, data, n, run)
    return dataclasses.replace(params, encoder=enc), log


@shared_program
def encoder_trainer(weight_decay: float) -> tuple[optax.GradientTransformation, Callable]:
    """The :func:`train_step` of stage 2's loss (:func:`fit_encoder`), built once per
    process. The rest of the model (the encoder's bias) is the step's data, not a constant
    of it, so an ensemble's members, fitting at once, share one compilation instead of
    tracing and compiling one each."""

    def loss_fn(enc, data, idx):
        x, y, w, params = data
        pred = jax.vmap(lambda xi: greybox.encode(dataclasses.replace(params, encoder=enc), xi))(x[idx])
        err = jnp.sum(w[idx, None] * (pred - y[idx]) ** 2) / (jnp.sum(w[idx]) * y.shape[1])
        return err, {"raw_mse": err}

    return train_step(loss_fn, weight_decay)


def end_to_end(
    trainer,
    full: Batch,
    table: jax.Array,
    params: greybox.GreyBoxParams,
    train_items: np.ndarray,
    cfg: FitConfig,
    evaluate: Callable | None,
) -> tuple[greybox.GreyBoxParams, list]:
    """Stage 3: everything together on the trials ``train_items`` of ``full``, anchored
    to the identified raw parameters of the per-liquid ``table`` [L, 5] (frozen; a
    stream-excess column, [L, 6], goes on fitting), with the
    :func:`train_step` of :func:`stage_loss` that system identification ran; early
    stopping on ``evaluate(model params)`` when given."""
    judge = None if evaluate is None else (lambda p: evaluate(p[1]))
    run = OptimiseConfig(
        cfg.finetune_steps,
        cfg.finetune_lr,
        cfg.batch_size,
        cfg.seed + 1,
        "end to end",
        cfg.eval_every,
        cfg.patience_evals,
    )
    (_, params), log = _optimise(
        trainer, (table, params), full, train_items, run, judge, args=(Stage.for_end_to_end(cfg),)
    )
    return params, log


def holdout_split(liquids: list[str], fraction: float, seed: int, with_stacking: list[str] | None = None) -> list[str]:
    """Train liquids held out for early stopping (at least one when there are > 2). When
    ``with_stacking`` names the liquids with stacking data, at least one of them is held out
    (when there are two or more: one stays in training): the stacking band is calibrated on
    the held-out liquids."""
    if len(liquids) <= 2 or fraction <= 0.0:
        return []
    rng = np.random.default_rng(seed)
    k = max(1, int(round(fraction * len(liquids))))
    held = rng.choice(liquids, size=k, replace=False).tolist()
    stacking = [n for n in (with_stacking or []) if n in liquids]
    if len(stacking) >= 2 and not set(held) & set(stacking):
        held[-1] = str(rng.choice(stacking))
    return sorted(held)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What :func:`fit_greybox` returns.

    Attributes:
      params: the learned parameters.
      normaliser: the feature standardisation, fitted on the train trials not held out.
      sysid: the identified physical parameters of each train liquid, by name
        (``physics.greybox.properties`` without the fill).
      holdout: the train liquids held out for early stopping (may be empty).
      log: the loss terms of each stage ("system_identification", "encoder", "end_to_end").
      fit_seconds: wall time of the fit, s.
      bands: the uncertainty calibration on the held-out liquids (``fit.bands``), or None
        when none were held out.
    """

    params: greybox.GreyBoxParams
    normaliser: Normaliser
    sysid: dict[str, dict[str, float]]
    holdout: list[str]
    log: dict[str, list[dict[str, float]]]
    fit_seconds: float
    bands: BandCalibration | None = None
    identified: Identified | None = None
    encoder_error: np.ndarray | None = None  # [5, 5] E[(enc − identified)(…)ᵀ] on held-out liquids


@dataclasses.dataclass(frozen=True)
class Identified:
    """What system identification (stage 1) found, for another fit of the same train
    trials to start from (:attr:`FitConfig.ensemble_shared_sysid`): the per-liquid table
    (raw parameters [L, 5], or [L, 6] with the stream excess: :func:`split_table`) and the
    fitted cells; its loss log."""

    raw: jax.Array
    nozzle: Any
    slosh: Any
    bead: Any
    log: list


@shared_program
def _held_out_programs(geom: Geometry) -> tuple[Callable, Callable]:
    """Jitted ``(params, held-out Batch) -> (flow [n, 18], stacking [n, 10])`` and the
    early-stopping score of the same curves (``(params, Batch, offset of the stacking
    labels [n], ml/cm)``: :func:`split_table`), once per cell: the held-out trials are
    arguments of the programs (not constants of them), so every fit of the cell, an
    ensemble's members and a benchmark's folds, runs one compilation."""
    command = Physics(geom, _NO_NORMALISER).command

    @jax.jit
    def held_curves(p, hb: Batch):
        q, lam, _ = jax.vmap(lambda x, m: greybox.predict_one(p, x, m, geom, command, FLOW_T_S, STACKING_WIDTHS_MM))(
            hb.x, hb.mass_g
        )
        return q, lam

    @jax.jit
    def held_score(p, hb: Batch, stack_offset_ml_cm: jax.Array):
        q, lam = held_curves(p, hb)
        flow_err = jnp.mean(jnp.abs(q - hb.flow))
        w = hb.stack_mask[:, None] * hb.stack_weight
        stack_err = jnp.sum(w * jnp.abs(lam + stack_offset_ml_cm[:, None] - hb.stack)) / jnp.maximum(jnp.sum(w), 1.0)
        return flow_err / FLOW_SCALE_ML_S + stack_err / STACKING_SCALE_ML_CM

    return held_curves, held_score


def fit_greybox(arrays: TrialArrays, geom: Geometry, cfg: FitConfig, identified: Identified | None = None) -> FitResult:
    """Run the three stages on the train trials ``arrays`` of the cell ``geom``; with
    ``identified`` (another fit's :attr:`FitResult.identified` on the same trials), start
    from its system identification instead of running stage 1 again."""
    t0 = time.perf_counter()
    stacking_liquids = sorted({n for n, has in zip(arrays.liquid_names, arrays.has_stacking) if has})
    held = holdout_split(arrays.liquids, cfg.holdout_fraction, cfg.seed, stacking_liquids)
    is_held = np.isin(arrays.liquid_names, held)
    # One minibatch size for stages 1 and 3 (the end-to-end stage draws from fewer trials,
    # without the held-out ones): another shape would compile their shared step again.
    cfg = dataclasses.replace(cfg, batch_size=min(cfg.batch_size, int(np.sum(~is_held))))
    norm = Normaliser.fit(arrays.feature[~is_held])
    physics = Physics(geom, norm)
    params = greybox.init_params(jax.random.PRNGKey(cfg.seed), arrays.feature.shape[1], bounds=cfg.bounds)
    if cfg.scale_lag_s > 0:  # held there: the stages give it no gradient
        params = dataclasses.replace(params, nozzle=with_scale_lag(params.nozzle, cfg.scale_lag_s))

    def batch_of(some: TrialArrays) -> Batch:
        return Batch.of(some, norm, cfg.stacking_extrapolated_weight, cfg.early_flow_weight, cfg.spline_observation)

    full = batch_of(arrays)
    trainer = stage_trainer_of(geom, cfg)
    # System identification uses every train liquid (it is also the per-liquid report);
    # the held-out ones then only judge the encoder, which never sees them.
    if identified is None:
        table, params, log_sysid = system_identification(
            physics, full, len(arrays.liquids), params, cfg, trainer=trainer
        )
    else:  # this fit's own networks (its seed's), the identified liquids and cells
        table, log_sysid = identified.raw, identified.log
        params = dataclasses.replace(params, nozzle=identified.nozzle, slosh=identified.slosh, bead=identified.bead)
    found = Identified(table, params.nozzle, params.slosh, params.bead, log_sysid)
    raw, _ = split_table(table)
    train = arrays.subset(~is_held)
    # The identified raw parameters, re-indexed to the training subset's liquids.
    train_raw = raw[jnp.asarray([arrays.liquids.index(n) for n in train.liquids])]
    batch = batch_of(train)
    synthetic = None
    if cfg.synthetic_liquids > 0:
        synthetic = synthetic_pairs(physics, params, batch, train_raw, cfg.synthetic_liquids, cfg.seed)
    params, log_enc = fit_encoder(batch, train_raw, params, cfg, synthetic)

    evaluate: Callable[[greybox.GreyBoxParams], jax.Array] | None = None
    predict_held: Callable[[greybox.GreyBoxParams], tuple[jax.Array, jax.Array]] | None = None
    if held:
        held_arrays = arrays.subset(is_held)
        held_batch = batch_of(held_arrays)

        held_curves, held_score = _held_out_programs(geom)
        table_rows = np.array([arrays.liquids.index(n) for n in held_arrays.liquid_names])
        # Each held-out liquid's labels read as its identified stream excess says (stage 1
        # fitted every train liquid's; 0 without the excess column).
        held_offset = split_table(table[jnp.asarray(table_rows)])[1]

        def evaluate(p):
            return held_score(p, held_batch, held_offset)

        def predict_held(p):
            return held_curves(p, held_batch)

    params, log_e2e = end_to_end(trainer, full, table, params, np.flatnonzero(~is_held), cfg, evaluate)
    liquids_phys = jax.vmap(greybox.raw_to_liquid, (0, 0, None))(
        raw,
        jnp.asarray([arrays.liquid_mass_g[arrays.liquid_index == i].mean() for i in range(len(arrays.liquids))]),
        geom,
    )
    sysid = {
        name: {k: float(np.asarray(v)[i]) for k, v in greybox.properties(liquids_phys).items() if k != "fill_ml"}
        for i, name in enumerate(arrays.liquids)
    }
    if table.shape[1] > LIQUID_RAW_SIZE:  # what stage 1 read of each labelled liquid's streams
        excess = np.asarray(stream_excess_ml(table[:, LIQUID_RAW_SIZE]), float)
        for i, name in enumerate(arrays.liquids):
            if name in stacking_liquids:
                sysid[name]["stream_excess_ml"] = float(excess[i])
    cal = None
    encoder_error = None
    if predict_held is not None:  # held_arrays and held_batch are the held-out trials' (above)
        # The encoder's error on liquids it never saw, against their identified parameters.
        enc_raw = jax.vmap(lambda x: greybox.encode(params, x))(held_batch.x)
        miss = np.asarray(enc_raw, float) - np.asarray(raw, float)[table_rows]  # float64: a sound moment
        encoder_error = miss.T @ miss / miss.shape[0]
        q_held, lam_held = (np.asarray(a, float) for a in predict_held(params))
        # The bands hold the truth as the labels tell it: the curve plus the label's excess.
        lam_held = lam_held + np.asarray(held_offset, float)[:, None]
        labelled = held_arrays.has_stacking[:, None] & np.isfinite(held_arrays.stacking_ml_cm)
        if held_arrays.stacking_labelled is not None:
            labelled &= held_arrays.stacking_labelled
        cal = calibrate_bands(
            q_held,
            held_arrays.flow_ml_s,
            lam_held,
            held_arrays.stacking_ml_cm,
            labelled,
            np.sqrt(np.mean(norm(held_arrays.feature) ** 2, axis=1)),
            tuple(held),
            widen_flow=cfg.band_widen_flow,
            widen_stacking=cfg.band_widen_stacking,
        )
    return FitResult(
        params=params,
        normaliser=norm,
        sysid=sysid,
        holdout=held,
        log={"system_identification": log_sysid, "encoder": log_enc, "end_to_end": log_e2e},
        fit_seconds=time.perf_counter() - t0,
        bands=cal,
        identified=found,
        encoder_error=encoder_error,
    )


# Test-time refinement's settings: of 100/300 steps and priors 0, 0.03, 0.1, 1, the ones
# with the lowest flow error on the held-out train liquids of the simulated benchmark's
# fits (``bench/refine_bench.py``; its figures are in docs/benchmarks.md). Without a prior
# the torque alone leaves the liquid under-determined.
REFINE_STEPS = 300
REFINE_PRIOR_WEIGHT = 0.03


def refine_liquids(
    params: greybox.GreyBoxParams,
    physics: Physics,
    x: jax.Array,
    mass_g: jax.Array,
    angle: jax.Array,
    feature: jax.Array,
    feature_std: jax.Array,
    steps: int = REFINE_STEPS,
    lr: float = 0.05,
    prior_weight: float = REFINE_PRIOR_WEIGHT,
) -> jax.Array:
    """Test-time refinement: start from the encoder's raw parameters of each trial and fit
    the torque model to its own exploration (feature reconstruction, scaled L1), with a
    quadratic prior on the raw parameters (weight ``prior_weight``) that keeps them near
    the encoder's estimate; ``steps`` of Adam at ``lr``. Inputs as :class:`Batch`'s
    ``x``, ``mass_g``, ``angle``, ``feature`` [n, ...]; ``feature_std`` [F] the model's
    feature normaliser's std (the reconstruction's scale). Returns refined raw [n, 5]."""
    flow = jnp.zeros((x.shape[0], FLOW_T_S.size), jnp.float32)
    free_density = jnp.full(x.shape[0], jnp.nan, jnp.float32)
    return _refiner(physics, steps, lr, prior_weight, 0.0)(
        params, x, mass_g, angle, feature, flow, feature_std, free_density
    )


# Calibration on one squeeze over the scale (issue 15 §1): the measured flow curve weighs
# as much as the exploration (each term is ~1 at a typical error), and the prior is the
# refinement's. Of priors 0.003/0.03/0.3, flow weights 1/3, 300/600 steps and lr 0.05/0.1,
# all within 0.003 ml/s of each other on the shipped model's held-out train liquids. 75 steps
# calibrate as well as 300 on held-out train liquids of every world, in a quarter of the time
# (one trial, compiled: 0.47 s against 2.0 s): flow at another fill 0.034 / 0.053 / 0.055
# against 0.034 / 0.052 / 0.055 ml/s (python bench/calibration_selection.py), width at another
# fill 45.7 / 39.2 / 53.1 against 45.8 / 38.6 / 53.4 % (bench/worlds.py --validate --calibrate
# [--calibrate-steps 75]; bench/results/worlds_selection.json).
CALIBRATE_STEPS = 75
CALIBRATE_FLOW_WEIGHT = 1.0
CALIBRATE_PRIOR_WEIGHT = REFINE_PRIOR_WEIGHT
# Share of what the calibrated model still misses of the calibration squeeze (measured −
# model flow, per knot) that is carried into its predictions: the model's shape error
# carries over to another fill, the scale's noise does not. On held-out train liquids of
# the three worlds, calibrated at another fill (flow vs truth, ml/s), carrying 0 / 0.5 / 1:
# reference 0.040 / 0.034 / 0.045, springback 0.051 / 0.052 / 0.066, meniscus 0.058 / 0.055 /
# 0.068 (the encoder alone 0.113 / 0.109 / 0.107; bench/results/calibration_selection.json).
CALIBRATE_FLOW_CARRY = 0.5
# Whether a calibration holds the sauce's density at the one its measured flow was computed
# with (the known one, or the model's estimate where none is known): the squeeze's scale
# mass over that density is the flow it fits, and the weighed liquid mass over it the fill.
# Left free, the calibration moved the density to wherever the flow fitted best (meniscus's
# thick caramel, 1.38 g/ml, read 1.04-1.27 at its four fills, so its 500 ml bottle was planned
# as 537 ml in a 560 ml bottle and calibrated at 400 ml predicted 1.4 ml/s where 0.26 came
# out). On held-out train liquids of three folds (bench/worlds.py --validate --calibrate) the
# calibrated fill error fell from 3.1 / 7.3 / 5.9 % to 0 with the flow level (0.039 / 0.030 /
# 0.043 ml/s either way) and the lines level: own squeeze 18.6 / 23.3 / 24.7 % against 18.7 /
# 22.5 / 24.9 %, another fill 19.8 / 24.2 / 29.2 against 19.6 / 25.1 / 30.0 % (worlds_selection.json).
CALIBRATE_PIN_DENSITY = True
DENSITY_RAW_INDEX = [f.name for f in dataclasses.fields(LiquidRaw)].index("density")


def calibrate_liquids(
    params: greybox.GreyBoxParams,
    physics: Physics,
    x: jax.Array,
    mass_g: jax.Array,
    angle: jax.Array,
    feature: jax.Array,
    flow_ml_s: jax.Array,
    feature_std: jax.Array,
    steps: int = CALIBRATE_STEPS,
    lr: float = 0.05,
    prior_weight: float = CALIBRATE_PRIOR_WEIGHT,
    flow_weight: float = CALIBRATE_FLOW_WEIGHT,
    density_g_ml: np.ndarray | None = None,
) -> jax.Array:
    """Calibration on a squeeze: :func:`refine_liquids` with the trial's measured flow curve
    ``flow_ml_s`` [n, 18] (ml/s at :data:`ka.curves.FLOW_T_S`; NaN where unmeasured) as a
    second term — the model's flow (physics and residuals) against it, scaled L1, weight
    ``flow_weight`` — so the sauce's parameters explain both its exploration and what came
    out of the bottle. ``density_g_ml`` [n] (g/ml; NaN: free) holds a trial's density at the
    one its flow was measured with (:data:`CALIBRATE_PIN_DENSITY`), so the fill, mass over
    density, is that density's. Returns calibrated raw [n, 5] (the fill follows each
    trial's mass)."""
    n = x.shape[0]
    pinned = jnp.full(n, jnp.nan, jnp.float32)
    if density_g_ml is not None:
        rho = np.asarray(density_g_ml, float)
        known = np.isfinite(rho)
        raw_rho = bounds_of(Liquid)["density_g_ml"].to_raw(np.where(known, rho, 1.0))
        pinned = jnp.asarray(np.where(known, raw_rho, np.nan), jnp.float32)
    return _refiner(physics, steps, lr, prior_weight, flow_weight)(
        params, x, mass_g, angle, feature, flow_ml_s, feature_std, pinned
    )


@functools.lru_cache(maxsize=8)
def _refiner(physics: Physics, steps: int, lr: float, prior_weight: float, flow_weight: float) -> Callable:
    """The jitted refinement (``flow_weight`` 0) or calibration for one cell and setting,
    built once: every later call with the same shapes runs without compiling again."""
    opt = optax.adam(lr)

    def loss(raw, raw_enc, params, x, m, a, f, q_meas, std):
        liquid = greybox.raw_to_liquid(raw, m, physics.geom)
        feat = physics.feature(params, liquid, a, f[-1])
        value = jnp.mean(jnp.abs(feat - f) / std) + prior_weight * jnp.mean((raw - raw_enc) ** 2)
        if flow_weight:
            q_phys, lam_phys = physics.curves(params, liquid)
            q, _ = greybox.with_residuals(params, x, q_phys, lam_phys)
            seen = jnp.isfinite(q_meas)
            miss = jnp.where(seen, jnp.abs(q - jnp.where(seen, q_meas, 0.0)), 0.0)
            value = value + flow_weight * jnp.sum(miss) / jnp.maximum(jnp.sum(seen), 1) / FLOW_SCALE_ML_S
        return value

    def one(params, x, m, a, f, q_meas, std, pinned_density_raw):
        raw_enc = greybox.encode(params, x)
        # A pinned density (finite raw value) replaces the encoder's and is never moved: its
        # gradient is zeroed, so Adam leaves it where it starts.
        free = jnp.arange(raw_enc.shape[-1]) != DENSITY_RAW_INDEX
        free = free | ~jnp.isfinite(pinned_density_raw)
        raw_enc = jnp.where(free, raw_enc, jnp.nan_to_num(pinned_density_raw))
        args = (raw_enc, params, x, m, a, f, q_meas, std)

        # A step that lands where the physics gives no finite loss (a sauce pushed to an
        # extreme, e.g. a held-out liquid's calibration) goes back to the last raw whose loss
        # and gradient were finite, with Adam's state as it was there: the result is never
        # NaN. Where every step stays finite this is plain Adam, bit for bit.
        def step(carry, _):
            raw, s, good = carry
            value, g = jax.value_and_grad(loss)(raw, *args)
            g = jnp.where(free, g, 0.0)
            ok = jnp.isfinite(value) & jnp.all(jnp.isfinite(g))
            good = jnp.where(ok, raw, good)
            u, s_next = opt.update(jnp.where(ok, g, 0.0), s, raw)
            s = jax.tree.map(lambda new, old: jnp.where(ok, new, old), s_next, s)
            return (jnp.where(ok, optax.apply_updates(raw, u), good), s, good), None

        (raw, _, good), _ = jax.lax.scan(step, (raw_enc, opt.init(raw_enc), raw_enc), None, length=steps)
        return jnp.where(jnp.isfinite(loss(raw, *args)), raw, good)

    # The feature std is an argument, so models of one cell with other normalisers (an
    # ensemble's members, sharing this program) each refine with their own.
    return jax.jit(jax.vmap(one, (None, 0, 0, 0, 0, 0, None, 0)))
