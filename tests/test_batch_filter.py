"""The batched engine's arithmetic (recorders.batch: ``_BatchFilter``, ``_Measure``).

Independent references: the single engine (:func:`recorders.mission.run_mission`, within the
round-off bound of tests/test_batch.py), each mission's own :class:`BilinearField` (bit for
bit) and scipy's ``RegularGridInterpolator`` (to round-off), and the dense form of the time
update against its ``B = [0; I]`` block form (bit for bit: the dense product's other entries
are sums of exact zeros). Also: a mission's numbers do not depend on its batch partners —
whether they all share its covariance side or not — and the results are read-only.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

import recorders.batch as batch_module
from pursuit_replay.errors import PursuitError
from recorders.batch import _BatchFilter, _Measure, run_batch
from recorders.controllers import design_controller
from recorders.mission import run_mission
from recorders.scenarios import BilinearField
from recorders.vehicles import VehicleModel

from test_batch import FIELDS, SEEDS, _close, _design, _roundoff, _single, _spec, _specs
from test_batch import sc  # noqa: F401 - the module's scenario fixture
from test_mission import ALPHA, BETA, R_PHI

#: a vehicle that is not an integrator: position and a damped velocity (B is not [0; I])
SECOND_ORDER = VehicleModel(A=[[1.0, 0.5], [0.0, 0.8]], B=[[0.2], [1.0]], C=[[1.0, 0.0]])


# ---------------------------------------------------------------------------------------------
# the bilinear measurement, batched


def _fields(rng, n_missions, T=7, ny=5, nx=6):
    x = np.linspace(-1.0, 4.0, nx)
    y = np.sort(rng.uniform(-2.0, 2.0, ny))  # an irregular grid along y
    y[0], y[-1] = -2.0, 2.0
    return x, y, [BilinearField(x, y, rng.normal(size=(T, ny, nx))) for _ in range(n_missions)]


def test_bilinear_gather_is_each_mission_s_field_bit_for_bit_and_scipy_s():
    rng = np.random.default_rng(4)
    x, y, fields = _fields(rng, 5)
    ref = [BilinearField(x, y, f.phi) for f in fields]  # per-mission references, own counters
    meas = _Measure(fields)
    assert meas.kind == "bilinear"
    T, N = fields[0].phi.shape[0], 3
    for t in range(T):
        # inside the grid, on grid lines and corners, and outside (clamped to the edge)
        pos = rng.uniform([-1.5, -2.5], [4.5, 2.5], size=(5, N, 2))
        pos[0, 0] = (x[2], y[1])
        pos[1, 1] = (x[-1], y[-1])
        pos[2, 2] = (x[0], y[0])
        got = meas(t, pos)
        for b, f in enumerate(ref):
            np.testing.assert_array_equal(got[b], f(t, pos[b]))
            rgi = RegularGridInterpolator((y, x), f.phi[t], method="linear")
            clamped = np.stack([np.clip(pos[b, :, 1], y[0], y[-1]),
                                np.clip(pos[b, :, 0], x[0], x[-1])], axis=-1)
            np.testing.assert_allclose(got[b], rgi(clamped), rtol=1e-12, atol=1e-12)
    meas.finish()
    assert [f.n_clamped for f in fields] == [f.n_clamped for f in ref]
    assert sum(f.n_clamped for f in fields) > 0


def test_bilinear_gather_reads_each_mission_s_own_field_at_its_own_step():
    """A field that is its time index plus 10× its mission index: a corner from another
    mission or step would show."""
    x = np.linspace(0.0, 1.0, 4)
    y = np.linspace(0.0, 2.0, 3)
    T, B = 6, 4
    fields = [BilinearField(x, y, np.full((T, 3, 4), 0.0) + np.arange(T)[:, None, None] + 10 * b)
              for b in range(B)]
    meas = _Measure(fields)
    pos = np.random.default_rng(0).uniform([0, 0], [1, 2], size=(B, 5, 2))
    for t in range(T):
        np.testing.assert_allclose(meas(t, pos), t + 10.0 * np.arange(B)[:, None] + 0 * pos[..., 0],
                                   rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# the filter: structure detection, block form against the dense form and the single engine


def test_selector_input_detected_exactly(sc):
    d = _design(sc, "naive")
    n, big_n = d.system.n_states, d.system.n_sites
    assert _BatchFilter(d, sc.G, 3)._sel == n - big_n  # integrator vehicles: B = [0; I]
    d2 = design_controller("naive", model=sc.model, G=sc.G, r_phi=R_PHI, alpha=ALPHA,
                           beta=BETA, vehicles=SECOND_ORDER)
    assert _BatchFilter(d2, sc.G, 3)._sel is None


@pytest.mark.parametrize("name", ["all-or-none", "mixed-loss"])
def test_block_time_update_equals_the_dense_one_bit_for_bit(sc, monkeypatch, name):
    d = _design(sc, name)
    specs = _specs(sc, "IL", SEEDS)
    block = run_batch([sc] * 5, d, specs)
    init = _BatchFilter.__init__

    def dense_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self._sel = None  # the dense B (·) Bᵀ products

    monkeypatch.setattr(batch_module._BatchFilter, "__init__", dense_init)
    dense = run_batch([sc] * 5, d, specs)
    for a, b in zip(dense, block):
        for f in FIELDS:
            np.testing.assert_array_equal(b.__dict__[f], a.__dict__[f], err_msg=f)


@pytest.mark.parametrize("name, channel", [("naive", "IL"), ("all-or-none", "IL"),
                                           ("mixed-loss", "IL"), ("lower-bound", "PC")])
def test_second_order_vehicles_batched_equal_run_mission(sc, name, channel):
    """Vehicles that are not integrators (B ≠ [0; I]: the dense time update) — the batched
    numbers are the single engine's to the round-off bound, for every batch size."""
    d = design_controller(name, model=sc.model, local_model=sc.local_model, exact=sc.exact,
                          G=sc.G, r_phi=R_PHI, alpha=ALPHA, beta=BETA, vehicles=SECOND_ORDER)
    tol = _roundoff(d)
    assert tol < 1e-6
    specs = _specs(sc, channel, SEEDS)
    single = [_single(sc, d, sp) for sp in specs]
    by_size = [run_batch([sc] * 5, d, specs, batch_size=bs) for bs in (1, 3, 5)]
    for res in by_size:
        for a, b in zip(single, res):
            for f in FIELDS:
                _close(getattr(b, f), getattr(a, f), tol, f)
    for other in by_size[1:]:
        for a, b in zip(by_size[0], other):
            for f in FIELDS:
                np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)


@pytest.mark.parametrize("name", ["naive", "lower-bound"])
def test_a_mission_s_numbers_do_not_depend_on_its_partners_covariance_side(sc, name):
    """A lossless mission alone (the batch all on the shared covariance), among lossy
    partners (a mixed batch), and a lossy one alone (all on own covariances after its first
    loss) or among lossless ones: the same numbers, bit for bit."""
    d = _design(sc, name)
    pc = [_spec(sc, "PC", s) for s in (3, 17)]
    il = [_spec(sc, "IL", s) for s in (5, 99, 41)]
    alone_pc = run_batch([sc] * 2, d, pc)
    alone_il = run_batch([sc] * 3, d, il)
    mixed = run_batch([sc] * 5, d, [il[0], pc[0], il[1], pc[1], il[2]])
    pairs = [(alone_pc[0], mixed[1]), (alone_pc[1], mixed[3]),
             (alone_il[0], mixed[0]), (alone_il[1], mixed[2]), (alone_il[2], mixed[4])]
    assert not mixed[0].sensor_delivered.all() and mixed[1].sensor_delivered.all()
    for a, b in pairs:
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)
    for a, sp in zip(mixed, [il[0], pc[0], il[1], pc[1], il[2]]):  # and the single engine's
        ref = run_mission(sc, d, sp)
        for f in FIELDS:
            _close(getattr(a, f), getattr(ref, f), _roundoff(d), f)


def test_results_are_read_only_and_each_mission_s_own(sc):
    d = _design(sc, "naive")
    specs = _specs(sc, "IL", SEEDS[:3])
    res = run_batch([sc] * 3, d, specs)
    for r, sp in zip(res, specs):
        for f in FIELDS + ("sensor_delivered", "command_delivered", "truth_xy"):
            arr = getattr(r, f)
            assert not arr.flags.writeable
            with pytest.raises(ValueError):
                arr[...] = 0
        alone = run_batch([sc], d, [sp])[0]  # its rows of the batch's arrays: its own numbers
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(r, f), getattr(alone, f), err_msg=f)
    assert not np.array_equal(res[0].z_phi, res[1].z_phi)


def test_an_indefinite_innovation_covariance_is_named(sc):
    """The own-covariance update refuses an indefinite Σ (its Cholesky check), as the single
    filter's dposv does."""
    d = _design(sc, "naive")
    f = _BatchFilter(d, sc.G, 2)
    n, m, p = f.n, f.m, f.p
    P = np.stack([d.system.stationary_prior(), -1e3 * np.eye(n)])  # the second: indefinite
    rows = np.ones((2, m), dtype=bool)
    with pytest.raises(PursuitError, match="step 7: the innovation covariance Σ is not positive"):
        f._own_step(P, rows, np.zeros((2, m)), np.zeros((2, n + p)), 7)
    pred, v, P0 = f._own_step(P[:1], rows[:1], np.zeros((1, m)), np.zeros((1, n + p)), 7)
    # exactly symmetric: the time update does not re-symmetrise it
    np.testing.assert_array_equal(P0[0], P0[0].T)
    assert np.all(np.linalg.eigvalsh(P0[0]) > 0)
