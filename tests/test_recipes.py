"""Tests of recorders.recipes: validation (one clear error per fault), expansion, overrides."""

from __future__ import annotations

import math
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pursuit_replay.errors import RecipeError
from recorders import recipes as R

MINIMAL = """
[dataset]
source = "chained-mass"
"""


def write(tmp_path: Path, text: str, name: str = "recipe.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def load_text(tmp_path: Path, text: str) -> R.Recipe:
    return R.load_recipe(write(tmp_path, text))


def fault(tmp_path: Path, text: str) -> str:
    """The message of the RecipeError the recipe raises (it must raise one)."""
    with pytest.raises(RecipeError) as info:
        load_text(tmp_path, text)
    return str(info.value)


# --------------------------------------------------------------------------------------------
# Built-in recipes: the paper's settings (§5.1–5.3, §6.2.2)
# --------------------------------------------------------------------------------------------


def test_builtin_recipes_are_shipped():
    names = set(R.builtin_recipes())
    assert {"chained-mass", "double-gyre", "kuroshio-front", "demo"} <= names


def test_chained_mass_recipe_is_the_papers():
    r = R.load_recipe("chained-mass")
    assert r.origin == "builtin:chained-mass"
    assert r.dataset.source == "chained-mass" and r.dataset.steps == 176
    assert r.n_sites == 8
    # §6.2.2: 100 simulation instances, disjoint from the 25 identification members
    assert len(r.split.identification) == 25 and len(r.split.simulation) == 100
    assert not set(r.split.identification) & set(r.split.simulation)
    # §5.1: order 2N, four future, four past
    assert (r.identification.order, r.identification.future, r.identification.past) == (16, 4, 4)
    # §6.2.2: Rq = Qq = 0.01 and the paper's α, β
    assert r.noise.r_q == 0.01 and r.noise.q_q == 0.01
    assert r.channel.alpha == (0.7, 0.8, 0.6, 0.9, 0.7, 0.8, 0.6, 0.9)
    assert r.channel.beta == (0.6, 0.9, 0.7, 0.6, 0.8, 0.9, 0.7, 0.8)
    assert r.channel.lossy == "IL"
    # ≥ 9 log-spaced levels, including Fig. 11's 0.82
    levels = r.noise.r_phi_scaled
    assert len(levels) >= 9 and 0.82 in levels
    assert list(levels) == sorted(levels)
    assert set(r.controllers) == set(R.CONTROLLERS)  # every controller applies, exact included


@pytest.mark.parametrize(
    "name, steps, split, horizons",
    [("double-gyre", 176, (25, 25), (16, 4, 4)), ("kuroshio-front", 68, (25, 25), (16, 6, 3))],
)
def test_field_recipes_are_the_papers(name, steps, split, horizons):
    r = R.load_recipe(name)
    assert r.dataset.steps == steps
    assert (len(r.split.identification), len(r.split.simulation)) == split
    assert not set(r.split.identification) & set(r.split.simulation)
    o = r.identification
    assert (o.order, o.future, o.past) == horizons
    assert "exact" not in r.controllers
    assert set(r.controllers) == set(R.CONTROLLERS) - {"exact"}
    assert 0.82 in r.noise.r_phi_scaled and len(r.noise.r_phi_scaled) >= 9


def test_demo_recipe_is_small_and_has_every_chained_mass_controller():
    r = R.load_recipe("demo")
    tasks = R.expand(r)
    assert r.dataset.source == "chained-mass"
    assert set(r.controllers) == set(R.CONTROLLERS)
    assert len(tasks) <= 120


def test_defaults_fill_a_minimal_recipe(tmp_path):
    r = load_text(tmp_path, MINIMAL)
    paper = R.load_recipe("chained-mass")
    assert r.split == paper.split
    assert r.identification == paper.identification
    assert r.channel == paper.channel
    assert r.noise == paper.noise
    assert r.controllers == paper.controllers
    assert r.name == "chained-mass"


def test_kuroshio_defaults_are_6_3(tmp_path):
    r = load_text(tmp_path, '[dataset]\nsource = "kuroshio-front"\n')
    assert (r.identification.future, r.identification.past) == (6, 3)
    assert r.dataset.members == 50


# --------------------------------------------------------------------------------------------
# Validation: one clear RecipeError per fault, naming the key, where, and the fix
# --------------------------------------------------------------------------------------------


def test_unknown_top_level_key_says_where_and_did_you_mean(tmp_path):
    msg = fault(tmp_path, 'controlers = ["loners"]\n' + MINIMAL)
    assert msg.startswith(str(tmp_path / "recipe.toml") + ": ")
    assert "unknown key 'controlers' at the top level (did you mean 'controllers'?)" in msg
    assert "allowed keys:" in msg


def test_unknown_section_key_says_which_section(tmp_path):
    msg = fault(tmp_path, MINIMAL + "[channel]\nalpah = 0.5\n")
    assert "unknown key 'alpah' in [channel] (did you mean 'alpha'?)" in msg
    assert "allowed keys: alpha, beta, lossy, burst_length" in msg


def test_unknown_key_inside_r_phi_grid(tmp_path):
    msg = fault(tmp_path, MINIMAL + "[noise]\nr_phi = {min = 0.1, max = 10.0, n = 5, incude = [0.82]}\n")
    assert "unknown key 'incude' in [noise.r_phi] (did you mean 'include'?)" in msg


def test_alpha_outside_unit_interval(tmp_path):
    msg = fault(
        tmp_path, MINIMAL + "[channel]\nalpha = [0.7, 0.8, 1.2, 0.9, 0.7, 0.8, 0.6, 0.9]\n"
    )
    assert "'alpha' in [channel]: site 2 has 1.2, outside [0, 1]" in msg


def test_beta_negative(tmp_path):
    msg = fault(tmp_path, MINIMAL + "[channel]\nbeta = -0.1\n")
    assert "'beta' in [channel]: site 0 has -0.1, outside [0, 1]" in msg


def test_vector_length_not_n(tmp_path):
    msg = fault(tmp_path, MINIMAL + "[channel]\nbeta = [0.6, 0.9, 0.7, 0.6, 0.8, 0.9, 0.7]\n")
    assert (
        "'beta' in [channel] has 7 values but n_sites = 8; give one probability per site" in msg
    )


def test_scalar_probability_broadcasts(tmp_path):
    r = load_text(tmp_path, MINIMAL + "[channel]\nalpha = 0.5\n")
    assert r.channel.alpha == (0.5,) * 8


def test_overlapping_splits(tmp_path):
    msg = fault(tmp_path, MINIMAL + "[split]\nidentification = [0, 1, 2]\nsimulation = [2, 3]\n")
    assert "[split] identification and simulation share members [2]" in msg
    assert "never be used for identification" in msg


def test_more_instances_than_members(tmp_path):
    msg = fault(
        tmp_path,
        MINIMAL.replace('"chained-mass"', '"chained-mass"\nmembers = 30')
        + "[split]\nidentification = 25\nsimulation = 10\n",
    )
    assert (
        "[split] needs 35 members (identification 25 + simulation 10, highest position 34) "
        "but [dataset] members = 30" in msg
    )


def test_unknown_controller_with_suggestion(tmp_path):
    msg = fault(tmp_path, 'controllers = ["loners", "lowerbound"]\n' + MINIMAL)
    assert "top-level 'controllers': unknown controller 'lowerbound' (did you mean 'lower-bound'?)" in msg
    assert "choose from non-reacting, loners, naive, all-or-none, lower-bound, exact, mixed-loss" in msg


def test_exact_needs_chained_mass(tmp_path):
    msg = fault(tmp_path, 'controllers = ["exact"]\n[dataset]\nsource = "double-gyre"\n')
    assert "'exact' needs the true system and noise, which only chained-mass has" in msg


def test_key_in_the_wrong_section_is_unknown_there(tmp_path):
    msg = fault(tmp_path, '[dataset]\nsource = "chained-mass"\ncontrollers = ["loners"]\n')
    assert (
        "unknown key 'controllers' in [dataset] (a top-level key: TOML puts every key after "
        "[dataset] into it, so write 'controllers' before the first [section])" in msg
    )
    msg = fault(tmp_path, MINIMAL + "r_q = 0.1\n")
    assert "unknown key 'r_q' in [dataset] (it belongs in [noise])" in msg


def test_duplicate_controller(tmp_path):
    msg = fault(tmp_path, 'controllers = ["loners", "loners"]\n' + MINIMAL)
    assert "top-level 'controllers' lists 'loners' twice" in msg


def test_unknown_dataset_name(tmp_path):
    msg = fault(tmp_path, '[dataset]\nsource = "double_gyre"\n')
    assert "unknown dataset 'double_gyre' (did you mean 'double-gyre'?)" in msg


def test_missing_dataset_file(tmp_path):
    msg = fault(tmp_path, '[dataset]\nsource = "data/ocean.nc"\n')
    assert f"ensemble file {str(tmp_path / 'data' / 'ocean.nc')!r} does not exist" in msg


def test_missing_source(tmp_path):
    msg = fault(tmp_path, "seed = 1\n")
    assert "'source' in [dataset] is required" in msg


def test_chained_mass_has_eight_sites(tmp_path):
    msg = fault(tmp_path, "n_sites = 6\n" + MINIMAL)
    assert "the chained mass (§5.1) has exactly 8 masses; use n_sites = 8" in msg


def test_burst_length_only_for_ge(tmp_path):
    msg = fault(tmp_path, MINIMAL + "[channel]\nburst_length = 3.0\n")
    assert "'burst_length' in [channel] is used only by the Gilbert–Elliott channel" in msg
    r = load_text(tmp_path, MINIMAL + '[channel]\nlossy = "GE"\nburst_length = 3.0\n')
    assert r.channel.lossy == "GE" and r.channel.burst_length == 3.0


def test_unknown_lossy_channel(tmp_path):
    msg = fault(tmp_path, MINIMAL + '[channel]\nlossy = "Il"\n')
    assert "'lossy' in [channel]: unknown value 'Il' (did you mean 'IL'?); choose one of IL, TL, GE" in msg


def test_order_too_high_for_horizons(tmp_path):
    msg = fault(tmp_path, MINIMAL + "[identification]\norder = 30\nfuture = 4\npast = 4\n")
    assert "'order' in [identification] = 30 exceeds N·min(future − 1, past) = 8·3 = 24" in msg


def test_wrong_types(tmp_path):
    msg = fault(tmp_path, MINIMAL + '[noise]\nr_q = "small"\n')
    assert "'r_q' in [noise] must be a finite number, got 'small'" in msg
    msg = fault(tmp_path, "seed = 1.5\n" + MINIMAL)
    assert "top-level 'seed' must be an integer, got 1.5" in msg
    msg = fault(tmp_path, "record_field = 1\n" + MINIMAL)
    assert "top-level 'record_field' must be true or false, got 1" in msg


def test_bad_r_phi(tmp_path):
    msg = fault(tmp_path, MINIMAL + "[noise]\nr_phi = [0.1, -1.0]\n")
    assert "noise levels Rφ/mean(|G|)² must be > 0" in msg
    msg = fault(tmp_path, MINIMAL + "[noise]\nr_phi = {min = 1.0, max = 0.1, n = 5}\n")
    assert "a log grid needs 0 < min < max and n ≥ 2, got min=1.0, max=0.1, n=5" in msg


def test_projector_does_not_apply_to_chained_mass(tmp_path):
    msg = fault(tmp_path, MINIMAL + "[projector]\nku = 0.5\n")
    assert "[projector] does not apply to chained-mass" in msg


def test_missing_rays_file(tmp_path):
    msg = fault(tmp_path, '[dataset]\nsource = "double-gyre"\n[projector]\nrays = "rays.toml"\n')
    assert "'rays' in [projector]: file" in msg and "does not exist" in msg


def test_not_toml(tmp_path):
    msg = fault(tmp_path, "[dataset\nsource = 1\n")
    assert "not valid TOML" in msg


def test_no_such_recipe():
    with pytest.raises(RecipeError) as info:
        R.load_recipe("chained-mas")
    assert "no such recipe file and no built-in recipe of that name" in str(info.value)
    assert "(did you mean the built-in recipe 'chained-mass'?)" in str(info.value)


def test_several_faults_are_all_listed_one_per_line(tmp_path):
    with pytest.raises(RecipeError) as info:
        load_text(tmp_path, "sed = 3\n" + MINIMAL + "[channel]\nalpha = 2.0\n")
    msg = str(info.value)
    lines = msg.splitlines()
    assert lines[0].endswith(": 9 problems:")  # the unknown key + one per site of alpha
    assert len(lines) == 10
    assert info.value.faults[0].startswith("unknown key 'sed' at the top level (did you mean 'seed'?)")


def test_validation_happens_before_anything_runs(tmp_path, monkeypatch):
    """A bad recipe never imports the heavy modules (nothing is built or run)."""
    import sys

    for mod in ("recorders.scenarios", "recorders.mission", "recorders.ensembles"):
        monkeypatch.delitem(sys.modules, mod, raising=False)
    with pytest.raises(RecipeError):
        load_text(tmp_path, MINIMAL + "[channel]\nalpha = 2.0\n")
    assert "recorders.mission" not in sys.modules
    assert "recorders.scenarios" not in sys.modules


def test_relative_paths_resolve_against_the_recipe_folder(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "ens.nc").write_bytes(b"")
    (tmp_path / "sub" / "rays.toml").write_text("")
    r = R.load_recipe(write(tmp_path / "sub", '[dataset]\nsource = "ens.nc"\nvariable = "temp"\n'
                            'depth = 50.0\n[projector]\nrays = "rays.toml"\n'))
    assert r.dataset.source == str((tmp_path / "sub" / "ens.nc").resolve())
    assert r.projector.rays == str((tmp_path / "sub" / "rays.toml").resolve())
    assert r.dataset.kind == "file" and r.dataset.variable == "temp" and r.dataset.depth == 50.0
    assert r.name == "ens"
    assert "exact" not in r.controllers


# --------------------------------------------------------------------------------------------
# Noise grid, expansion, seeds
# --------------------------------------------------------------------------------------------


def test_log_grid_is_log_spaced_and_includes_extras():
    g = R.log_grid(0.01, 100.0, 9, include=[0.82])
    assert len(g) == 10 and 0.82 in g and g[0] == 0.01 and g[-1] == 100.0
    base = np.array([v for v in g if v != 0.82])
    ratios = base[1:] / base[:-1]
    # 9 points over four decades: ratio 10^(4/8) = √10, to the 6 digits values are rounded to
    np.testing.assert_allclose(ratios, math.sqrt(10.0), rtol=1e-5)


def test_expand_counts_and_names(tmp_path):
    r = load_text(
        tmp_path,
        'controllers = ["loners", "naive", "lower-bound"]\n' + MINIMAL
        + "[split]\nidentification = 25\nsimulation = 4\n[noise]\nr_phi = [0.1, 0.82]\n",
    )
    tasks = R.expand(r)
    assert len(tasks) == 2 * 3 * 4
    names = [t.filename for t in tasks]
    assert len(set(names)) == len(names)
    assert "chained-mass/lower-bound/rphi-0.82/instance-025.mcap" in names
    assert {t.instance for t in tasks} == {25, 26, 27, 28}
    chans = {t.controller: t.channel for t in tasks}
    assert chans == {"loners": "NC", "naive": "IL", "lower-bound": "PC"}


def test_lossy_channel_applies_to_lossy_controllers(tmp_path):
    r = load_text(tmp_path, MINIMAL + '[channel]\nlossy = "TL"\n')
    chans = {t.controller: t.channel for t in R.expand(r)}
    assert chans["naive"] == chans["all-or-none"] == chans["mixed-loss"] == "TL"
    assert chans["lower-bound"] == chans["exact"] == "PC"
    assert chans["loners"] == chans["non-reacting"] == "NC"


def test_seeds_depend_on_task_identity_not_order(tmp_path):
    r = load_text(tmp_path, MINIMAL + "[split]\nsimulation = 3\n[noise]\nr_phi = [0.1, 1.0]\n")
    tasks = R.expand(r)
    # same set of tasks in another order (controllers reversed) -> same seed per task
    rev = R.expand(replace(r, controllers=tuple(reversed(r.controllers))))
    assert {t.filename: t.seed for t in tasks} == {t.filename: t.seed for t in rev}
    # common random numbers: one seed per instance, shared by controllers and noise levels
    by_instance: dict[int, set[int]] = {}
    for t in tasks:
        by_instance.setdefault(t.instance, set()).add(t.seed)
    assert all(len(s) == 1 for s in by_instance.values())
    assert len({s.pop() for s in by_instance.values()}) == 3
    # without them every mission has its own seed
    own = R.expand(replace(r, common_random_numbers=False))
    assert len({t.seed for t in own}) == len(own)
    # another recipe seed, other seeds
    other = R.expand(replace(r, seed=r.seed + 1))
    assert not {t.seed for t in tasks} & {t.seed for t in other}


def test_task_filename_format():
    # the noise level is written exactly: 4 significant digits when they are exact, else all
    t = R.MissionTask("double-gyre", 7, "all-or-none", "IL", 0.0316228, 1)
    assert t.filename == "double-gyre/all-or-none/rphi-0.0316228/instance-007.mcap"
    assert R.MissionTask("chained-mass", 25, "loners", "NC", 0.82, 1).filename == (
        "chained-mass/loners/rphi-0.82/instance-025.mcap")


# --------------------------------------------------------------------------------------------
# Command-line overrides
# --------------------------------------------------------------------------------------------


def test_overrides():
    r = R.load_recipe("chained-mass")
    o = R.apply_overrides(r, instances=2, controllers=["loners", "lower-bound"], r_phi=[0.82],
                          seed=7)
    assert o.split.simulation == r.split.simulation[:2]
    assert o.split.identification == r.split.identification
    assert o.controllers == ("loners", "lower-bound")
    assert o.noise.r_phi_scaled == (0.82,)
    assert o.seed == 7
    assert len(R.expand(o)) == 2 * 2 * 1
    assert R.apply_overrides(r) == r


def test_override_errors():
    r = R.load_recipe("double-gyre")
    with pytest.raises(RecipeError) as info:
        R.apply_overrides(r, instances=26)
    assert "--instances 26 exceeds the recipe's 25 simulation instances" in str(info.value)
    with pytest.raises(RecipeError) as info:
        R.apply_overrides(r, controllers=["exact"])
    assert "--controllers: 'exact' needs the true system" in str(info.value)
    with pytest.raises(RecipeError) as info:
        R.apply_overrides(r, controllers=["naïve"])
    assert "--controllers: unknown controller 'naïve' (did you mean 'naive'?)" in str(info.value)
    with pytest.raises(RecipeError) as info:
        R.apply_overrides(r, seed=-1)
    assert "--seed must be a non-negative integer, got -1" in str(info.value)


def test_parse_command_line_lists():
    assert R.parse_name_list("loners, naive", option="--controllers") == ["loners", "naive"]
    assert R.parse_float_list("0.1,0.82", option="--r-phi") == [0.1, 0.82]
    with pytest.raises(RecipeError, match=r"--r-phi: 'abc' is not a number"):
        R.parse_float_list("0.1,abc", option="--r-phi")
    with pytest.raises(RecipeError, match=r"--r-phi: '-1' must be a positive number"):
        R.parse_float_list("-1", option="--r-phi")
    with pytest.raises(RecipeError, match="give a comma-separated list"):
        R.parse_name_list(" , ", option="--controllers")


def test_to_dict_is_plain_json():
    import json

    r = R.load_recipe("kuroshio-front")
    d = json.loads(json.dumps(r.to_dict()))
    assert d["identification"]["future"] == 6
    assert d["channel"]["alpha"] == list(R.PAPER_ALPHA)


def test_controller_channels_agree_with_the_controllers_pairing():
    """§6.1: the channel each controller is simulated under, as the control module pairs them."""
    from recorders.controllers import PAPER_PAIRING

    assert set(PAPER_PAIRING) == set(R.CONTROLLERS)
    for name, (_designed_for, simulated) in PAPER_PAIRING.items():
        mine = R.CONTROLLER_CHANNEL[name]
        assert mine == simulated or (mine == "lossy" and simulated == "IL"), name


def test_projector_algorithm_options(tmp_path):
    base = '[dataset]\nsource = "double-gyre"\n[projector]\n'
    r = load_text(tmp_path, base + "window = 6\nn_levels = 3\noutlier_z = inf\nexcursion_z = 30\n")
    assert (r.projector.window, r.projector.n_levels) == (6, 3)
    assert r.projector.outlier_z == math.inf and r.projector.excursion_z == 30.0
    msg = fault(tmp_path, base + "n_levels = 4\n")
    assert "'n_levels' in [projector] must be odd" in msg
    msg = fault(tmp_path, base + "outlier_z = -1\n")
    assert "'outlier_z' in [projector] must be a positive number (inf disables the outlier test)" in msg


def test_vehicle_speed_limit_reaches_the_design_and_is_validated(tmp_path):
    r = load_text(tmp_path, MINIMAL + "[vehicles]\nu_max = 2.5\n")
    assert r.vehicle_u_max == 2.5
    assert load_text(tmp_path, MINIMAL).vehicle_u_max is None
    assert "u_max" in fault(tmp_path, MINIMAL + "[vehicles]\nu_max = -1\n")
    assert "speed" in fault(tmp_path, MINIMAL + "[vehicles]\nspeed = 1\n")
    # the field recipes cap the vehicles at two grid cells per step (km)
    assert R.load_recipe("double-gyre").vehicle_u_max == pytest.approx(2 * 1000 / 64)
    assert R.load_recipe("kuroshio-front").vehicle_u_max == pytest.approx(2 * 4.5)


def test_a_folder_named_like_a_built_in_recipe_does_not_hide_it(tmp_path, monkeypatch):
    """`pursuit-replay demo --out demo` then `pursuit-replay demo` again: ./demo is a folder of
    logs, not a recipe file; a file of that name is still the user's recipe."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo").mkdir()
    assert R.load_recipe("demo").origin == "builtin:demo"
    (tmp_path / "chained-mass").write_text('name = "mine"\n[dataset]\nsource = "chained-mass"\n')
    assert R.load_recipe("chained-mass").origin == "chained-mass"
