"""The batched mission engine and recorder (recorders.batch, recorders.batch_recorder).

The reference is today's one-at-a-time engine, :func:`recorders.mission.run_mission`, and its
:class:`~recorders.recorder.MissionRecorder` logs: a batched mission must give the same numbers
— bit for bit and the same log bytes with ``exact=True`` (the single engine's operations), to
round-off with the default batched arithmetic (a bound from the innovation covariance's
condition number) — and, either way, the same numbers and log bytes whatever the batch size. Closed forms: the shared covariance of a
lossless batch converges to the filter DARE solution (scipy, on the design's matrices), and the
delivered fractions of a batch's channels match β_j, α_j within binomial bounds.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from pursuit_replay import schema
from pursuit_replay.errors import PursuitError
from pursuit_replay.replay import open_log
from recorders.batch import (
    BatchMission,
    batch_size_for,
    record_batch,
    run_batch,
)
from recorders.batch import _Measure
from recorders.controllers import design_controller
from recorders.mission import (
    MissionSpec,
    Scenario,
    mission_attachments,
    mission_config,
    run_mission,
)
from recorders.recorder import MissionRecorder, npz_bytes
from recorders.scenarios import BilinearField
from recorders.threads import single_threaded_blas
from recorders.vehicles import integrator_vehicle

from test_mission import ALPHA, BETA, N, R_PHI, T, _models, _scenario

PAIRS = [
    ("non-reacting", "NC"), ("loners", "NC"), ("naive", "IL"), ("all-or-none", "IL"),
    ("mixed-loss", "IL"), ("lower-bound", "PC"), ("exact", "PC"),
    ("naive", "GE"), ("naive", "TL"), ("lower-bound", "IL"), ("all-or-none", "GE"),
]
#: controllers whose filter never shares a covariance (Garone prior: P depends on u)
OWN = {"all-or-none", "mixed-loss"}
SEEDS = [3, 17, 5, 99, 41]
FIELDS = ("p_tilde_hat", "p_tilde_std", "q_tilde", "vehicle_xy", "z_phi", "z_q",
          "u_commanded", "u_applied")


def _roundoff(design):
    """Relative bound on the batched arithmetic's difference from the single engine's.

    Both evaluate one Kalman step with backward-stable products and solves whose sums are
    grouped differently (stacked products, ``(M Σ⁻¹) ε`` for ``M (Σ⁻¹ ε)``, an explicit
    ``Σ⁻¹``): relative error ≤ c·n·κ(Σ)·ε per step (n states, Σ the innovation covariance of
    the design's stationary prior, κ its 2-norm condition number, ε the machine epsilon),
    carried over the T steps by a stable closed loop, so T·n·κ·ε with c = 1.
    """
    s = design.system
    p0 = s.stationary_prior()
    kappa = float(np.linalg.cond(s.H @ p0 @ s.H.T + s.R))
    return T * s.n_states * kappa * np.finfo(float).eps


def _close(got, want, tol, msg=""):
    """``got`` equals ``want`` to relative ``tol`` of the field's scale."""
    scale = float(np.max(np.abs(want))) if want.size else 0.0
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol * scale, err_msg=msg)


@pytest.fixture(scope="module")
def sc():
    coupled, _, _ = _models()
    base = _scenario()
    qw = coupled.K @ coupled.Re @ coupled.K.T
    return Scenario(**{**base.__dict__, "exact": (coupled.A, coupled.C, 0.5 * (qw + qw.T))})


def _design(sc, name):
    return design_controller(name, model=sc.model, local_model=sc.local_model, exact=sc.exact,
                             G=sc.G, r_phi=R_PHI, alpha=ALPHA, beta=BETA)


#: mean burst length of the Gilbert–Elliott channel in these tests (steps)
BURST = 3.0


def _spec(sc, channel, seed, **extra):
    return MissionSpec.for_scenario(sc, channel=channel, alpha=ALPHA, beta=BETA, r_phi=R_PHI,
                                    seed=seed, burst_length=BURST if channel == "GE" else None,
                                    **extra)


def _specs(sc, channel, seeds, **extra):
    return [_spec(sc, channel, s, **extra) for s in seeds]


_single = single_threaded_blas(run_mission)  # as sweep workers run it (one BLAS thread)


@pytest.mark.parametrize("name, channel", PAIRS)
def test_batch_equals_run_mission_for_every_controller_and_channel(sc, name, channel):
    d = _design(sc, name)
    tol = _roundoff(d)
    assert tol < 1e-6  # a meaningful bound: far below any modelling difference
    single = [_single(sc, d, _spec(sc, channel, s)) for s in SEEDS]
    runs = {
        (share, exact): run_batch([sc] * 5, d, _specs(sc, channel, SEEDS), batch_size=3,
                                  share_covariance=share, exact=exact)
        for share in (True, False) for exact in (True, False)
    }
    for i, a in enumerate(single):
        for (share, exact), res in runs.items():
            b = res[i]
            assert b.config == a.config
            for f in ("p_tilde", "sensor_delivered", "command_delivered"):
                np.testing.assert_array_equal(getattr(b, f), getattr(a, f))
            for f in FIELDS:
                if exact:  # the single engine's operations: its numbers, bit for bit
                    np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)
                else:  # the batched arithmetic: round-off
                    _close(getattr(b, f), getattr(a, f), tol, f"{f} share={share}")
            assert b.estimation_rms == pytest.approx(a.estimation_rms, rel=tol)


@pytest.mark.parametrize("name, channel", [("lower-bound", "PC"), ("naive", "GE"),
                                           ("mixed-loss", "IL")])
def test_results_do_not_depend_on_batch_size(sc, name, channel):
    d = _design(sc, name)
    seeds = list(range(13))  # batches of 1, 5 and 13: stacked products of odd row counts
    for share, sizes in ((True, (1, 5, 13)), (False, (1, 4, 13))):
        runs = [run_batch([sc] * 13, d, _specs(sc, channel, seeds), batch_size=bs,
                          share_covariance=share) for bs in sizes]
        for other in runs[1:]:
            for a, b in zip(runs[0], other):
                for f in FIELDS:
                    np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)


def _single_log(path, sc, d, spec, att, extra_config=None, **recorder):
    cfg = mission_config(sc, d, spec)
    cfg.update(extra_config or {})
    with MissionRecorder(path, cfg, attachments=att, field_topic=True, **recorder) as rec:
        _single(sc, d, spec, rec, record_field=True)


def _chunk_sizes(path):
    """The uncompressed sizes of a log's chunks and the steps each holds (mcap's reader)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return [(ci.uncompressed_size, ci.message_start_time, ci.message_end_time)
            for ci in summary.chunk_indexes]


def _att(sc, d, spec):
    arrays = mission_attachments(sc, d, spec)[schema.MODEL_ATTACHMENT]
    return {schema.MODEL_ATTACHMENT: npz_bytes(schema.MODEL_ATTACHMENT, arrays)}


@pytest.mark.parametrize("name, channel", [("naive", "IL"), ("mixed-loss", "IL"),
                                           ("lower-bound", "PC"), ("loners", "NC")])
def test_logs_are_the_single_mission_s_and_byte_identical_across_batch_sizes(
    sc, tmp_path, name, channel
):
    d = _design(sc, name)
    seeds = [3, 17, 5]
    att = _att(sc, d, _spec(sc, channel, seeds[0]))
    for s in seeds:
        _single_log(tmp_path / f"single-{s}.mcap", sc, d, _spec(sc, channel, s), att)
    modes = {"exact": dict(exact=True), "exact-own": dict(exact=True, share_covariance=False),
             "fast": {}}
    for bs in (1, 3, 8):
        for mode, kw in modes.items():
            ms = [BatchMission(sc, _spec(sc, channel, s), tmp_path / f"b{bs}-{mode}-{s}.mcap")
                  for s in seeds]
            out = record_batch(ms, d, attachments=att, batch_size=bs, record_field=True, **kw)
            assert [o.status for o in out] == ["complete"] * 3
    tol = _roundoff(d)
    for s in seeds:
        single = (tmp_path / f"single-{s}.mcap").read_bytes()
        fast = (tmp_path / f"b1-fast-{s}.mcap").read_bytes()
        for bs in (1, 3, 8):  # byte-identical whatever the batch size
            assert (tmp_path / f"b{bs}-exact-{s}.mcap").read_bytes() == single
            assert (tmp_path / f"b{bs}-exact-own-{s}.mcap").read_bytes() == single
            assert (tmp_path / f"b{bs}-fast-{s}.mcap").read_bytes() == fast
        # the batched arithmetic: configuration, attachment, status equal; messages to round-off
        a = open_log(tmp_path / f"single-{s}.mcap")
        b = open_log(tmp_path / f"b3-fast-{s}.mcap")
        assert b.config == a.config and b.status == a.status == "complete"
        assert b.steps_recorded == a.steps_recorded == T
        assert sorted(b.model) == sorted(a.model)
        for k in a.model:
            np.testing.assert_array_equal(b.model[k], a.model[k])
        for topic in schema.REQUIRED_TOPICS + schema.OPTIONAL_TOPICS:
            for f in schema.TOPICS[topic].field_names:
                x, y = a[topic][f].values, b[topic][f].values
                if x.dtype == bool or topic.startswith("/frontal_points/"
                                                     ) and topic != "/frontal_points/estimate":
                    np.testing.assert_array_equal(y, x, err_msg=f"{topic} {f}")
                else:
                    _close(y, x, tol, f"{topic} {f}")


def _mixed(sc):
    """Missions of several designs sharing the vehicles, in runs and interleaved: (design,
    spec) per mission. Naïve at two noise levels, Lower Bound, Loners."""
    from recorders.controllers import design_controller as dc

    def design(name, r):
        return dc(name, model=sc.model, local_model=sc.local_model, exact=sc.exact, G=sc.G,
                  r_phi=r, alpha=ALPHA, beta=BETA)

    plan = [("naive", "IL", R_PHI), ("naive", "IL", 3 * R_PHI), ("lower-bound", "PC", R_PHI),
            ("loners", "NC", R_PHI)]
    designs = {(n, r): design(n, r) for n, _, r in plan}
    out = []
    for j, (n, ch, r) in enumerate(plan * 2):  # each design twice, in two runs
        for s in (SEEDS[j % 5], SEEDS[(j + 2) % 5]):
            spec = MissionSpec.for_scenario(sc, channel=ch, alpha=ALPHA, beta=BETA, r_phi=r,
                                            seed=s)
            out.append((designs[(n, r)], spec))
    return out


@pytest.mark.parametrize("exact", [False, True])
def test_a_batch_of_several_designs_gives_each_mission_its_own_design_s_numbers(sc, exact):
    """A mission's numbers do not depend on the other designs flown with it: each equals the
    same mission in a batch of its design alone, bit for bit (either arithmetic)."""
    mixed = _mixed(sc)
    together = run_batch([sc] * len(mixed), [d for d, _ in mixed], [p for _, p in mixed],
                         batch_size=5, exact=exact)
    for (d, spec), got in zip(mixed, together):
        (alone,) = run_batch([sc], d, [spec], exact=exact)
        assert got.config == alone.config
        for f in FIELDS + ("sensor_delivered", "command_delivered"):
            np.testing.assert_array_equal(getattr(got, f), getattr(alone, f), err_msg=f)


def test_a_batch_of_several_designs_writes_each_design_s_log_bytes(sc, tmp_path):
    mixed = _mixed(sc)
    atts = [_att(sc, d, spec) for d, spec in mixed]
    ms = [BatchMission(sc, spec, tmp_path / f"mixed-{i}.mcap") for i, (_, spec) in enumerate(mixed)]
    out = record_batch(ms, [d for d, _ in mixed], attachments=atts, batch_size=6, flush_every=2)
    assert [o.status for o in out] == ["complete"] * len(mixed)
    for i, ((d, spec), att) in enumerate(zip(mixed, atts)):
        (o,) = record_batch([BatchMission(sc, spec, tmp_path / f"alone-{i}.mcap")], d,
                            attachments=att, flush_every=2)
        assert o.status == "complete"
        assert (tmp_path / f"mixed-{i}.mcap").read_bytes() == (tmp_path / f"alone-{i}.mcap"
                                                              ).read_bytes()


def test_designs_for_other_vehicles_are_not_flown_together(sc):
    from pursuit_replay.errors import DesignError
    from recorders.controllers import design_controller as dc

    a = _design(sc, "naive")
    b = dc("naive", model=sc.model, G=sc.G, r_phi=R_PHI, alpha=ALPHA, beta=BETA,
           vehicles=integrator_vehicle(umax=0.05))
    specs = _specs(sc, "IL", SEEDS[:2])
    with pytest.raises(DesignError, match="drive different vehicles"):
        run_batch([sc, sc], [a, b], specs)
    with pytest.raises(PursuitError, match="2 missions but 1 designs"):
        run_batch([sc, sc], [a], specs)
    with pytest.raises(PursuitError, match="must be a ControllerDesign"):
        run_batch([sc, sc], [a, "naive"], specs)


@pytest.mark.parametrize("name, channel", [("naive", "IL"), ("lower-bound", "PC")])
def test_two_steps_a_chunk_are_the_single_mission_s_bytes(sc, tmp_path, name, channel):
    """``flush_every=2``: the batch's column-wise framing holds the first step of a pair and
    writes both in one chunk: the bytes of MissionRecorder(flush_every=2), for a chunk size
    that takes every pair, one that takes some pairs but not others (the batch falls back to
    the writers' own path mid-pair and comes back), and one below a step (no fast path)."""
    from recorders.recorder import DEFAULT_CHUNK_SIZE

    d = _design(sc, name)
    seeds = [3, 17, 5]
    att = _att(sc, d, _spec(sc, channel, seeds[0]))
    probe = tmp_path / "probe.mcap"
    _single_log(probe, sc, d, _spec(sc, channel, seeds[0]), att)
    step_bytes = sorted(u for u, _, _ in _chunk_sizes(probe))
    assert len(step_bytes) == T
    median = step_bytes[T // 2]
    # two steps of median size: about half of the pairs fit, the others do not
    sizes = {"all": DEFAULT_CHUNK_SIZE, "some": 2 * median, "none": step_bytes[0] // 2}
    for label, cs in sizes.items():
        for s in seeds:
            _single_log(tmp_path / f"single-{label}-{s}.mcap", sc, d, _spec(sc, channel, s), att,
                        flush_every=2, chunk_size=cs)
        for bs in (1, 3):
            ms = [BatchMission(sc, _spec(sc, channel, s), tmp_path / f"b{bs}-{label}-{s}.mcap")
                  for s in seeds]
            out = record_batch(ms, d, attachments=att, batch_size=bs, record_field=True,
                               exact=True, flush_every=2, chunk_size=cs)
            assert [o.status for o in out] == ["complete"] * 3
        for s in seeds:
            single = (tmp_path / f"single-{label}-{s}.mcap").read_bytes()
            for bs in (1, 3):
                assert (tmp_path / f"b{bs}-{label}-{s}.mcap").read_bytes() == single, (label, s, bs)
    # the layouts are what the sizes say: pairs; pairs and single steps; split steps
    two = [(t1 > t0) for _, t0, t1 in _chunk_sizes(tmp_path / f"b3-all-{seeds[0]}.mcap")]
    assert len(two) == T // 2 and all(two)
    some = _chunk_sizes(tmp_path / f"b3-some-{seeds[0]}.mcap")
    assert T // 2 < len(some) < T
    assert any(t1 > t0 for _, t0, t1 in some) and any(t1 == t0 for _, t0, t1 in some)
    assert len(_chunk_sizes(tmp_path / f"b3-none-{seeds[0]}.mcap")) > T


@pytest.mark.parametrize("flush_every", [1, 2])
def test_a_batch_of_scenarios_with_their_own_reference_writes_each_one_s_bytes(
    sc, tmp_path, flush_every
):
    """Missions sharing G but not the reference points or the level fly in one batch; each log
    carries its own reference topic: the bytes of its single-mission log."""
    from recorders.scenarios import ChainedMassField

    shifted_p_bar = sc.p_bar + np.array([0.25, -0.5])
    other = Scenario(**{**sc.__dict__, "p_bar": shifted_p_bar, "level": sc.level + 1.5,
                        "instance": sc.instance + 1,
                        "measure": ChainedMassField(sc.level + 1.5, np.broadcast_to(sc.G, (T, N)),
                                                    shifted_p_bar, sc.g_n, sc.truth_p_tilde)})
    d = _design(sc, "naive")
    scs = [sc, other, sc, other]
    specs = [_spec(s, "IL", seed) for s, seed in zip(scs, [3, 4, 5, 6])]
    att = _att(sc, d, specs[0])
    for i, (s, spec) in enumerate(zip(scs, specs)):
        _single_log(tmp_path / f"single-{i}.mcap", s, d, spec, att, flush_every=flush_every)
    ms = [BatchMission(s, spec, tmp_path / f"batch-{i}.mcap")
          for i, (s, spec) in enumerate(zip(scs, specs))]
    out = record_batch(ms, d, attachments=att, exact=True, record_field=True,
                       flush_every=flush_every)
    assert [o.status for o in out] == ["complete"] * 4
    for i in range(4):
        assert (tmp_path / f"batch-{i}.mcap").read_bytes() == \
            (tmp_path / f"single-{i}.mcap").read_bytes(), i
    ref = open_log(tmp_path / "batch-1.mcap")["/frontal_points/reference"]
    np.testing.assert_array_equal(ref["p_bar_x"].values, shifted_p_bar[..., 0])
    np.testing.assert_array_equal(ref["level"].values, np.full((T, N), sc.level + 1.5))


def test_shared_covariance_converges_to_the_filter_dare(sc):
    """Lossless missions share P(t); its p̃ variance tends to the DARE's (scipy, independent),
    as does each mission's own covariance in the batched update (``share_covariance=False``)."""
    d = _design(sc, "lower-bound")
    res = run_batch([sc] * 3, d, _specs(sc, "PC", [1, 2, 3]))
    own = run_batch([sc] * 3, d, _specs(sc, "PC", [1, 2, 3]), share_covariance=False)
    sysm = d.system
    # the runtime uses G[t]; this scenario's G is constant, so the DARE at that G is the limit
    s2 = sysm.with_gradient(sc.G[0])
    P = solve_discrete_are(s2.A.T, s2.H.T, s2.Q, s2.R, s=s2.S)
    Sig = s2.H @ P @ s2.H.T + s2.R
    Y = s2.Cy @ P @ s2.H.T + s2.Sv
    var = np.diag(s2.Cy @ P @ s2.Cy.T + s2.Rv - Y @ np.linalg.solve(Sig, Y.T))
    for r in res:  # the filter starts at the stationary prior; after T = 60 steps, converged
        np.testing.assert_allclose(r.p_tilde_std[-1], np.sqrt(var), rtol=1e-8)
        np.testing.assert_array_equal(r.p_tilde_std, res[0].p_tilde_std)  # one shared P(t)
    for r in own:
        np.testing.assert_allclose(r.p_tilde_std[-1], np.sqrt(var), rtol=1e-8)


def test_delivered_fractions_match_alpha_and_beta(sc):
    d = _design(sc, "naive")
    n_miss = 40
    res = run_batch([sc] * n_miss, d, _specs(sc, "IL", range(n_miss)))
    trials = n_miss * T
    for key, p in (("sensor_delivered", BETA), ("command_delivered", ALPHA)):
        rate = np.mean([getattr(r, key) for r in res], axis=(0, 1))
        sd = np.sqrt(np.asarray(p) * (1 - np.asarray(p)) / trials)
        assert np.all(np.abs(rate - p) < 4.5 * sd), (key, rate, p)


def test_bilinear_measurement_batched_equals_the_field(sc):
    rng = np.random.default_rng(5)
    x, y = np.linspace(-1, 4, 9), np.linspace(-3, 3, 7)
    fields = [BilinearField(x, y, rng.normal(size=(T, 7, 9))) for _ in range(4)]
    singles = [BilinearField(f.x, f.y, f.phi) for f in fields]
    m = _Measure(fields)
    assert m.kind == "bilinear"
    for t in (0, 7, T - 1):
        pos = rng.uniform(-2, 5, size=(4, N, 2))  # some off the grid: clamped
        got = m(t, pos)
        for b in range(4):
            np.testing.assert_array_equal(got[b], singles[b](t, pos[b]))
    m.finish()
    assert [f.n_clamped for f in fields] == [f.n_clamped for f in singles]
    assert sum(f.n_clamped for f in fields) > 0


@pytest.mark.parametrize("flush_every, fail_at", [(1, 10), (2, 10), (2, 11)])
def test_a_failing_mission_fails_alone(sc, tmp_path, flush_every, fail_at):
    # with two steps a chunk and an odd failing step, the last step recorded is the first of a
    # pair: the closed log still holds it
    d = _design(sc, "naive")

    def broken(t, pos):
        if t == fail_at:
            raise ValueError(f"sensor fault at step {fail_at}")
        return sc.measure(t, pos)

    bad = Scenario(**{**sc.__dict__, "measure": broken, "instance": 8})
    ms = [BatchMission(s, _spec(sc, "IL", seed), tmp_path / f"m{i}.mcap")
          for i, (s, seed) in enumerate([(sc, 1), (bad, 2), (sc, 3)])]
    out = record_batch(ms, d, batch_size=3, exact=True, flush_every=flush_every,
                       record_field=True)
    assert [o.status for o in out] == ["complete", "failed", "complete"]
    assert f"sensor fault at step {fail_at}" in out[1].error
    log = open_log(tmp_path / "m1.mcap")
    assert log.status == "failed" and "sensor fault" in log.error
    assert log.steps_recorded == fail_at and not log.truncated
    assert set(log.message_counts.values()) == {fail_at}
    _single_log(tmp_path / "bad.mcap", sc, d, _spec(sc, "IL", 2), None, flush_every=flush_every)
    whole = open_log(tmp_path / "bad.mcap")  # the same mission, not failing: the same steps
    np.testing.assert_array_equal(log["/vehicles/measurement"]["z_phi"].values,
                                  whole["/vehicles/measurement"]["z_phi"].values[:fail_at])
    for i, seed in ((0, 1), (2, 3)):
        _single_log(tmp_path / f"s{i}.mcap", sc, d, _spec(sc, "IL", seed), None,
                    flush_every=flush_every)
        assert (tmp_path / f"m{i}.mcap").read_bytes() == (tmp_path / f"s{i}.mcap").read_bytes()


def test_batch_size_and_memory_budget():
    assert batch_size_for(10, n_steps=176, n_sites=8, n_states=24, batch_size=3) == 3
    assert batch_size_for(2, n_steps=176, n_sites=8, n_states=24, batch_size=64) == 2
    from recorders.batch import mission_bytes

    per = mission_bytes(176, 8, 24, own_covariance=True)
    size = batch_size_for(1000, n_steps=176, n_sites=8, n_states=24, memory_bytes=10 * per)
    assert size == 10 and size * per <= 10 * per
    with pytest.raises(PursuitError, match="batch_size"):
        batch_size_for(3, n_steps=1, n_sites=1, n_states=1, batch_size=0)


def test_bad_inputs_are_named(sc):
    d = _design(sc, "naive")
    with pytest.raises(PursuitError, match="2 scenarios but 1 mission specs"):
        run_batch([sc, sc], d, _specs(sc, "IL", [1]))
    with pytest.raises(PursuitError, match="MissionSpec"):
        run_batch([sc], d, [{"channel": "IL", "seed": 1}])
    with pytest.raises(PursuitError, match="ControllerDesign"):
        run_batch([sc], "naive", _specs(sc, "IL", [1]))
    with pytest.raises(PursuitError, match="r_phi_multipliers"):  # 3 for a fleet of 4
        run_batch([sc], d, _specs(sc, "IL", [1], r_phi_multipliers=[1.0, 2.0, 3.0]))


_CHILD = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, sys.argv[2])
    import numpy as np
    from test_batch_child import build
    from recorders.batch import BatchMission, record_batch
    from recorders import batch_recorder
    sc, d, spec = build()
    step = batch_recorder.BatchRecorder.step
    def slow_step(self, t, **cols):
        print("start", t, flush=True)
        step(self, t, **cols)
        print("done", t, flush=True)
        time.sleep(0.002)
    batch_recorder.BatchRecorder.step = slow_step
    ms = [BatchMission(sc, spec(s), f"{sys.argv[1]}/m{s}.mcap") for s in range(6)]
    record_batch(ms, d, batch_size=6, flush_every=int(sys.argv[3]))
    """
)
_CHILD_SUPPORT = textwrap.dedent(
    """
    import sys
    from test_mission import _scenario, ALPHA, BETA, R_PHI
    from recorders.controllers import design_controller
    from recorders.mission import MissionSpec
    def build():
        sc = _scenario()
        d = design_controller("naive", model=sc.model, local_model=sc.local_model, G=sc.G,
                              r_phi=R_PHI, alpha=ALPHA, beta=BETA)
        return sc, d, lambda seed: MissionSpec.for_scenario(
            sc, channel="IL", alpha=ALPHA, beta=BETA, r_phi=R_PHI, seed=seed)
    """
)


@pytest.mark.parametrize("flush_every", [1, 2])
def test_sigkill_mid_batch_loses_at_most_the_step_in_progress_in_every_log(tmp_path, flush_every):
    """A child records a batch of 6 missions and is SIGKILLed inside the recording of step 40.

    Every log of the batch must read back as truncated with whole steps 0..k−1,
    t_done + 1 ≤ k ≤ t_start + 1: at most the step in progress is lost, in each log; with two
    steps a chunk, t_done ≤ k: at most the last two steps (the held first step of a pair and
    the step in progress).
    """
    from pursuit_replay.replay import TruncatedLogWarning

    (tmp_path / "test_batch_child.py").write_text(_CHILD_SUPPORT)
    tests_dir = os.path.dirname(__file__)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), tests_dir, *sys.path]))
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(tmp_path), str(tmp_path),
                              str(flush_every)],
                             stdout=subprocess.PIPE, text=True, env=env)
    lines = []
    assert child.stdout is not None
    for line in child.stdout:
        lines.append(line.split())
        if line.startswith("start") and int(line.split()[1]) >= 40:
            break
    child.send_signal(signal.SIGKILL)
    rest, _ = child.communicate(timeout=30)
    lines += [ln.split() for ln in rest.splitlines()]
    assert child.returncode == -signal.SIGKILL
    t_start = max(int(t) for kind, t in lines if kind == "start")
    t_done = max(int(t) for kind, t in lines if kind == "done")
    assert 39 <= t_done < T - 1
    for s in range(6):
        with pytest.warns(TruncatedLogWarning):
            log = open_log(tmp_path / f"m{s}.mcap")
        assert log.truncated and log.status == "incomplete"
        counts = set(log.message_counts.values())
        assert len(counts) == 1, "every recovered step is whole"
        k = counts.pop()
        assert t_done + 2 - flush_every <= k <= t_start + 1
        if flush_every == 2:
            assert k % 2 == 0  # whole pairs only


# ---------------------------------------------------------------------------------------------
# a heterogeneous fleet, the log's time origin


@pytest.mark.parametrize("name, channel", [("naive", "IL"), ("lower-bound", "PC")])
def test_heterogeneous_fleet_batched_equals_run_mission(sc, tmp_path, name, channel):
    """Per-vehicle Rφ (r_phi_multipliers): the sensors draw with variance r_phi·m_j, as
    run_mission; the batched numbers are its numbers and the logs its bytes."""
    d = _design(sc, name)
    m = (0.5, 1.0, 2.0, 4.0)
    seeds = [2, 9, 4]
    specs = _specs(sc, channel, seeds, r_phi_multipliers=m)
    single = [_single(sc, d, sp) for sp in specs]
    own = run_batch([sc] * 3, d, specs, batch_size=2, share_covariance=False, exact=True)
    plain = run_batch([sc] * 3, d, _specs(sc, channel, seeds), share_covariance=False,
                      exact=True)
    for a, b, c in zip(single, own, plain):
        assert b.config == a.config
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)
        # the sensor noise is scaled per vehicle: at step 0 both fleets sit at the same
        # positions (q̃ = 0) and draw the same standard normals, so the noise of vehicle j is
        # the plain fleet's times sqrt(m_j) exactly
        phi0 = sc.measure(0, b.vehicle_xy[0]) - sc.level
        np.testing.assert_array_equal(b.vehicle_xy[0], c.vehicle_xy[0])
        np.testing.assert_allclose((b.z_phi[0] - phi0) / (c.z_phi[0] - phi0), np.sqrt(m),
                                   rtol=1e-12)
    att = _att(sc, d, specs[0])
    for sp, i in zip(specs, range(3)):
        _single_log(tmp_path / f"single-{i}.mcap", sc, d, sp, att)
    out = record_batch([BatchMission(sc, sp, tmp_path / f"b-{i}.mcap")
                        for i, sp in enumerate(specs)], d, attachments=att, record_field=True,
                       batch_size=3, share_covariance=False, exact=True)
    assert [o.status for o in out] == ["complete"] * 3
    for i in range(3):
        assert (tmp_path / f"b-{i}.mcap").read_bytes() == (tmp_path / f"single-{i}.mcap").read_bytes()


def test_v2_log_times_start_at_start_time(sc, tmp_path):
    """A configuration with a time origin (schema version 2): the batched logs' MCAP log times
    are start_time + step·dt_s·time_unit_s (calendar arithmetic of datetime, read back with
    mcap's own reader), and the bytes are MissionRecorder's."""
    from datetime import datetime, timedelta, timezone

    from mcap.reader import make_reader

    d = _design(sc, "naive")
    origin = {"start_time": "2014-06-01T04:30:00Z", "time_unit_s": 3600.0}
    specs = _specs(sc, "IL", [1, 2])
    cfgs = [{**mission_config(sc, d, sp), **origin} for sp in specs]
    out = record_batch([BatchMission(sc, sp, tmp_path / f"b{i}.mcap", cfg)
                        for i, (sp, cfg) in enumerate(zip(specs, cfgs))], d, batch_size=2,
                       record_field=True, exact=True)
    assert [o.status for o in out] == ["complete"] * 2
    epoch = datetime(1970, 1, 1, tzinfo=timezone.utc)
    start = datetime(2014, 6, 1, 4, 30, tzinfo=timezone.utc)
    want = [(start + timedelta(hours=sc.dt_s * k) - epoch) // timedelta(microseconds=1) * 1000
            for k in range(T)]
    for i, sp in enumerate(specs):
        with open(tmp_path / f"b{i}.mcap", "rb") as f:
            got = sorted({m.log_time for _, _, m in make_reader(f).iter_messages()})
        assert got == want
        _single_log(tmp_path / f"s{i}.mcap", sc, d, sp, None, extra_config=origin)
        assert (tmp_path / f"b{i}.mcap").read_bytes() == (tmp_path / f"s{i}.mcap").read_bytes()
        log = open_log(tmp_path / f"b{i}.mcap")
        assert log.schema_version == "2" and log.config["start_time"] == origin["start_time"]


# ---------------------------------------------------------------------------------------------
# the campaign: sweeps and records fly through the batched engine

CAMPAIGN_RECIPE = """
name = "chained-mass"
seed = 7
n_sites = 8
controllers = ["loners", "naive", "all-or-none"]
record_field = false
start_time = 2014-06-01T00:00:00Z
[dataset]
source = "chained-mass"
members = 28
steps = 176
seed = 0
[split]
identification = 25
simulation = 3
[noise]
r_phi = [0.1, 1.0]
"""
N_CAMPAIGN = 2 * 3 * 3


def _logs(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*.mcap"))}


def _stats(folder):
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*.mcap"))}


@pytest.fixture(scope="module")
def campaign_ref(tmp_path_factory):
    """A tiny recipe, its own scenario cache, the one-at-a-time logs (``single``: every task
    recorded by Campaign.record, run_mission + MissionRecorder) and the batched reference
    (Campaign.run_tasks, batches of one), one BLAS thread as a worker."""
    from recorders import recipes
    from recorders.campaign import Campaign

    root = tmp_path_factory.mktemp("campaign")
    path = root / "tiny.toml"
    path.write_text(CAMPAIGN_RECIPE)
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setenv("PURSUIT_REPLAY_CACHE", str(root / "cache"))  # inherited by workers
        camp = Campaign(recipes.load_recipe(str(path)))
        assert len(camp.tasks) == N_CAMPAIGN
        ref = root / "reference"
        one = root / "single"

        @single_threaded_blas
        def record_all():
            for t in camp.tasks:
                camp.record(t, one)
            outcomes = camp.run_tasks(camp.tasks, ref, batch_size=1)
            assert [o.status for o in outcomes] == ["complete"] * N_CAMPAIGN

        record_all()
        yield {"recipe": path, "reference": ref, "single": one, "root": root,
               "tasks": camp.tasks, "campaign": camp}


def test_batched_campaign_logs_are_the_one_at_a_time_logs_to_round_off(campaign_ref):
    """Every batched log holds the one-at-a-time log's configuration, attachment, status and
    messages; the numbers agree to the round-off bound of their design (``_roundoff``)."""
    camp = campaign_ref["campaign"]
    for t in campaign_ref["tasks"]:
        a = open_log(campaign_ref["single"] / t.filename)
        b = open_log(campaign_ref["reference"] / t.filename)
        assert b.config == a.config and b.status == a.status == "complete"
        assert b.steps_recorded == a.steps_recorded
        assert sorted(b.model) == sorted(a.model)
        for k in a.model:
            np.testing.assert_array_equal(b.model[k], a.model[k])
        tol = _roundoff(camp.design(t.controller, t.r_phi_scaled))
        assert tol < 1e-6  # meaningful: far below any modelling difference
        for topic in schema.REQUIRED_TOPICS:
            for f in schema.TOPICS[topic].field_names:
                x, y = a[topic][f].values, b[topic][f].values
                if x.dtype == bool or (topic.startswith("/frontal_points/")
                                       and topic != "/frontal_points/estimate"):
                    np.testing.assert_array_equal(y, x, err_msg=f"{t.filename} {topic} {f}")
                else:
                    _close(y, x, tol, f"{t.filename} {topic} {f}")


def test_sweep_logs_are_identical_whatever_the_batch_size_and_worker_count(campaign_ref, tmp_path):
    """(1 worker, batch 1), (2 workers, batch 64) and a Dask LocalCluster of worker processes
    (adaptive batch): every log is the batched reference's (batches of one), byte for byte."""
    import distributed

    from recorders.sweep import run_sweep

    ref = _logs(campaign_ref["reference"])
    assert len(ref) == N_CAMPAIGN
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setenv("PURSUIT_REPLAY_CACHE", str(campaign_ref["root"] / "cache"))
        for workers, batch in ((1, 1), (2, 64)):
            out = tmp_path / f"w{workers}-b{batch}"
            res = run_sweep(campaign_ref["recipe"], out_dir=out, workers=workers,
                            batch_size=batch, progress=False, analyze=False)
            assert (res.n_recorded, res.failures) == (N_CAMPAIGN, ())
            assert _logs(out) == ref, (workers, batch)
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                      dashboard_address=":0") as cluster:
            out = tmp_path / "dask"
            res = run_sweep(campaign_ref["recipe"], out_dir=out, progress=False, analyze=False,
                            scheduler=cluster.scheduler_address)
        assert (res.n_recorded, res.failures) == (N_CAMPAIGN, ())
        assert _logs(out) == ref


def test_resume_reruns_only_missing_cut_or_failed_logs(campaign_ref, tmp_path):
    """A deleted, a cut, a corrupt (CRC) and a failed log are recorded again, identical to the
    reference; every other log keeps its bytes and its mtime."""
    import shutil

    from pursuit_replay.cli import main
    from recorders.recorder import MissionRecorder

    out = tmp_path / "logs"
    shutil.copytree(campaign_ref["reference"], out)
    names = sorted(_logs(out))
    gone, cut, flip, failed = names[0], names[5], names[9], names[-1]
    (out / gone).unlink()
    p = out / cut
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    data = bytearray((out / flip).read_bytes())
    data[len(data) // 2 : len(data) // 2 + 8] = bytes(b ^ 0xFF for b in data[len(data) // 2 :][:8])
    (out / flip).write_bytes(bytes(data))
    config = open_log(out / failed).config
    with pytest.raises(RuntimeError, match="boom"):
        with MissionRecorder(out / failed, config):
            raise RuntimeError("boom")
    before = _stats(out)
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setenv("PURSUIT_REPLAY_CACHE", str(campaign_ref["root"] / "cache"))
        rc = main(["sweep", str(campaign_ref["recipe"]), "--out", str(out), "--workers", "1",
                   "--batch", "3", "--no-progress", "--no-analyze"])
    assert rc == 0
    ref = _logs(campaign_ref["reference"])
    assert _logs(out) == ref
    after = _stats(out)
    redone = {gone, cut, flip, failed}
    for name, mtime in before.items():
        if name not in redone:
            assert after[name] == mtime, name
    assert not list(out.rglob("*.partial"))


def test_record_command_flies_the_batch_path(campaign_ref, tmp_path, monkeypatch, capsys):
    """``record --batch 4`` writes the reference's bytes without ever calling the one-mission
    path (Campaign.record is made to raise); ``--batch 0`` is one line, exit 2."""
    from pursuit_replay.cli import main
    from recorders.campaign import Campaign

    def no(self, *a, **k):
        raise AssertionError("Campaign.record called: not the batch path")

    monkeypatch.setenv("PURSUIT_REPLAY_CACHE", str(campaign_ref["root"] / "cache"))
    monkeypatch.setattr(Campaign, "record", no)
    out = tmp_path / "rec"
    assert single_threaded_blas(main)(["record", str(campaign_ref["recipe"]), "--out", str(out),
                                       "--batch", "4"]) == 0
    assert _logs(out) == _logs(campaign_ref["reference"])
    capsys.readouterr()
    assert main(["record", str(campaign_ref["recipe"]), "--out", str(out), "--batch", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--batch must be a positive integer" in err[0]


def test_a_failing_mission_of_a_chunk_fails_alone_with_its_own_log(campaign_ref, tmp_path,
                                                                    monkeypatch):
    """One task's scenario raises mid-mission: run_tasks reports it failed, its log (at its
    final name) says why, the chunk's other logs are the reference's; no partial file left."""
    from recorders import recipes
    from recorders.campaign import Campaign

    monkeypatch.setenv("PURSUIT_REPLAY_CACHE", str(campaign_ref["root"] / "cache"))
    camp = Campaign(recipes.load_recipe(str(campaign_ref["recipe"])))
    tasks = [t for t in camp.tasks if t.controller == "naive" and t.r_phi_scaled == 0.1]
    assert len(tasks) == 3
    bad = tasks[1]
    sc = camp.scenario(bad.instance)

    def broken(t, pos):
        if t == 10:
            raise ValueError("sensor fault at step 10")
        return sc.measure(t, pos)

    camp._scenarios[bad.instance] = Scenario(**{**sc.__dict__, "measure": broken})
    out = tmp_path / "logs"
    outcomes = single_threaded_blas(camp.run_tasks)(tasks, out, batch_size=3)
    assert [o.status for o in outcomes] == ["complete", "failed", "complete"]
    assert "sensor fault at step 10" in outcomes[1].error
    _, one = single_threaded_blas(camp.record)(tasks[0], tmp_path / "one")  # as today
    # the batched arithmetic: the one-at-a-time engine's number to round-off (its contract)
    want = one.estimation_rms / camp.scenario_set().identification_rms
    tol = _roundoff(camp.design(tasks[0].controller, tasks[0].r_phi_scaled))
    np.testing.assert_allclose(outcomes[0].normalised_rms, want, rtol=tol, atol=0)
    log = open_log(out / bad.filename)
    assert log.status == "failed" and log.steps_recorded == 10 and "sensor fault" in log.error
    ref = campaign_ref["reference"]
    for t in (tasks[0], tasks[2]):
        assert (out / t.filename).read_bytes() == (ref / t.filename).read_bytes()
    assert not list(out.rglob("*.partial"))
