"""Tests of recorders.projector (Reed & Hover 2014 §2.2–§4.1, Algorithm 1, Table 1).

Every expected value comes from a closed form: fields are synthesised analytically and the
expected frontal point is found on the ANALYTIC function (scipy brentq along the C2 line, or by
construction), independently of contouring. Tolerances come from the interpolation error of
marching squares, derived once in :func:`crossing_tolerance`.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr
from scipy.optimize import brentq
from scipy.special import ellipe

from pursuit_replay.errors import EnsembleError, ProjectionError
from recorders import projector as pj

# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------


def make_ensemble(
    fn, *, members=1, steps=1, nx=63, ny=127, xlim=(0.0, 1.0), ylim=(0.0, 2.0), **attrs
):
    """phi(member, time, y, x) = fn(X, Y, t, i) on a regular grid."""
    x = np.linspace(*xlim, nx)
    y = np.linspace(*ylim, ny)
    X, Y = np.meshgrid(x, y)
    phi = np.array([[fn(X, Y, t, i) for t in range(steps)] for i in range(members)], dtype=float)
    base = {"source": "analytic", "length_units": "L", "dt": 1.0, "synthetic": 1}
    base.update(attrs)
    return xr.Dataset(
        {"phi": (("member", "time", "y", "x"), phi)},
        coords={
            "member": np.arange(members),
            "time": np.arange(steps, dtype=float),
            "y": y,
            "x": x,
        },
        attrs=base,
    )


def crossing_tolerance(dx, dy, hess_max, grad_min, curv_max, cos_min):
    """Bound on the error of a marching-squares crossing of a straight line.

    Vertex error: contourpy puts a vertex on a grid edge of length e by linear interpolation;
    the interpolant is off by at most max|f''| e²/8 (f'' = second derivative along the edge,
    ≤ ‖H‖), so the vertex is off the true level curve by at most e² ‖H‖ / (8 |∇φ|) in the normal
    direction. Chord error: between two vertices of one cell (distance ≤ √(dx² + dy²)) a curve
    of curvature κ leaves its chord by at most κ (dx² + dy²)/8. A line meeting the curve at an
    angle θ from its normal turns a normal offset δ into δ / cos θ along the line.
    """
    e2 = max(dx, dy) ** 2
    return (e2 * hess_max / (8 * grad_min) + curv_max * (dx * dx + dy * dy) / 8) / cos_min


class Meander:
    """φ_i(x, y, t) = tanh((y − 1 − η_i(x, t))/w), η_i = Σ_k a_ik sin(2πk x − ω_k t + θ_ik)."""

    def __init__(self, rng, members, w=0.1, amp=0.04, omega=0.15):
        self.w = w
        self.k = np.arange(1, 3)
        self.a = amp * (0.5 + rng.random((members, 2))) / self.k
        self.theta = rng.uniform(0, 2 * np.pi, (members, 2))
        self.omega = omega * self.k

    def _phase(self, x, t, i):
        return 2 * np.pi * np.multiply.outer(x, self.k) - self.omega * t + self.theta[i]

    def eta(self, x, t, i):
        return np.sum(self.a[i] * np.sin(self._phase(x, t, i)), axis=-1)

    def eta_x(self, x, t, i):
        return np.sum(self.a[i] * 2 * np.pi * self.k * np.cos(self._phase(x, t, i)), axis=-1)

    def eta_xx(self, x, t, i):
        return np.sum(
            -self.a[i] * (2 * np.pi * self.k) ** 2 * np.sin(self._phase(x, t, i)), axis=-1
        )

    def __call__(self, X, Y, t, i):
        return np.tanh((Y - 1.0 - self.eta(X, t, i)) / self.w)

    def bounds(self, h):
        """max ‖H‖ and min |∇φ| in the band |y − 1 − η| ≤ 2h, and max |η''|, max |η'|.

        With u = (y − 1 − η)/w: φ_x = −η' sech²u / w, φ_y = sech²u / w, and
        φ_xx = −η'' sech²u / w − 2 η'² tanh u sech²u / w², φ_xy = 2 η' tanh u sech²u / w²,
        φ_yy = −2 tanh u sech²u / w². Bounded with |η'| ≤ Σ a 2πk, |η''| ≤ Σ a (2πk)².
        """
        e1 = np.sum(self.a * 2 * np.pi * self.k, axis=1).max()
        e2 = np.sum(self.a * (2 * np.pi * self.k) ** 2, axis=1).max()
        u = np.linspace(-2 * h, 2 * h, 41) / self.w
        sech2 = 1 / np.cosh(u) ** 2
        th = np.abs(np.tanh(u))
        fxx = e2 * sech2 / self.w + 2 * e1**2 * th * sech2 / self.w**2
        fxy = 2 * e1 * th * sech2 / self.w**2
        fyy = 2 * th * sech2 / self.w**2
        hmax = float(np.max(fxx + fyy + 2 * fxy))  # ≥ the spectral norm
        gmin = float(np.min(sech2) / self.w)
        return hmax, gmin, e2, e1


def ramp_ensemble(c, *, angle=0.35, G=2.0, level=0.3, nx=41, ny=61):
    """φ_i = Φ + G (r·ĝ − c_i(t)): straight level lines r·ĝ = c_i(t); c has shape (M, T)."""
    g = np.array([math.sin(angle), math.cos(angle)])
    M, T = c.shape
    return (
        make_ensemble(
            lambda X, Y, t, i: level + G * (X * g[0] + Y * g[1] - c[i, t]),
            members=M,
            steps=T,
            nx=nx,
            ny=ny,
            xlim=(0, 1),
            ylim=(0, 1.5),
            level=level,
        ),
        g,
    )


# ------------------------------------------------------------------------------------------
# reference field, level, placement
# ------------------------------------------------------------------------------------------


def test_reference_field_is_the_member_mean():
    rng = np.random.default_rng(1)
    vals = rng.standard_normal((4, 3, 5, 6))
    ens = make_ensemble(lambda X, Y, t, i: vals[i, t], members=4, steps=3, nx=6, ny=5)
    np.testing.assert_allclose(
        pj.reference_field(ens).values, vals.mean(axis=0), rtol=0, atol=1e-15
    )
    np.testing.assert_allclose(
        pj.reference_field(ens, members=[1, 3]).values,
        vals[[1, 3]].mean(axis=0),
        rtol=0,
        atol=1e-15,
    )
    with pytest.raises(EnsembleError, match="member 7"):
        pj.reference_field(ens, members=[7])


def test_choose_level_finds_the_steepest_level():
    # φ = 3 + 2 tanh((y − 0.8)/w): the mean gradient along {φ = L} is (4 − (L − 3)²)/(2w),
    # largest at L = 3. The rule bins φ̄; the answer is within one bin width of 3.
    ens = make_ensemble(lambda X, Y, t, i: 3 + 2 * np.tanh((Y - 0.8) / 0.15), steps=2)
    f = ens["phi"].values
    lo, hi = np.quantile(f, [0.05, 0.95])
    level = pj.choose_level(ens)
    assert abs(level - 3.0) <= (hi - lo) / 65
    # in a region north of the front the gradient along {φ = L} falls monotonically with L, so
    # the rule returns the lowest candidate bin there (first bin above the 5 % quantile)
    inside = ens["phi"].sel(y=slice(1.4, 2.0)).values
    lo, hi = np.quantile(inside, [0.05, 0.95])
    got = pj.choose_level(ens, region=[0, 1, 1.4, 2.0])
    assert lo <= got <= lo + (hi - lo) / 65


def test_arc_of_a_circle_cut_by_the_region():
    # φ = 1 − ((x − 0.5)² + (y − 1)²)/r²; the region keeps x ≤ 0.5, leaving the left half circle
    # from (0.5, 1.3) anticlockwise to (0.5, 0.7). Sites at angles 90° + (k + ½)·180°/N.
    r, n = 0.3, 6
    ens = make_ensemble(
        lambda X, Y, t, i: 1 - ((X - 0.5) ** 2 + (Y - 1.0) ** 2) / r**2, level=0.0, nx=101, ny=201
    )
    refs = pj.reference_frontal_points(ens, n, region=[0.0, 0.5, 0.0, 2.0])
    rel = refs.p_bar[0] - [0.5, 1.0]
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    h = 0.01
    delta = crossing_tolerance(h, h, 2 / r**2, 2 / r, 1 / r, 1.0)
    np.testing.assert_allclose(np.hypot(*rel.T), r, atol=delta)
    # polyline arc is short by ≤ (κ√2h)²/24 relative; a δ offset moves an angle by ≤ δ/r
    tol = np.pi * (math.sqrt(2) * h / r) ** 2 / 24 + delta / r
    np.testing.assert_allclose(
        np.mod(ang, 2 * np.pi), np.pi / 2 + (np.arange(n) + 0.5) * np.pi / n, atol=tol
    )


def test_equal_arc_length_on_an_ellipse():
    a, b = 0.35, 0.22
    n = 8
    ens = make_ensemble(
        lambda X, Y, t, i: 1 - ((X - 0.5) / a) ** 2 - ((Y - 1.0) / b) ** 2,
        level=0.0,
        nx=101,
        ny=201,
    )
    refs = pj.reference_frontal_points(ens, n)
    p = refs.p_bar[0] - [0.5, 1.0]
    h = 0.01
    # points on the ellipse: a normal offset δ ≤ crossing_tolerance with ‖H‖ = 2/b², |∇φ| ≥ 2/a,
    # κ ≤ a/b²; F = x²/a² + y²/b² − 1 changes by ≤ |∇F| δ ≤ (2/b) δ
    delta = crossing_tolerance(h, h, 2 / b**2, 2 / a, a / b**2, 1.0)
    F = (p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 - 1
    assert np.max(np.abs(F)) <= 2 / b * delta
    # equal arc length between consecutive sites, measured on the true ellipse
    theta = np.unwrap(np.arctan2(p[:, 1] / b, p[:, 0] / a))
    assert np.all(np.diff(theta) > 0)  # anticlockwise: higher φ̄ (the inside) on the left
    L = 4 * a * ellipe(1 - (b / a) ** 2)
    speed = lambda th: math.hypot(a * math.sin(th), b * math.cos(th))  # noqa: E731
    from scipy.integrate import quad

    arcs = [quad(speed, theta[k], theta[k + 1])[0] for k in range(n - 1)]
    # the polyline is shorter than the curve by ≤ L (κ ℓ)²/24 with ℓ ≤ √2 h, and each site sits
    # ≤ δ off the curve (≤ δ·(a/b) of arc): tolerance on an arc between two sites
    tol = L * (a / b**2 * math.sqrt(2) * h) ** 2 / 24 + 2 * delta * a / b
    np.testing.assert_allclose(arcs, L / n, rtol=0, atol=tol)
    # site 0 is the northernmost vertex
    assert abs(p[0, 0]) <= h and p[0, 1] > 0


def test_open_piece_clipped_to_the_region_and_longest_piece():
    w = 0.1
    ens = make_ensemble(lambda X, Y, t, i: np.tanh((Y - 1.01) / w), level=0.0, nx=51, ny=101)
    refs = pj.reference_frontal_points(ens, 5, region=[0.2, 0.8, 0.5, 1.5])
    # the level set is the straight line y = 1.01 (midway between nodes: exact by symmetry),
    # cut at x = 0.2 and 0.8; sites at (k + ½)·0.6/5 walking with higher φ̄ (north) on the left
    np.testing.assert_allclose(refs.p_bar[0, :, 0], 0.2 + (np.arange(5) + 0.5) * 0.12, atol=1e-12)
    np.testing.assert_allclose(refs.p_bar[0, :, 1], 1.01, atol=1e-12)
    # two closed contours: the longest piece wins; a region around the small one picks it
    blobs = make_ensemble(
        lambda X, Y, t, i: np.exp(-((X - 0.3) ** 2 + (Y - 0.5) ** 2) / 0.02)
        + np.exp(-((X - 0.6) ** 2 + (Y - 1.4) ** 2) / 0.05),
        nx=61,
        ny=121,
        level=0.5,
    )
    big = pj.reference_frontal_points(blobs, 4)
    np.testing.assert_allclose(big.p_bar[0].mean(axis=0), [0.6, 1.4], atol=0.01)
    small = pj.reference_frontal_points(blobs, 4, region=[0, 1, 0, 0.9])
    np.testing.assert_allclose(small.p_bar[0].mean(axis=0), [0.3, 0.5], atol=0.01)
    # radius of the big blob's 0.5 contour: r² = 0.05 ln 2
    r = np.linalg.norm(big.p_bar[0] - [0.6, 1.4], axis=1)
    np.testing.assert_allclose(r, math.sqrt(0.05 * math.log(2)), atol=2e-3)


def test_gradient_and_unit_normal_exact_for_a_quadratic_field():
    # φ = y − 1 − 0.3 (x − 0.5)² + 0.2 x y: the gradient (0.2 y − 0.6 (x − 0.5), 1 + 0.2 x) is
    # linear, so centred differences are exact in the interior and bilinear interpolation of a
    # linear field is exact: ḡn and G are exact to round-off.
    ens = make_ensemble(lambda X, Y, t, i: Y - 1 - 0.3 * (X - 0.5) ** 2 + 0.2 * X * Y, level=0.0)
    refs = pj.reference_frontal_points(ens, 6, region=[0.1, 0.9, 0.5, 1.5])
    x, y = refs.p_bar[0].T
    g = np.stack([0.2 * y - 0.6 * (x - 0.5), 1 + 0.2 * x], axis=-1)
    np.testing.assert_allclose(refs.G[0], np.linalg.norm(g, axis=-1), rtol=1e-12)
    np.testing.assert_allclose(refs.g_n[0], g / np.linalg.norm(g, axis=-1)[:, None], atol=1e-12)


def test_rays_from_toml_and_json(tmp_path):
    A, w = 0.15, 0.12
    fn = lambda X, Y, t, i: np.tanh((Y - 1 - A * np.sin(2 * np.pi * X)) / w)  # noqa: E731
    ens = make_ensemble(fn, steps=5, level=0.0)
    toml = tmp_path / "rays.toml"
    toml.write_text(
        "[[site]]\nsegment = [[0.23, 0.5], [0.23, 1.5]]\n\n"
        "[[site]]\nsteps = [0, 4]\n"
        "segments = [[[0.3, 0.5], [0.3, 1.5]], [[0.5, 0.5], [0.5, 1.5]]]\n"
    )
    js = tmp_path / "rays.json"
    js.write_text(
        json.dumps(
            {
                "site": [
                    {"segment": [[0.23, 0.5], [0.23, 1.5]]},
                    {
                        "steps": [0, 4],
                        "segments": [[[0.3, 0.5], [0.3, 1.5]], [[0.5, 0.5], [0.5, 1.5]]],
                    },
                ]
            }
        )
    )
    rt = pj.reference_frontal_points(ens, None, rays=toml, u_max=math.inf)  # no P2 clipping here
    rj = pj.reference_frontal_points(ens, 2, rays=pj.load_rays(js), u_max=math.inf)
    np.testing.assert_array_equal(rt.p_bar, rj.p_bar)
    assert rt.method == "rays" and rt.n_sites == 2
    # key frames interpolate linearly: site 1 at step 2 sits on x = 0.4
    xs = np.array([[0.23, 0.3 + 0.05 * t] for t in range(5)])
    np.testing.assert_allclose(rt.p_bar[..., 0], xs, atol=1e-12)
    # the crossing of the bilinear interpolant with a vertical ray: value error ≤ (h²/8)(|φ_xx| +
    # |φ_yy|), position error ≤ that / min|φ_y| near the front (sech² ≥ 0.9 within 2h, w = 0.12)
    h = 1 / 62
    e1, e2 = 2 * np.pi * A, (2 * np.pi) ** 2 * A
    tol = h * h / 8 * ((e2 / w + 2 * e1**2 / w**2) + 2 / w**2 * 0.2) / (0.9 / w)
    np.testing.assert_allclose(rt.p_bar[..., 1], 1 + A * np.sin(2 * np.pi * xs), atol=tol)
    # malformed files and rays that miss the front name the site
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "[[site]]\nsegment = [[0.2, 0.5], [0.2, 1.5]]\n[[site]]\nray = [[0, 0], [1, 1]]\n"
    )
    with pytest.raises(ProjectionError, match="site 1.*unknown key"):
        pj.load_rays(bad)
    with pytest.raises(ProjectionError, match="site 0 at step 0"):
        pj.reference_frontal_points(ens, 1, rays=np.array([[[0.2, 1.5], [0.2, 1.9]]]))
    with pytest.raises(ProjectionError, match="n_sites=3"):
        pj.reference_frontal_points(ens, 3, rays=toml)


def test_p2_clipping_is_applied_and_reported():
    # a straight front at y = 1.01 jumps to y = 1.31 at step 3 (midway between nodes, exact)
    w = 0.08
    yf = lambda t: 1.01 if t < 3 else 1.31  # noqa: E731
    ens = make_ensemble(
        lambda X, Y, t, i: np.tanh((Y - yf(t)) / w), steps=10, level=0.0, nx=51, ny=101
    )
    ku, u_max = 0.5, 0.1
    refs = pj.reference_frontal_points(ens, 3, ku=ku, u_max=u_max)
    lim = ku * u_max
    expect = np.array(
        [min(1.01 + lim * max(t - 2, 0), 1.31) if t >= 3 else 1.01 for t in range(10)]
    )
    np.testing.assert_allclose(refs.p_bar[:, :, 1], expect[:, None] * np.ones(3), atol=1e-12)
    steps = np.linalg.norm(np.diff(refs.p_bar, axis=0), axis=-1)
    assert np.all(steps <= lim * (1 + 1e-12))
    # clipped steps 3..7 (requested 0.30, 0.25, ..., 0.10); step 8 asks for exactly the limit
    viol = refs.p2_violations()
    assert sorted({t for t, _, _ in viol}) == [3, 4, 5, 6, 7]
    req = {t: d for t, j, d in viol if j == 0}
    np.testing.assert_allclose(
        [req[t] for t in range(3, 8)], [0.30, 0.25, 0.20, 0.15, 0.10], atol=1e-12
    )
    assert np.all(np.abs(refs.level_residual[3:8]) > 0.1)  # the clipped p̄ is off the level set
    proj = pj.project(ens, refs)
    rep = pj.constraint_report(ens, proj)
    np.testing.assert_array_equal(rep["p2_reference_clipped"].values, [5, 5, 5])
    text = pj.format_report(rep)
    assert "p̄ steps clipped" in text and "P5" in text


# ------------------------------------------------------------------------------------------
# Algorithm 1
# ------------------------------------------------------------------------------------------


def test_linear_ramp_gives_p_tilde_exactly():
    rng = np.random.default_rng(3)
    c = 0.7 + 0.05 * rng.standard_normal((5, 4))
    ens, g = ramp_ensemble(c)
    refs = pj.reference_frontal_points(ens, 4)
    np.testing.assert_allclose(refs.g_n, np.broadcast_to(g, refs.g_n.shape), atol=1e-12)
    np.testing.assert_allclose(refs.G, 2.0, rtol=1e-12)
    proj = pj.project(ens, refs)
    np.testing.assert_allclose(
        proj.p_tilde, (c - c.mean(axis=0))[:, :, None] * np.ones(4), atol=1e-10
    )
    # instance FPs lie on their level lines r·ĝ = c_i(t)
    np.testing.assert_allclose(proj.positions @ g, c[:, :, None] * np.ones(4), atol=1e-10)
    assert not proj.excluded.any() and np.all(proj.n_crossing == pj.DEFAULT_N_LEVELS)
    # held-out instance by the same projector
    inst = make_ensemble(
        lambda X, Y, t, i: 0.3 + 2.0 * (X * g[0] + Y * g[1] - 0.75),
        steps=4,
        nx=41,
        ny=61,
        xlim=(0, 1),
        ylim=(0, 1.5),
    )["phi"].isel(member=0)
    truth = pj.project_instance(inst, refs, instance=99)
    np.testing.assert_allclose(
        truth.p_tilde[0], 0.75 - c.mean(axis=0)[:, None] * np.ones(4), atol=1e-10
    )
    assert truth.members.tolist() == [99]


def test_meander_matches_brentq_on_the_analytic_field():
    rng = np.random.default_rng(7)
    M, T = 4, 5
    mf = Meander(rng, M)
    ens = make_ensemble(mf, members=M, steps=T, level=0.0)
    refs = pj.reference_frontal_points(ens, 8)
    proj = pj.project(ens, refs)
    dx, dy = 1 / 62, 2 / 126
    hmax, gmin, e2, e1 = mf.bounds(max(dx, dy))
    curv = e2  # κ = |η''|/(1 + η'²)^{3/2} ≤ max|η''|
    for i in range(M):
        for t in range(T):
            for j in range(8):
                p0, d = refs.p_bar[t, j], refs.g_n[t, j]
                f = lambda s: float(mf(p0[0] + s * d[0], p0[1] + s * d[1], t, i))  # noqa: E731
                s_true = brentq(f, -0.5, 0.5, xtol=1e-14)
                x = p0[0] + s_true * d[0]
                n = np.array([-mf.eta_x(x, t, i), 1.0])
                cos = abs(n @ d) / np.linalg.norm(n)
                tol = crossing_tolerance(dx, dy, hmax, gmin, curv, cos)
                assert abs(proj.p_tilde[i, t, j] - s_true) <= tol, (i, t, j)
    assert tol < 0.1 * dx  # the bound is a small fraction of a cell: the test has teeth


def test_median_family_ignores_a_spurious_eddy_seen_by_a_minority():
    # reference C2: x = 0.5 through p̄ = (0.5, 1.0), ḡn = (0, 1). The instance front is at
    # y ≈ 1.1; an eddy (Gaussian bump) at (0.5, 1.04), between p̄ and the front, peaks at
    # Φ − δ/2, so the family levels Φ − 2δ and Φ − δ encircle it and Φ, Φ ± δ, Φ + 2δ do not.
    w, delta, sig = 0.08, 0.02, 0.012
    xc, yc = 0.5, 1.04
    base = math.tanh((yc - 1.1) / w)
    A = -0.5 * delta - base

    def fn(X, Y, t, i):
        return np.tanh((Y - 1.1) / w) + A * np.exp(-((X - xc) ** 2 + (Y - yc) ** 2) / sig**2)

    ens = make_ensemble(fn, level=0.0, nx=51, ny=101)  # h = 0.02: (0.5, 1.04) is a node
    assert float(ens["phi"].sel(x=0.5, y=1.04, method="nearest").squeeze()) == pytest.approx(
        -0.5 * delta, abs=1e-12
    )
    refs = pj.References(
        p_bar=np.array([[[0.5, 1.0]]]),
        g_n=np.array([[[0.0, 1.0]]]),
        G=np.array([[1 / w]]),
        level=0.0,
    )
    fam = pj.project(ens, refs, level_step=delta, n_levels=5)
    s_front = brentq(lambda s: float(fn(0.5, 1.0 + s, 0, 0)), 0.07, 0.13, xtol=1e-14)
    # along x = 0.5 (a grid line) the contour crosses vertical edges:
    # error ≤ h² max|φ_yy| / (8 min φ_y)
    h = 0.02
    tol = h * h * (2 * 0.4 / w**2) / (8 * 0.8 / w)  # |tanh sech²| ≤ 0.4, sech² ≥ 0.8 within h
    assert abs(fam.p_tilde[0, 0, 0] - s_front) <= tol
    assert fam.n_crossing[0, 0, 0] == 5
    # each of the two low levels alone is captured by the eddy (its near side, s < 0.04)
    for k in (-2, -1):
        low = pj.References(p_bar=refs.p_bar, g_n=refs.g_n, G=refs.G, level=k * delta)
        alone = pj.project(ens, low, n_levels=1)
        assert alone.p_tilde[0, 0, 0] < 0.04
    # the documented limit: an eddy that crosses Φ itself is seen by 3 of 5 levels and wins
    A2 = 0.5 * delta - base
    fn2 = lambda X, Y, t, i: fn(X, Y, t, i) + (A2 - A) * np.exp(
        -((X - xc) ** 2 + (Y - yc) ** 2) / sig**2
    )  # noqa: E731
    won = pj.project(make_ensemble(fn2, level=0.0, nx=51, ny=101), refs, level_step=delta)
    assert won.p_tilde[0, 0, 0] < 0.04


def test_window_widens_when_nothing_crosses():
    w = 0.05
    fn = lambda X, Y, t, i: np.tanh((Y - 1.25) / w)  # noqa: E731  front 12.5 cells above p̄
    ens = make_ensemble(fn, level=0.0, nx=51, ny=101)
    refs = pj.References(
        p_bar=np.array([[[0.5, 1.0]]]),
        g_n=np.array([[[0.0, 1.0]]]),
        G=np.array([[1 / w]]),
        level=0.0,
    )
    proj = pj.project(ens, refs, window=4)
    # 4 → 8 → 16 cells: found after two doublings; y = 1.25 is midway between nodes (exact)
    assert proj.widened[0, 0, 0] == 2
    assert proj.p_tilde[0, 0, 0] == pytest.approx(0.25, abs=1e-12)
    # no Φ-contour anywhere: not placed, and the member is excluded (P5)
    flat = make_ensemble(lambda X, Y, t, i: 1.0 + 0 * X, members=1, level=0.0, nx=11, ny=11)
    none = pj.project(
        flat, pj.References(p_bar=np.array([[[0.5, 1.0]]]), g_n=refs.g_n, G=refs.G, level=0.0)
    )
    assert np.isnan(none.p_tilde[0, 0, 0]) and none.excluded[0] and "not placed" in none.reasons[0]


def test_outlier_member_is_detected_and_excluded():
    rng = np.random.default_rng(11)
    M, T = 12, 30
    mf = Meander(rng, M, amp=0.03, omega=0.1)

    def fn(X, Y, t, i):
        jump = (
            0.12 if (i == 4 and 10 <= t < 13) else 0.0
        )  # member 4's front breaks away for 3 steps
        return np.tanh((Y - 1.0 - jump - mf.eta(X, t, i)) / mf.w)

    ens = make_ensemble(fn, members=M, steps=T, level=0.0)
    refs = pj.reference_frontal_points(ens, 6)
    proj = pj.project(ens, refs)
    # the jump of 0.12 ≈ 7.4 cells against a floored spread of 0.5 cell gives z ≈ 15 > 10;
    # smooth members step ≪ one cell per step, z ≪ 10
    assert proj.excluded.tolist() == [i == 4 for i in range(M)]
    assert "Δp̃" in proj.reasons[4]
    assert proj.excluded_fraction == pytest.approx(1 / M)
    ident = proj.for_identification()
    assert ident.sizes["member"] == M - 1 and 4 not in ident["member"].values
    rep = pj.constraint_report(ens, proj)
    assert float(rep["p5_excluded_fraction"]) == pytest.approx(1 / M)
    assert "member 4" in pj.format_report(rep)
    # an absolute jump limit below the smooth members' steps excludes them all
    strict = pj.project(ens, refs, jump_max=1e-6)
    assert strict.excluded.all()


def test_translation_mode_recovers_a_known_shift():
    a, b = 0.3, 0.25
    rng = np.random.default_rng(5)
    d = rng.uniform(-0.05, 0.05, (5, 2))
    d[0] = 0.0

    def blob(X, Y, t, i, shift):
        return np.exp(-(((X - 0.5 - shift[i, 0]) / a) ** 2 + ((Y - 1.0 - shift[i, 1]) / b) ** 2))

    nx, ny = 101, 201
    ref_ens = make_ensemble(
        lambda X, Y, t, i: blob(X, Y, t, i, np.zeros((1, 2))), steps=2, level=0.5, nx=nx, ny=ny
    )
    refs = pj.reference_frontal_points(ref_ens, 6)
    assert refs.feature == "above"
    np.testing.assert_allclose(refs.centroid[0], [0.5, 1.0], atol=1e-3)
    ens = make_ensemble(
        lambda X, Y, t, i: blob(X, Y, t, i, d), members=5, steps=2, level=0.5, nx=nx, ny=ny
    )
    proj = pj.project(ens, refs, mode="translation")
    assert proj.p_tilde.shape == (5, 2, 6, 2)
    # tolerance: on the level 0.5 (q = ln 2) the contour is an ellipse of semi-axes a√ln2, b√ln2.
    # Normal offsets δ ≤ crossing_tolerance(...) with ‖H‖ ≤ 2φ(1 + 2 q)/b², |∇φ| ≥ 2φ√q/a,
    # κ ≤ a_e/b_e². A boundary offset δ moves the polygon centroid by ≤ δ ∮|r − c| ds / A = δ R;
    # the reference centroid, the instance centroid and the crossing each contribute.
    q = math.log(2)
    ae, be = a * math.sqrt(q), b * math.sqrt(q)
    h = 0.01
    delta = crossing_tolerance(
        h, h, 2 * 0.5 * (1 + 2 * q) / b**2, 2 * 0.5 * math.sqrt(q) / a, ae / be**2, 1.0
    )
    th = np.linspace(0, 2 * np.pi, 2001)[:-1]
    rad = np.hypot(ae * np.cos(th), be * np.sin(th))
    ds = np.hypot(ae * np.sin(th), be * np.cos(th)) * (2 * np.pi / th.size)
    R = float(np.sum(rad * ds) / (np.pi * ae * be))
    cos_min = (
        2 * ae * be / (ae**2 + be**2)
    )  # a ray from the centre meets the ellipse's normal at ≤ ψ_max
    tol = (3 * R * delta + delta) / cos_min
    np.testing.assert_allclose(
        proj.p_tilde, np.broadcast_to(d[:, None, None, :], proj.p_tilde.shape), atol=tol
    )
    assert tol < 0.25 * h
    assert proj.outputs().shape == (5, 2, 12)
    rep = pj.constraint_report(ens, proj)
    assert rep["p6_corr"].shape == (12, 12) and "P5" in pj.format_report(rep)


def test_translation_needs_a_centroid():
    refs = pj.References(
        p_bar=np.array([[[0.5, 1.0]]]), g_n=np.array([[[0.0, 1.0]]]), G=np.array([[1.0]]), level=0.0
    )
    ens = make_ensemble(lambda X, Y, t, i: Y - 1.0, level=0.0, nx=11, ny=21)
    with pytest.raises(ProjectionError, match="centroid"):
        pj.project(ens, refs, mode="translation")


# ------------------------------------------------------------------------------------------
# constraint report
# ------------------------------------------------------------------------------------------


def test_constraint_report_closed_forms_on_ramps():
    rng = np.random.default_rng(2)
    M, T = 6, 5
    c = (
        0.7 + 0.02 * np.arange(T)[None, :] + 0.03 * rng.standard_normal((M, 1))
    )  # each moves 0.02/step
    ens, g = ramp_ensemble(c, G=2.0)
    # rays along ĝ: p̄_j(t) slides exactly along ĝ with the mean level line, 0.02 per step
    q = np.array([[0.3, 0.6], [0.5, 0.65], [0.7, 0.7]])
    rays = np.stack([q - 0.3 * g, q + 0.3 * g], axis=1)
    refs = pj.reference_frontal_points(ens, 3, u_max=1.0, rays=rays)
    proj = pj.project(ens, refs)
    rep = pj.constraint_report(ens, proj, kappa=1.5, eps=0.1, u_max=0.03)
    np.testing.assert_allclose(rep["p3a_fraction"], 1.0)  # G = 2 ≥ κ = 1.5
    np.testing.assert_allclose(rep["p3a_G_min"], 2.0, rtol=1e-12)
    np.testing.assert_allclose(rep["p3b_deviation"], 0.0, atol=1e-9)  # ∇φ_i = ḡ everywhere
    np.testing.assert_allclose(rep["p3b_fraction"], 1.0)
    np.testing.assert_allclose(rep["p1_fraction"], 1.0)
    # instance FPs move 0.02 per step along ĝ: all ≤ u_max = 0.03 ...
    np.testing.assert_allclose(rep["p2_speed_max"], 0.02, atol=1e-10)
    np.testing.assert_allclose(rep["p2_fraction"], 1.0)
    assert pj.constraint_report(ens, proj, kappa=2.5, u_max=0.01)["p2_fraction"].values.max() == 0.0
    # ... and p̄ moves 0.02 per step along ĝ without turning: P4 closed forms
    np.testing.assert_allclose(rep["p4_p_bar_speed_mean"], 0.02, atol=1e-10)
    np.testing.assert_allclose(rep["p4_g_n_turn_max"], 0.0, atol=1e-6)
    np.testing.assert_allclose(rep["p4_G_rel_change_max"], 0.0, atol=1e-12)
    assert float(rep["p3a_fraction"].sel(site=0)) == 1.0
    assert pj.constraint_report(ens, proj, kappa=2.5)["p3a_fraction"].values.max() == 0.0
    # P3b with gradients that differ: φ_i = Φ + G(1 + a_i)(r·ĝ − c̄): deviation |a_i| G / κ
    a_i = np.array([0.0, 0.05, -0.1, 0.2, -0.3, 0.02])
    ens2 = make_ensemble(
        lambda X, Y, t, i: 0.3 + 2.0 * (1 + a_i[i]) * (X * g[0] + Y * g[1] - 0.8),
        members=M,
        steps=2,
        nx=41,
        ny=61,
        xlim=(0, 1),
        ylim=(0, 1.5),
        level=0.3,
    )
    refs2 = pj.reference_frontal_points(ens2, 3)
    proj2 = pj.project(ens2, refs2)
    G_bar = 2.0 * (1 + a_i.mean())
    rep2 = pj.constraint_report(ens2, proj2, kappa=2.0, eps=0.15)
    np.testing.assert_allclose(
        rep2["p3b_deviation"].isel(time=0, site=0), np.abs(2.0 * (1 + a_i) - G_bar) / 2.0, atol=1e-9
    )
    expect = np.mean(np.abs(2.0 * (1 + a_i) - G_bar) / 2.0 <= 0.15)
    np.testing.assert_allclose(rep2["p3b_fraction"], expect)


def test_p6_correlations_equal_numpy_corrcoef():
    rng = np.random.default_rng(4)
    M, T = 5, 25
    ens = make_ensemble(Meander(rng, M), members=M, steps=T, level=0.0)
    refs = pj.reference_frontal_points(ens, 4)
    proj = pj.project(ens, refs)
    rep = pj.constraint_report(ens, proj)
    y = proj.p_tilde[~proj.excluded]
    np.testing.assert_allclose(rep["p6_corr"], np.corrcoef(y.reshape(-1, 4).T), atol=1e-12)
    for i in range(M):
        np.testing.assert_allclose(
            rep["p6_corr_member"][i], np.corrcoef(proj.p_tilde[i].T), atol=1e-12
        )


def test_slices_along_c2_are_exact_on_a_ramp():
    c = np.array([[0.7], [0.75], [0.66]])
    ens, g = ramp_ensemble(c, G=2.0, level=0.3)
    refs = pj.reference_frontal_points(ens, 3)
    sl = pj.slices_along_c2(ens, refs, 0, half_width=0.1, n_points=11)
    assert sl.dims == ("member", "site", "s")
    p_tilde = (c[:, 0] - c.mean())[:, None, None]
    expect = np.broadcast_to(0.3 + 2.0 * (sl["s"].values[None, None, :] - p_tilde), sl.shape)
    np.testing.assert_allclose(sl.values, expect, atol=1e-12)
    np.testing.assert_allclose(sl["G"], 2.0)


# ------------------------------------------------------------------------------------------
# containers, options, errors
# ------------------------------------------------------------------------------------------


def test_round_trips_through_netcdf(tmp_path):
    rng = np.random.default_rng(8)
    ens = make_ensemble(Meander(rng, 3), members=3, steps=3, level=0.0)
    refs = pj.reference_frontal_points(ens, 3)
    proj = pj.project(ens, refs)
    for name, ds in (("refs", refs.to_xarray()), ("proj", proj.to_xarray())):
        path = tmp_path / f"{name}.nc"
        ds.to_netcdf(path, engine="netcdf4")
        with xr.open_dataset(path, engine="netcdf4") as back:
            xr.testing.assert_identical(back.load(), ds)


def test_options_and_errors():
    ens = make_ensemble(
        lambda X, Y, t, i: np.tanh((Y - 1.01) / 0.1), members=2, steps=2, level=0.0, nx=21, ny=41
    )
    refs = pj.reference_frontal_points(ens, 2)
    with pytest.raises(TypeError, match="unknown keyword"):
        pj.project(ens, refs, windw=3)
    with pytest.raises(TypeError, match="unknown keyword"):
        pj.reference_frontal_points(ens, 2, kU=0.5)
    with pytest.raises(TypeError, match="unknown keyword"):
        pj.constraint_report(ens, pj.project(ens, refs), kapa=1.0)
    with pytest.raises(ProjectionError, match="mode"):
        pj.project(ens, refs, mode="free")
    with pytest.raises(ProjectionError, match="region"):
        pj.reference_frontal_points(ens, 2, region=[0.5, 0.4, 0, 1])
    with pytest.raises(ProjectionError, match="does not overlap"):
        pj.reference_frontal_points(ens, 2, region=[2, 3, 0, 1])
    with pytest.raises(ProjectionError, match="no Φ=5 contour"):
        pj.reference_frontal_points(ens, 2, level=5.0)
    with pytest.raises(EnsembleError, match="phi"):
        pj.reference_frontal_points(ens.rename({"phi": "temp"}), 2)
    with pytest.raises(ProjectionError, match="steps"):
        pj.project(ens.isel(time=[0]), refs)
    with pytest.raises(ProjectionError, match="unit vector"):
        pj.References(
            p_bar=np.zeros((1, 1, 2)), g_n=np.array([[[0.0, 2.0]]]), G=np.ones((1, 1)), level=0.0
        )
    # the region attribute (JSON) is the default C1
    ens.attrs["region"] = json.dumps([0.25, 0.75, 0.0, 2.0])
    r = pj.reference_frontal_points(ens, 2)
    np.testing.assert_allclose(r.p_bar[0, :, 0], [0.375, 0.625], atol=1e-12)
    # descending y is accepted (sorted on entry)
    flipped = ens.isel(y=slice(None, None, -1))
    np.testing.assert_allclose(pj.reference_frontal_points(flipped, 2).p_bar, r.p_bar, atol=1e-12)


@pytest.mark.slow
def test_double_gyre_ensemble_projects_onto_its_contours(tmp_path, monkeypatch):
    from recorders.ensembles.double_gyre import double_gyre as dg

    monkeypatch.setenv("PURSUIT_REPLAY_CACHE", str(tmp_path))  # keep the user's cache untouched
    ens = dg(members=5, steps=20, seed=0)
    refs = pj.reference_frontal_points(ens, 8)
    proj = pj.project(ens, refs)
    rep = pj.constraint_report(ens, proj)
    assert np.all(np.isfinite(refs.G)) and rep.sizes["site"] == 8
    assert float(rep["p5_missing_fraction"]) == 0.0
    # every instance FP lies on its member's Φ-contour: |φ_i(p_i) − Φ| / (|∇φ_i(p_i)| h), the
    # distance to the contour in grid cells, is a small fraction of a cell (marching squares is
    # exact at its vertices; between them the chord leaves the bilinear surface by O(h²))
    from scipy.interpolate import RegularGridInterpolator

    # — where the whole contour family crossed (then, the slice being monotone, the median is
    # the Φ-level's own crossing; where only some levels cross in the window, e.g. where the
    # meander's slope is weak, the median is a neighbouring level's, up to one family step off)
    phi = ens["phi"].values.astype(float)
    x, y = ens["x"].values, ens["y"].values
    h = max(np.diff(x).max(), np.diff(y).max())
    full = proj.n_crossing == pj.DEFAULT_N_LEVELS
    assert full.mean() > 0.95
    worst = 0.0
    for i in range(phi.shape[0]):
        for t in range(phi.shape[1]):
            gy, gx = np.gradient(phi[i, t], y, x)
            pts = proj.positions[i, t][:, ::-1]
            v = RegularGridInterpolator((y, x), phi[i, t])(pts) - refs.level
            g = np.hypot(
                RegularGridInterpolator((y, x), gx)(pts), RegularGridInterpolator((y, x), gy)(pts)
            )
            d = np.abs(v) / (g * h)
            if full[i, t].any():
                worst = max(worst, float(np.max(d[full[i, t]])))
    assert worst < 0.1


# ------------------------------------------------------------------------------------------
# Crossing orientation: only crossings with the reference gradient's orientation count
# ------------------------------------------------------------------------------------------


def _two_fronts(a0, b0, w):
    """φ_i = tanh((y − 1 − a(x))/w) · tanh((y − 1 + b(x))/w): Φ = 0 at y = 1 + a (φ increasing
    in y, the reference's orientation) and at y = 1 − b (φ decreasing: the opposite flank)."""
    a = lambda X: a0 + 0.02 * X  # noqa: E731  slightly tilted fronts: a real 2-D contour
    b = lambda X: b0 + 0.01 * X  # noqa: E731
    return (lambda X, Y, t, i: np.tanh((Y - 1 - a(X)) / w) * np.tanh((Y - 1 + b(X)) / w)), a, b


def test_crossing_against_the_reference_orientation_is_skipped_for_the_farther_right_one():
    # reference front φ̄ increasing in y at y = 1 (ḡn = +y); the instance has its own front at
    # y = 1 + a, 4–5 cells above, and a front of the opposite orientation at y = 1 − b, nearer
    # (2–3 cells below): the nearest-crossing rule takes the wrong one, the oriented rule the
    # right one. Expected positions are the analytic zeros (closed form), the tolerance the
    # marching-squares bound of crossing_tolerance (straight line, tanh curvature ≤ 2/w² ·…).
    w = 0.05
    fn, a, b = _two_fronts(0.09, 0.05, w)
    ens = make_ensemble(fn, level=0.0, nx=51, ny=101)  # h = 0.02
    xs = np.array([0.3, 0.5, 0.7])
    refs = pj.References(
        p_bar=np.stack([xs, np.ones(3)], axis=-1)[None],
        g_n=np.tile([0.0, 1.0], (1, 3, 1)),
        G=np.full((1, 3), 1 / w),
        level=0.0,
    )
    h = 0.02
    # |∇φ| at a front ≥ tanh((a + b)/w)/w; |H| ≤ 2·(1/w²)·0.77 + cross terms: bound by 4/w²
    tol = crossing_tolerance(h, h, 4 / w**2, math.tanh(0.14 / w) / w, 0.0, 1.0) + 1e-9
    right = pj.project(ens, refs)
    np.testing.assert_allclose(right.p_tilde[0, 0], a(xs), atol=tol)
    assert not right.excluded[0]
    assert np.all(right.skipped[0, 0] > 0)  # the nearer, wrongly oriented crossing was seen
    anyway = pj.project(ens, refs, orientation="any")
    np.testing.assert_allclose(anyway.p_tilde[0, 0], -b(xs), atol=tol)
    assert np.all(anyway.skipped[0, 0] == 0)
    # the same rule in the omniscient projector of a held-out instance
    truth = pj.project_instance(ens["phi"].isel(member=0), refs)
    np.testing.assert_allclose(truth.p_tilde[0, 0], a(xs), atol=tol)
    # and the report counts the skipped crossings per site
    rep = pj.constraint_report(ens, right)
    np.testing.assert_array_equal(rep["p5_skipped_fraction"].values, [1.0, 1.0, 1.0])
    assert "crossing against ḡ skipped" in pj.format_report(rep)
    with pytest.raises(ProjectionError, match="orientation"):
        pj.project(ens, refs, orientation="nearest")


def test_only_wrongly_oriented_crossings_exclude_the_member_and_say_so():
    w = 0.05
    # member 1 has only a front of the opposite orientation (φ decreasing in y)
    fn = lambda X, Y, t, i: (1 - 2 * i) * np.tanh((Y - 1.04) / w)  # noqa: E731
    ens = make_ensemble(fn, members=2, level=0.0, nx=51, ny=101)
    refs = pj.References(p_bar=np.array([[[0.5, 1.0]]]), g_n=np.array([[[0.0, 1.0]]]),
                         G=np.array([[1 / w]]), level=0.0)
    proj = pj.project(ens, refs)
    assert proj.excluded.tolist() == [False, True]
    assert proj.unplaced[1, 0, 0] == 2 and proj.unplaced[0, 0, 0] == 0
    assert "against the reference gradient's orientation" in proj.reasons[1]
    assert "step 0, site 0" in proj.reasons[1]
    text = pj.format_report(pj.constraint_report(ens, proj))
    assert "member 1: not placed: only crossings against" in text
    # a field with no Φ-contour at all is "no crossing of C2"
    flat = make_ensemble(lambda X, Y, t, i: 1.0 + 0 * X, level=0.0, nx=11, ny=11)
    none = pj.project(flat, pj.References(p_bar=refs.p_bar, g_n=refs.g_n, G=refs.G, level=0.0))
    assert none.unplaced[0, 0, 0] == 1 and "no crossing of C2" in none.reasons[0]


def test_report_gives_the_amplitude_per_site_and_the_rule_behind_each_exclusion():
    # p̃ of member i at site j is the closed-form offset c_i (a straight front moved rigidly),
    # so RMS p̃ over members is √(mean c_i²) at every site, in length units and in cells.
    w = 0.08
    c = np.array([-0.06, -0.02, 0.0, 0.02, 0.06, 0.04])
    jumper = 5  # its front jumps by 0.2 at t = 3 (10 cells): the jump rule

    def fn(X, Y, t, i):
        return np.tanh((Y - 1.0 - c[i] - (0.2 if (i == jumper and t == 3) else 0.0)) / w)

    ens = make_ensemble(fn, members=c.size, steps=6, level=0.0, nx=51, ny=101)
    refs = pj.References(
        p_bar=np.tile([[0.3, 1.0], [0.6, 1.0]], (6, 1, 1)), g_n=np.tile([0.0, 1.0], (6, 2, 1)),
        G=np.full((6, 2), 1 / w), level=0.0,
    )
    proj = pj.project(ens, refs)
    assert proj.excluded.tolist() == [False] * 5 + [True]
    assert proj.reasons[jumper].startswith("jump: Δp̃ z=") and "(step 2, site 0)" in proj.reasons[jumper]
    rep = pj.constraint_report(ens, proj)
    expect = math.sqrt(np.mean(c[:5] ** 2))
    h = 0.02
    # |∇φ| = 1/w at a tanh front; max |d²tanh(u)/du²| = 4/(3√3) ≈ 0.7698
    tol = crossing_tolerance(h, h, 0.7698 / w**2, 1 / w, 0.0, 1.0)
    np.testing.assert_allclose(rep["amplitude_rms"].values, expect, atol=tol)
    np.testing.assert_allclose(rep["amplitude_rms_cells"].values, expect / h, atol=tol / h)
    assert "RMS p̃ [grid cells]" in pj.format_report(rep)
