"""fitting.fit_rows.push_rows: a free-space pair pushes only the controls it names."""

import numpy as np

from fitting.fit_rows import push_rows


def test_push_rows_keep_only_their_columns_and_cap_the_step() -> None:
    rng = np.random.default_rng(0)
    n_pose, n_w = 6, 52
    a = rng.normal(size=(5, n_pose + n_w))
    w = rng.uniform(size=n_w)
    r0 = np.array([1.0, -40.0, 2.0, 25.0, -0.5])
    b = -r0 + a[:, n_pose:] @ w
    rows = np.array([False, True, False, True, False])
    keep = np.array([n_pose + 3, n_pose + 7])
    a2, b2 = push_rows(a, b, r0, rows, keep, w, push_mm=1.5)
    # the other rows untouched, and the inputs too
    np.testing.assert_array_equal(a2[~rows], a[~rows])
    np.testing.assert_array_equal(b2[~rows], b[~rows])
    assert not np.shares_memory(a2, a)
    # pushed rows: only the kept columns, and a step of 1.5 mm towards the measured point
    others = np.ones(n_pose + n_w, bool)
    others[keep] = False
    assert not a2[rows][:, others].any()
    np.testing.assert_array_equal(a2[rows][:, keep], a[rows][:, keep])
    residual = a2[rows][:, n_pose:] @ w - b2[rows]  # the row's residual at the current weights
    np.testing.assert_allclose(residual, [-1.5, 1.5])
