"""The overridden pykoopman pins resolve to a stack on which pykoopman really imports and fits."""

import numpy as np


def test_pykoopman_imports_and_fits_on_current_stack():
    import pykoopman as pk
    import sklearn

    assert int(np.__version__.split(".")[0]) >= 2
    assert tuple(int(p) for p in sklearn.__version__.split(".")[:2]) >= (1, 5)
    rng = np.random.default_rng(0)
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    X = [rng.normal(size=2)]
    for _ in range(50):
        X.append(A @ X[-1])
    X = np.array(X)
    model = pk.Koopman(observables=pk.observables.Identity(), regressor=pk.regression.EDMD())
    model.fit(X)
    assert np.allclose(np.sort(np.abs(np.linalg.eigvals(model.A))), np.sort(np.abs(np.linalg.eigvals(A))), atol=1e-6)
