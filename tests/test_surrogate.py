"""BP network ([ZS2560] Eqs. 11-12, LM training) and the cross-check surrogates."""
import numpy as np
from scipy.optimize import approx_fprime

from pipeline.design import latin_hypercube
from pipeline.surrogate import (BPNetwork, GaussianProcess, QuadraticRS, compare_surrogates,
                                error_metrics, hidden_size_eq12, split_indices)

LO, HI = np.array([-1.5, -1.0]), np.array([1.5, 2.0])


def smooth(X):
    return np.sin(1.5 * X[:, 0]) * np.cos(X[:, 1]) + 0.3 * X[:, 0] ** 2 + 2.0


def sample(n, seed):
    return LO + (HI - LO) * latin_hypercube(n, 2, seed=seed)


def test_hidden_size_eq12():
    assert hidden_size_eq12(12, 1, 2) == 5       # [ZS2560]: sqrt(12 + 1) + 2 = 5.6
    assert hidden_size_eq12(2) == 3


def test_network_jacobian_matches_finite_differences():
    X = sample(10, 0)
    net = BPNetwork(hidden=3, restarts=1, max_nfev=1).fit(X, smooth(X), LO, HI)
    Z = net.scaler_.x(X)
    p = net.params_
    J = np.array([approx_fprime(p, lambda q: net._forward(q, Z)[i], 1e-7) for i in range(len(Z))])
    # rebuild the analytic Jacobian through one LM call's internals
    W, b1, w2, _ = net._unpack(p, 2)
    S = 1 / (1 + np.exp(-(Z @ W.T + b1)))
    G = S * (1 - S) * w2
    Ja = np.hstack([(G[:, :, None] * Z[:, None, :]).reshape(len(Z), -1), G, S, np.ones((len(Z), 1))])
    np.testing.assert_allclose(Ja, J, atol=1e-5)


def test_lm_network_fits_smooth_2d_function():
    X = sample(60, 1)
    Xt = LO + (HI - LO) * np.random.default_rng(9).random((500, 2))
    net = BPNetwork(hidden=8, restarts=4, reg=1e-5, seed=0).fit(X, smooth(X), LO, HI)
    e = error_metrics(smooth(Xt), net.predict(Xt))
    # Stated tolerance: test RMSE below 2 % of the response's standard deviation (0.59).
    assert e["nrmse"] < 0.02, e
    assert e["max_rel"] < 0.05, e


def test_eq12_network_on_quadratic_bowl():
    # Eq. 12 size (3 hidden for 2 inputs) on a smooth bowl from 30 samples: stated tolerance
    # RMSE < 5 % of the response's std and max relative error < 5 % over the whole box
    # (the largest errors are in the corners, outside the samples' hull).
    f = lambda X: 3.0 + (X[:, 0] - 0.2) ** 2 + 0.5 * (X[:, 1] - 0.5) ** 2
    X = sample(30, 2)
    Xt = LO + (HI - LO) * np.random.default_rng(3).random((300, 2))
    net = BPNetwork(restarts=6, reg=1e-6).fit(X, f(X), LO, HI)
    assert net.hidden_ == 3
    e = error_metrics(f(Xt), net.predict(Xt))
    assert e["nrmse"] < 0.05 and e["max_rel"] < 0.05, e


def test_quadratic_rs_is_exact_on_a_quadratic_and_degrades_term_set():
    f = lambda X: 1 + 2 * X[:, 0] - X[:, 1] + 0.5 * X[:, 0] * X[:, 1] + 3 * X[:, 1] ** 2
    X = sample(12, 4)
    q = QuadraticRS(ridge=0.0).fit(X, f(X), LO, HI)
    assert q.kind_ == "full"
    Xt = sample(50, 5)
    np.testing.assert_allclose(q.predict(Xt), f(Xt), rtol=1e-9)
    X12 = np.random.default_rng(0).random((20, 12))
    assert QuadraticRS().fit(X12, X12.sum(1)).kind_ == "linear"       # 20 < 25 = 1 + 2*12


def test_gp_interpolates_and_reports_uncertainty():
    X = sample(40, 6)
    gp = GaussianProcess(seed=1).fit(X, smooth(X), LO, HI)
    Xt = LO + (HI - LO) * np.random.default_rng(7).random((300, 2))
    assert error_metrics(smooth(Xt), gp.predict(Xt))["nrmse"] < 0.01
    _, sd_train = gp.predict(X[:5], return_std=True)
    _, sd_far = gp.predict(np.array([[5.0, 5.0]]), return_std=True)
    assert sd_far[0] > 100 * sd_train.max()


def test_split_is_seed001_20_7():
    tr, te = split_indices(27, seed=3)
    assert len(tr) == 20 and len(te) == 7 and not set(tr) & set(te)


def test_trust_flag_when_network_is_starved():
    # A linear trend in 12 inputs with 27 samples: a 5-hidden network (71 weights) is starved,
    # the quadratic (here: linear) cross-check is exact -> the network must not be trusted.
    rng = np.random.default_rng(0)
    X = rng.random((27, 12))
    y = X @ np.linspace(1, 3, 12)
    rep = compare_surrogates(X, y, np.zeros(12), np.ones(12), seed=0, restarts=2)
    assert rep.errors.loc["quadratic", "test rmse"] < 1e-3
    assert not rep.network_trusted
    # On the smooth 2-D function with enough data the network is trusted (its test error is
    # below 1 % of the responses' spread, whether or not the GP does better still).
    X2 = sample(60, 8)
    rep2 = compare_surrogates(X2, smooth(X2), LO, HI, hidden=8, reg=1e-5, restarts=3)
    assert rep2.errors.loc["network", "test nrmse [-]"] < 0.01
    assert rep2.network_trusted, rep2.errors


def test_trust_rule_relative_and_negligible():
    """assess_surrogates on fixed predictions: 1.5x the best cross-check's error and NRMSE 0.15:
    trusted; 3x: not; 3x but NRMSE 0.005: trusted (negligible); NRMSE 0.5: never."""
    from pipeline.surrogate import assess_surrogates

    class Fixed:
        def __init__(self, err):
            self.err = err

        def predict(self, X):
            return np.asarray(X, float)[:, 0] + self.err * np.where(np.arange(len(X)) % 2, 1.0, -1.0)

    X = np.linspace(0.0, 1.0, 40)[:, None]
    y = X[:, 0]
    sd = float(np.std(y[20:]))
    tr, te = np.arange(20), np.arange(20, 40)

    def trusted(net, best):
        models = {"network": Fixed(net * sd), "quadratic": Fixed(best * sd), "gp": Fixed(10 * best * sd)}
        return assess_surrogates(models, X, y, tr, te).network_trusted

    assert trusted(0.15, 0.1) and not trusted(0.3, 0.1)
    assert trusted(0.005, 0.001) and not trusted(0.02, 0.005)
    assert not trusted(0.5, 0.4)


def test_gp_ard_finds_the_irrelevant_input():
    # y depends on x0 only: the ARD length scale of x1 must come out much longer than x0's.
    X = sample(30, 11)
    y = np.sin(2.0 * X[:, 0])
    gp = GaussianProcess(ard=True, seed=0).fit(X, y, LO, HI)
    ls = np.exp(gp.theta_[:2])
    assert ls[1] > 5 * ls[0], ls
