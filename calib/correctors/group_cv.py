"""The far cross-validation: whole groups of training poses left out (calib.arm_trend.groups_of: k-means
blocks of (sin q, cos q), a target with its fiducials or a pose with its repeats kept whole), each
group's poses predicted from the others. Leaving one pose out only ever asks about a query next to the
data; a left-out block's poses are 20-100 deg from the rest (series B), where test poses far from the
data are too. The error models' factors as functions of that distance and the fallback rule are
fitted on this and the ordinary cross-validation together."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from calib import arm_trend
from calib import field as fld
from calib.correctors.error_model import BAND_MIN, BANDS_MAX
from calib.se3 import Array

PER_GROUP = 40  # poses predicted per left-out group (the figures need no more; the cost is per pose)
MIN_KEEP = 8  # a group leaving fewer poses than this is not left out


@dataclass
class FarCV:
    """Far cross-validation at poses idx (indices among the CV data's poses q): group (their fold),
    keep (each fold's predicting poses), near (the Eq.-10 distance to the nearest of them) and the GP
    field's prediction from them (None without the GP)."""

    idx: np.ndarray
    group: np.ndarray
    keep: list[np.ndarray]
    near: Array
    gp: fld.FieldPrediction | None
    isolated: np.ndarray  # (len(idx),) the pose is of the isolated fold

    def sets(self) -> list[np.ndarray]:
        """Masks of idx: the left-out groups' poses, the isolated fold's (two kinds of far query)."""
        return [m for m in (~self.isolated, self.isolated) if m.any()]

    def kept(self, g: int) -> np.ndarray:
        """Indices of the poses fold g predicts from."""
        return self.keep[g]


ISOLATED = 1 / 8  # share of the poses, the most isolated ones, left out together as one more fold
# the isolated fold's poses predicted at most: as many as the error models' distance bands can use
# (series B's 162 all); all of the fold is left out, whatever its size
ISOLATED_MAX = BANDS_MAX * BAND_MIN


def far_cv(q: Array, E_fit: Array, gp: fld.ResidualField | None, *, seed: int = 0,
           per_group: int = PER_GROUP) -> FarCV | None:
    """Every group left out in turn, and the most isolated poses (largest distance to their nearest
    other pose: where the arm trend extrapolates, as at a test pose far from every measured one) left
    out together; None: fewer than 2 groups. The GP field's hyper-parameters kept, its arm trend
    refitted without the fold, its interpolation over the other poses only: far_folds, then with_gp."""
    f = far_folds(q, seed=seed, per_group=per_group)
    return f if f is None or gp is None else with_gp(f, gp, E_fit)


def far_folds(q: Array, *, seed: int = 0, per_group: int = PER_GROUP) -> FarCV | None:
    """far_cv's folds, their query poses and distances, without the GP's predictions (gp None): what
    the correctors without a GP field need, ready before the GP is fitted."""
    q = np.asarray(q, dtype=float)
    labels = arm_trend.groups_of(q, seed=seed)
    G = int(labels.max()) + 1 if len(labels) else 0
    if G < 2:
        return None
    rng = np.random.default_rng(seed)
    iso = np.argsort(cKDTree(q).query(q, k=2, p=1)[0][:, 1])[-max(1, int(ISOLATED * len(q))):]
    folds = [np.flatnonzero(labels == g) for g in range(G)] + [np.sort(iso)]
    idx_l: list[np.ndarray] = []
    grp_l: list[np.ndarray] = []
    keep: list[np.ndarray] = []
    i_of: list[int] = []
    for i, members in enumerate(folds):
        rest = np.setdiff1d(np.arange(len(q)), members)
        if len(rest) < MIN_KEEP:
            continue
        cap = per_group if i < G else ISOLATED_MAX
        if len(members) > cap:
            members = np.sort(rng.choice(members, cap, replace=False))
        idx_l.append(members)
        i_of.append(i)
        grp_l.append(np.full(len(members), len(keep)))
        keep.append(rest)
    if not idx_l:
        return None
    idx, group = np.concatenate(idx_l), np.concatenate(grp_l)
    near = np.empty(len(idx))
    for g, rest in enumerate(keep):
        sel = group == g
        near[sel] = cKDTree(q[rest]).query(q[idx[sel]], k=1, p=1)[0]
    iso_fold = [g for g, members in enumerate(idx_l) if i_of[g] == G]
    return FarCV(idx, group, keep, near, None, np.isin(group, iso_fold))


def with_gp(f: FarCV, gp: fld.ResidualField, E_fit: Array) -> FarCV:
    """The folds f with the GP field's predictions at their queries, each fold's from the GP refitted
    (hyper-parameters kept) on the fold's kept poses, side by side; E_fit the residuals gp was fitted
    on."""
    return dataclasses.replace(f, gp=fld.predict_without(gp, np.asarray(E_fit, dtype=float), f.keep, f.idx,
                                                         f.group))

