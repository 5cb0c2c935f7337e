"""Surrogate models for design optimisation: [ZS2560]'s BP network and two cross-checks.

* :class:`BPNetwork` -- [ZS2560] Eq. 11: one sigmoid hidden layer, linear output,
  ``G(x) = b2 + sum_i w_i sigma(b1_i + sum_j eta_ij x_j)``. (Eq. 11 as printed omits the
  output weights w_i; a BP network has them, and without them the output could not be scaled.)
  Hidden size from Eq. 12, ``N_h <= sqrt(N_in + q) + s`` with s = 2, i.e. floor(sqrt(N_in+q)+2).
  Trained by Levenberg-Marquardt (``scipy.optimize.least_squares(method="lm")``) from several
  seeded random starts. A small weight-decay term is appended to the residuals (weights times
  sqrt(reg)): it keeps the problem well posed when the net has more weights than samples
  ([ZS2560]: 71 weights, 20 samples) -- MINPACK's LM needs at least as many residuals as
  unknowns -- and plays the role of MATLAB's "trainbr" regularisation.
* :class:`QuadraticRS` -- quadratic response surface by ridge least squares; the term set is
  the largest of {full quadratic, linear + squares, linear} that the sample count supports.
* :class:`GaussianProcess` -- squared-exponential kernel (isotropic or ARD), constant mean,
  fitted noise, hyperparameters by maximum log marginal likelihood (L-BFGS-B, seeded restarts).

All models scale inputs to [-1, 1] by the given bounds (MATLAB "mapminmax") and standardise the
output, so the hyperparameter defaults are scale-free. :func:`compare_surrogates` splits the data
([ZS2560]: 20 train / 7 test out of 27), fits all three, reports test errors and sets
``network_trusted = False`` when the network's test RMSE exceeds ``trust_factor`` times the best
cross-check's, or its test RMSE exceeds ``max_nrmse`` times the test responses' spread. A network
whose test RMSE is below ``NEGLIGIBLE_NRMSE`` (1 %) of that spread is trusted whatever the
cross-checks reach: at that level "twice as large" compares optimiser luck, not fitness.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import least_squares, minimize


def hidden_size_eq12(n_inputs: int, n_outputs: int = 1, s: int = 2) -> int:
    """Largest hidden-layer size allowed by [ZS2560] Eq. 12, floor(sqrt(N_in + q) + s)."""
    return int(np.floor(np.sqrt(n_inputs + n_outputs) + s))


class _Scaler:
    """Inputs to [-1, 1] by bounds; output standardised by the training mean and std."""

    def __init__(self, lower, upper, y):
        self.lo = np.asarray(lower, float)
        self.hi = np.asarray(upper, float)
        if np.any(self.hi <= self.lo):
            raise ValueError("every upper bound must exceed its lower bound")
        self.ym = float(np.mean(y))
        self.ys = float(np.std(y)) or 1.0

    def x(self, X):
        return 2.0 * (np.asarray(X, float) - self.lo) / (self.hi - self.lo) - 1.0

    def y(self, y):
        return (np.asarray(y, float) - self.ym) / self.ys

    def y_inv(self, z):
        return np.asarray(z) * self.ys + self.ym


def _bounds_from(X, lower, upper):
    X = np.asarray(X, float)
    lo = X.min(0) if lower is None else np.asarray(lower, float)
    hi = X.max(0) if upper is None else np.asarray(upper, float)
    hi = np.where(hi > lo, hi, lo + 1.0)
    return lo, hi


def _sigmoid(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))      # = 1/(1+exp(-z)), without overflow


@dataclass
class BPNetwork:
    """[ZS2560] Eq. 11 network, trained by Levenberg-Marquardt.

    Parameters
    ----------
    hidden : int or None
        Hidden-layer size; None -> :func:`hidden_size_eq12`.
    restarts : int
        Number of seeded random initialisations; the one with the lowest regularised training
        loss is kept (the test set is never used to choose).
    reg : float
        Weight-decay factor on the normalised weights (dimensionless).
    seed : int
        Seed of the initialisations.
    """
    hidden: int | None = None
    restarts: int = 8
    reg: float = 1e-3
    seed: int = 0
    max_nfev: int = 2000
    params_: np.ndarray | None = field(default=None, repr=False)
    train_rmse_: float = float("nan")

    def _unpack(self, p, d):
        h = self.hidden_
        W = p[:h * d].reshape(h, d)
        b1 = p[h * d:h * d + h]
        w2 = p[h * d + h:h * d + 2 * h]
        b2 = p[-1]
        return W, b1, w2, b2

    def _forward(self, p, Z):
        W, b1, w2, b2 = self._unpack(p, Z.shape[1])
        return b2 + _sigmoid(Z @ W.T + b1) @ w2

    def fit(self, X, y, lower=None, upper=None) -> "BPNetwork":
        """Fit to X (n, d) and y (n,); bounds (d,) define the input scaling."""
        X = np.atleast_2d(np.asarray(X, float))
        y = np.asarray(y, float).ravel()
        lo, hi = _bounds_from(X, lower, upper)
        self.scaler_ = _Scaler(lo, hi, y)
        Z, t = self.scaler_.x(X), self.scaler_.y(y)
        d = X.shape[1]
        self.hidden_ = self.hidden or hidden_size_eq12(d)
        n_p = self.hidden_ * (d + 2) + 1
        sr = np.sqrt(self.reg)

        def resid(p):
            return np.concatenate([self._forward(p, Z) - t, sr * p])

        h = self.hidden_

        def jac(p):
            W, b1, w2, _ = self._unpack(p, d)
            S = _sigmoid(Z @ W.T + b1)                     # (n, h)
            G = S * (1.0 - S) * w2                         # d out / d a_i
            Jd = np.hstack([(G[:, :, None] * Z[:, None, :]).reshape(len(Z), h * d), G, S,
                            np.ones((len(Z), 1))])
            return np.vstack([Jd, sr * np.eye(n_p)])

        rng = np.random.default_rng(self.seed)
        best = None
        for _ in range(max(1, self.restarts)):
            # Nguyen-Widrow-like scale: hidden pre-activations O(1) over the unit box.
            p0 = rng.normal(0.0, 1.0, n_p)
            p0[:self.hidden_ * d] *= 2.0 / np.sqrt(d)
            res = least_squares(resid, p0, jac=jac, method="lm", max_nfev=self.max_nfev)
            if best is None or res.cost < best.cost:
                best = res
        self.params_ = best.x
        self.train_rmse_ = float(np.sqrt(np.mean((self.predict(X) - y) ** 2)))
        return self

    def predict(self, X) -> np.ndarray:
        """Predicted response at X (n, d) -> (n,)."""
        Z = self.scaler_.x(np.atleast_2d(np.asarray(X, float)))
        return self.scaler_.y_inv(self._forward(self.params_, Z))


def _quad_features(Z, kind):
    n, d = Z.shape
    cols = [np.ones(n), *Z.T]
    if kind in ("full", "squares"):
        cols += [Z[:, j] ** 2 for j in range(d)]
    if kind == "full":
        cols += [Z[:, a] * Z[:, b] for a in range(d) for b in range(a + 1, d)]
    return np.column_stack(cols)


@dataclass
class QuadraticRS:
    """Quadratic response surface, ridge least squares on inputs scaled to [-1, 1].

    ``kind`` "auto" picks "full" (1 + d + d(d+1)/2 terms) if the sample count allows it,
    else "squares" (1 + 2d), else "linear" (1 + d).
    """
    kind: str = "auto"
    ridge: float = 1e-6

    def fit(self, X, y, lower=None, upper=None) -> "QuadraticRS":
        X = np.atleast_2d(np.asarray(X, float))
        y = np.asarray(y, float).ravel()
        n, d = X.shape
        self.scaler_ = _Scaler(*_bounds_from(X, lower, upper), y)
        kind = self.kind
        if kind == "auto":
            kind = ("full" if n >= 1 + d + d * (d + 1) // 2 else
                    "squares" if n >= 1 + 2 * d else "linear")
        self.kind_ = kind
        F = _quad_features(self.scaler_.x(X), kind)
        t = self.scaler_.y(y)
        A = F.T @ F + self.ridge * np.eye(F.shape[1])
        self.coef_ = np.linalg.solve(A, F.T @ t)
        return self

    def predict(self, X) -> np.ndarray:
        Z = self.scaler_.x(np.atleast_2d(np.asarray(X, float)))
        return self.scaler_.y_inv(_quad_features(Z, self.kind_) @ self.coef_)


@dataclass
class GaussianProcess:
    """Gaussian-process regression, squared-exponential kernel, constant mean.

    k(a, b) = s2 exp(-0.5 sum_j ((a_j - b_j)/l_j)^2) + noise * delta_ab on inputs scaled to
    [-1, 1] and a standardised output. ``ard`` gives one length scale per input.
    """
    ard: bool = False
    restarts: int = 4
    seed: int = 0

    def _K(self, A, B, theta):
        d = A.shape[1]
        ls = np.exp(theta[:d] if self.ard else np.repeat(theta[0], d))
        s2 = np.exp(theta[-2])
        D = (((A[:, None, :] - B[None, :, :]) / ls) ** 2).sum(-1)
        return s2 * np.exp(-0.5 * D)

    def _nll(self, theta, Z, t):
        n = len(t)
        K = self._K(Z, Z, theta) + (np.exp(theta[-1]) + 1e-10) * np.eye(n)
        try:
            c = cho_factor(K, lower=True)
        except np.linalg.LinAlgError:
            return 1e10
        one = np.ones(n)
        Ki1 = cho_solve(c, one)
        mu = float(one @ cho_solve(c, t)) / float(one @ Ki1)
        r = t - mu
        return 0.5 * r @ cho_solve(c, r) + np.log(np.diag(c[0])).sum()

    def fit(self, X, y, lower=None, upper=None) -> "GaussianProcess":
        X = np.atleast_2d(np.asarray(X, float))
        y = np.asarray(y, float).ravel()
        d = X.shape[1]
        self.scaler_ = _Scaler(*_bounds_from(X, lower, upper), y)
        Z, t = self.scaler_.x(X), self.scaler_.y(y)
        n_ls = d if self.ard else 1
        # log length scale in [log 0.05, log 20], log signal var, log noise var
        bounds = [(np.log(0.05), np.log(20.0))] * n_ls + [(np.log(1e-2), np.log(1e2)),
                                                           (np.log(1e-8), np.log(1.0))]
        rng = np.random.default_rng(self.seed)
        best = None
        for r in range(max(1, self.restarts)):
            th0 = np.array([rng.uniform(lo, hi) for lo, hi in bounds]) if r else \
                np.array([np.log(1.0)] * n_ls + [0.0, np.log(1e-4)])
            res = minimize(self._nll, th0, args=(Z, t), method="L-BFGS-B", bounds=bounds)
            if best is None or res.fun < best.fun:
                best = res
        self.theta_ = best.x
        n = len(t)
        K = self._K(Z, Z, self.theta_) + (np.exp(self.theta_[-1]) + 1e-10) * np.eye(n)
        self.chol_ = cho_factor(K, lower=True)
        one = np.ones(n)
        self.mu_ = float(one @ cho_solve(self.chol_, t)) / float(one @ cho_solve(self.chol_, one))
        self.alpha_ = cho_solve(self.chol_, t - self.mu_)
        self.Z_ = Z
        return self

    def predict(self, X, return_std: bool = False):
        Zs = self.scaler_.x(np.atleast_2d(np.asarray(X, float)))
        Ks = self._K(Zs, self.Z_, self.theta_)
        mean = self.scaler_.y_inv(self.mu_ + Ks @ self.alpha_)
        if not return_std:
            return mean
        v = cho_solve(self.chol_, Ks.T)
        var = np.exp(self.theta_[-2]) - np.einsum("ij,ji->i", Ks, v)
        return mean, np.sqrt(np.maximum(var, 0.0)) * self.scaler_.ys


def error_metrics(y_true, y_pred) -> dict:
    """RMSE, max |error|, max relative error [-] ([ZS2560] Fig. 12) and NRMSE = RMSE/std(y_true)."""
    y_true = np.asarray(y_true, float)
    e = np.asarray(y_pred, float) - y_true
    rmse = float(np.sqrt(np.mean(e ** 2)))
    denom = np.where(np.abs(y_true) > 0, np.abs(y_true), np.nan)
    sd = float(np.std(y_true))
    return {"rmse": rmse, "max_abs": float(np.max(np.abs(e))),
            "max_rel": float(np.nanmax(np.abs(e) / denom)) if np.isfinite(denom).any() else np.nan,
            "nrmse": rmse / sd if sd > 0 else np.nan}


def split_indices(n: int, test_fraction: float = 7 / 27, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Seeded random train/test split; default fraction is [ZS2560]'s 7 of 27."""
    n_test = int(round(n * test_fraction))
    n_test = min(max(n_test, 1), n - 2) if n >= 3 else 0
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_test:]), np.sort(perm[:n_test])


@dataclass
class SurrogateReport:
    """Result of :func:`compare_surrogates`.

    Attributes
    ----------
    models : dict name -> fitted model ("network", "quadratic", "gp"), fitted on the training set
    errors : pandas.DataFrame, index = model names, columns "train rmse", "test rmse",
        "test max_abs", "test max_rel [-]", "test nrmse [-]" (response units unless marked)
    network_trusted : bool, False if network test rmse > trust_factor * best cross-check's, or
        its test nrmse > max_nrmse; True whenever its test nrmse <= NEGLIGIBLE_NRMSE
    best_crosscheck : name of the cross-check with the lower test rmse
    train_idx, test_idx : index arrays of the split
    """
    models: dict
    errors: pd.DataFrame
    network_trusted: bool
    best_crosscheck: str
    train_idx: np.ndarray
    test_idx: np.ndarray
    trust_factor: float = 2.0
    max_nrmse: float = 0.3


NEGLIGIBLE_NRMSE = 0.01   # a test NRMSE this small is trusted outright (module docstring)


def assess_surrogates(models: dict, X, y, train_idx, test_idx, trust_factor: float = 2.0,
                      max_nrmse: float = 0.3) -> SurrogateReport:
    """Errors of already-fitted ``models`` ("network", "quadratic", "gp") on a split.

    The network is trusted when its test RMSE is at most ``trust_factor`` times the best
    cross-check's AND its test NRMSE (RMSE / std of the test responses) is at most ``max_nrmse``:
    a network no better than predicting the mean is not trusted however bad the others are.
    A test NRMSE at most `NEGLIGIBLE_NRMSE` is trusted in any case.
    """
    X = np.atleast_2d(np.asarray(X, float))
    y = np.asarray(y, float).ravel()
    tr, te = np.asarray(train_idx), np.asarray(test_idx)
    rows = {}
    for name, m in models.items():
        row = {"train rmse": error_metrics(y[tr], m.predict(X[tr]))["rmse"]}
        if len(te):
            e = error_metrics(y[te], m.predict(X[te]))
            row.update({"test rmse": e["rmse"], "test max_abs": e["max_abs"],
                        "test max_rel [-]": e["max_rel"], "test nrmse [-]": e["nrmse"]})
        rows[name] = row
    errors = pd.DataFrame(rows).T
    if len(te):
        best_cc = min((k for k in models if k != "network"), key=lambda k: errors.loc[k, "test rmse"])
        net = errors.loc["network"]
        trusted = bool(net["test nrmse [-]"] <= NEGLIGIBLE_NRMSE
                       or (net["test rmse"] <= trust_factor * errors.loc[best_cc, "test rmse"] + 1e-300
                           and net["test nrmse [-]"] <= max_nrmse))
    else:
        best_cc, trusted = "gp", False
    return SurrogateReport(models, errors, trusted, best_cc, tr, te, trust_factor, max_nrmse)


def compare_surrogates(X, y, lower, upper, test_fraction: float = 7 / 27, seed: int = 0,
                       hidden: int | None = None, restarts: int = 8, reg: float = 1e-3,
                       trust_factor: float = 2.0, max_nrmse: float = 0.3) -> SurrogateReport:
    """Fit the BP network and the two cross-checks on a seeded split and compare test errors."""
    X = np.atleast_2d(np.asarray(X, float))
    y = np.asarray(y, float).ravel()
    tr, te = split_indices(len(y), test_fraction, seed)
    models = {"network": BPNetwork(hidden=hidden, restarts=restarts, reg=reg, seed=seed),
              "quadratic": QuadraticRS(),
              "gp": GaussianProcess(seed=seed)}
    for m in models.values():
        m.fit(X[tr], y[tr], lower, upper)
    return assess_surrogates(models, X, y, tr, te, trust_factor, max_nrmse)
