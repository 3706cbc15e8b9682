"""Strain bases: sizes (Table II), the functions themselves, spans, custom files."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial import chebyshev, legendre

from softshape_jax import BR2, Arm, InputError, basis, load_basis, reconstruct, save_basis
from softshape_jax.model import dictionary_functions, dictionary_weights, trainable_basis
from softshape_jax.reconstruction import lift_matrix, strain_prior_factor

ARM = Arm(length_mm=287.0, radius_mm=12.0, strains=("twist", "bend_y"))
S = jnp.linspace(0.0, 287.0, 57)


TABLE_II_AND_MORE = [("pwc1", 2), ("pwc2", 4), ("poly1", 4), ("poly2", 6), ("poly3", 8),
                     ("cheb2", 6), ("fourier1", 6), ("lin3", 6)]


@pytest.mark.parametrize(("name", "count"), TABLE_II_AND_MORE)
def test_parameter_counts_match_table_ii(name, count):
    assert basis(name, ARM).num_coefficients == count


def test_all_three_strains_triple_the_count_per_function():
    assert basis("pwc2", Arm(287.0, 12.0, ("twist", "bend_y", "bend_z"))).num_coefficients == 6


def test_phi_places_functions_in_the_active_rows_function_major():
    b = basis("pwc2", ARM)
    phi = np.asarray(b.matrix(jnp.array([10.0, 200.0])))
    assert phi.shape == (2, 3, 4)
    # Near the base only segment 1 is on; twist is row 0, bend_y row 1, bend_z row 2 stays zero.
    np.testing.assert_array_equal(phi[0], [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]])
    np.testing.assert_array_equal(phi[1], [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
    kappa = np.asarray(b.strain(jnp.array([10.0, 200.0]), jnp.array([1.0, 2.0, 3.0, 4.0])))
    np.testing.assert_array_equal(kappa, [[1, 2, 0], [3, 4, 0]])


def test_pwc_segments_are_half_open_and_the_tip_belongs_to_the_last():
    phi = np.asarray(basis("pwc3", ARM).functions(jnp.array([0.0, 287.0 / 3, 2 * 287.0 / 3, 287.0])))
    np.testing.assert_array_equal(np.argmax(phi, axis=1), [0, 1, 2, 2])
    np.testing.assert_array_equal(phi.sum(axis=1), 1.0)


def test_polynomial_families_match_numpy_reference_polynomials():
    x = 2.0 * np.asarray(S) / 287.0 - 1.0
    legendre_values = np.asarray(basis("poly3", ARM).functions(S))
    chebyshev_values = np.asarray(basis("cheb3", ARM).functions(S))
    for k in range(4):
        unit = np.eye(4)[k]
        np.testing.assert_allclose(legendre_values[:, k], legendre.legval(x, unit), atol=1e-13)
        np.testing.assert_allclose(chebyshev_values[:, k], chebyshev.chebval(x, unit), atol=1e-13)


def test_legendre_poly_spans_the_papers_monomials():
    # Every monomial s^k, k <= 3, is an exact combination of the poly3 functions (same span as Table II).
    phi = np.asarray(basis("poly3", ARM).functions(S))
    for k in range(4):
        target = (np.asarray(S) / 287.0) ** k
        coef, *_ = np.linalg.lstsq(phi, target, rcond=None)
        np.testing.assert_allclose(phi @ coef, target, atol=1e-12)
    assert np.linalg.cond(phi) < 10.0  # monomials in mm would be ~1e10


def test_lin_hats_are_a_partition_of_unity_and_interpolate_nodes():
    b = basis("lin4", ARM)
    phi = np.asarray(b.functions(S))
    np.testing.assert_allclose(phi.sum(axis=1), 1.0, atol=1e-14)
    nodes = jnp.linspace(0.0, 287.0, 4)
    np.testing.assert_allclose(np.asarray(b.functions(nodes)), np.eye(4), atol=1e-14)
    assert b.knots_mm == pytest.approx([287.0 / 3, 2 * 287.0 / 3])


def test_fourier_functions():
    phi = np.asarray(basis("fourier2", ARM).functions(S))
    w = 2 * np.pi * np.asarray(S) / 287.0
    np.testing.assert_allclose(phi, np.stack([np.ones_like(w), np.cos(w), np.cos(2 * w), np.sin(w),
                                              np.sin(2 * w)], 1), atol=1e-13)


@pytest.mark.parametrize("bad", ["pwc", "pwc0", "lin1", "spline3", "poly-1", "fourier0"])
def test_unknown_or_invalid_names_are_refused(bad):
    with pytest.raises(InputError, match="basis"):
        basis(bad, ARM)


def test_custom_basis_round_trip_reproduces_the_sampled_basis(tmp_path):
    path = tmp_path / "learned.json"
    save_basis(path, basis("poly2", ARM), name="learned")
    custom = basis(str(path), ARM)
    assert custom.name == "learned" and custom.num_coefficients == 6
    a = jnp.array([0.01, -0.02, 0.003, 0.004, -0.001, 0.002])
    s_nodes = jnp.asarray(json.loads(path.read_text())["s_mm"])
    np.testing.assert_allclose(np.asarray(custom.strain(s_nodes, a)),
                               np.asarray(basis("poly2", ARM).strain(s_nodes, a)), atol=1e-15)
    # Linear between samples, so halfway between two samples it is their mean.
    mid = 0.5 * (s_nodes[3] + s_nodes[4])
    np.testing.assert_allclose(np.asarray(custom.strain(mid, a)),
                               0.5 * np.asarray(custom.strain(s_nodes[3], a) + custom.strain(s_nodes[4], a)))
    # Its samples are traced: a jitted strain sees new sample values without recompiling.
    traces = []

    @jax.jit
    def strain(b, s):
        traces.append(1)
        return b.strain(s, a)

    strain(custom, S)
    strain(jax.tree_util.tree_map(lambda x: 2.0 * x, custom), S)
    assert len(traces) == 1


def _custom_doc(**changes):
    doc = {"format": "softshape-basis/1", "name": "x", "length_mm": 287.0, "strains": ["twist", "bend_y"],
           "s_mm": [0.0, 100.0, 287.0], "functions": [[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]]}
    doc.update(changes)
    return doc


@pytest.mark.parametrize(("changes", "key"), [
    ({"format": "other"}, "format"),
    ({"strains": ["twist"]}, "strains"),
    ({"length_mm": 250.0}, "length_mm"),
    ({"s_mm": [0.0, 300.0, 287.0]}, "s_mm"),
    ({"functions": [[[1.0, 0.0], [1.0, 0.0]]]}, "functions"),
])
def test_malformed_custom_basis_files_are_refused(tmp_path, changes, key):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_custom_doc(**changes)))
    with pytest.raises(InputError, match=key) as info:
        load_basis(path, ARM)
    assert "bad.json" in str(info.value)


def test_non_finite_values_in_custom_basis_are_refused(tmp_path):
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(_custom_doc()).replace("[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]",
                                                      "[1.0, 0.0], [NaN, 0.0], [1.0, 0.0]"))
    with pytest.raises(InputError, match="non-finite"):
        load_basis(path, ARM)


# --- the trainable basis ------------------------------------------------------------------------------------------


def _demo():
    from softshape_jax import load_dataset
    from softshape_jax.io import demo_folder

    return load_dataset(demo_folder())


def test_cubic_b_spline_dictionary_is_a_partition_of_unity_and_holds_the_quadratics():
    s = jnp.linspace(0.0, BR2.length_mm, 1001)
    atoms = np.asarray(dictionary_functions("bspline3", 12, BR2.length_mm, s))
    np.testing.assert_allclose(atoms.sum(axis=1), 1.0, atol=1e-14)
    assert atoms.min() >= 0.0
    poly2 = basis("poly2", BR2)
    fitted = trainable_basis(BR2, dictionary_weights(poly2, 12))
    np.testing.assert_allclose(np.asarray(fitted.matrix(s)), np.asarray(poly2.matrix(s)), atol=1e-12)
    pwc2 = basis("pwc2", BR2)  # not in the span: the fit is only close
    approximate = trainable_basis(BR2, dictionary_weights(pwc2, 12))
    assert np.max(np.abs(np.asarray(approximate.matrix(s) - pwc2.matrix(s)))) > 0.1


def test_trainable_hat_basis_reconstructs_like_the_custom_basis_of_its_samples(tmp_path):
    """Hats on D equally spaced nodes are exactly the linear interpolation of their node values."""

    dataset = _demo()
    arm = dataset.arm
    nodes = np.linspace(0.0, arm.length_mm, 9)
    rng = np.random.default_rng(4)
    functions = np.stack([np.stack([1.0 + 0.3 * rng.normal(size=9), 0.2 * rng.normal(size=9)], -1),
                          np.stack([0.2 * rng.normal(size=9), 1.0 + 0.3 * rng.normal(size=9)], -1),
                          np.stack([np.zeros(9), nodes / arm.length_mm], -1)])  # (3, S, C)
    path = tmp_path / "custom.json"
    path.write_text(json.dumps({"format": "softshape-basis/1", "name": "custom", "length_mm": arm.length_mm,
                                "strains": list(arm.strains), "s_mm": nodes.tolist(),
                                "functions": functions.tolist()}))
    custom = load_basis(path, arm)
    trainable = trainable_basis(arm, np.transpose(functions, (0, 2, 1)), kind="hat")
    s = jnp.linspace(0.0, arm.length_mm, 777)
    np.testing.assert_allclose(np.asarray(trainable.matrix(s)), np.asarray(custom.matrix(s)), atol=1e-15)
    ours, theirs = reconstruct(dataset, trainable), reconstruct(dataset, custom)
    np.testing.assert_allclose(np.asarray(ours.cost), np.asarray(theirs.cost), rtol=1e-9)
    # The two bases agree to 1e-15, so their seeds do too; the solver stops within its tolerances of the minimum,
    # and along a flat direction two such stops differ by more (measured: 2e-8 relative on one frame of 16).
    np.testing.assert_allclose(np.asarray(ours.coefficients), np.asarray(theirs.coefficients), rtol=1e-7,
                               atol=1e-12)


def test_trainable_basis_file_round_trip_keeps_its_dictionary(tmp_path):
    weights = np.asarray(dictionary_weights(basis("poly1", BR2), 10))
    weights = weights + 1e-3 * np.random.default_rng(2).normal(size=weights.shape)
    original = trainable_basis(BR2, weights, name="learned")
    save_basis(tmp_path / "learned.json", original)
    document = json.loads((tmp_path / "learned.json").read_text())
    assert document["dictionary"]["kind"] == "bspline3" and document["dictionary"]["size"] == 10
    loaded = load_basis(tmp_path / "learned.json", BR2)
    assert loaded.family == "dictionary" and loaded.name == "learned" and loaded.knots_mm == original.knots_mm
    np.testing.assert_array_equal(np.asarray(loaded.weights), weights)
    document["dictionary"]["weights"] = document["dictionary"]["weights"][:1]
    document["dictionary"]["size"] = 3
    (tmp_path / "bad.json").write_text(json.dumps(document))
    with pytest.raises(InputError, match="dictionary.weights"):
        load_basis(tmp_path / "bad.json", BR2)


def test_lift_and_prior_are_differentiable_in_the_basis_weights():
    """The prior's factor satisfies |R a|^2 = L int |kappa|^2 ds, and its gradient in the weights matches central
    differences (a Cholesky factor, so the repeated eigenvalues of pwc-like Gram matrices do no harm)."""
    weights = jnp.asarray(dictionary_weights(basis("poly1", BR2), 8))
    a = jnp.array([0.01, -0.02, 0.005, 0.003])
    s = np.linspace(0.0, BR2.length_mm, 20001)
    kappa = np.asarray(trainable_basis(BR2, weights).strain(jnp.asarray(s), a))
    quadrature = BR2.length_mm * np.trapezoid(np.sum(kappa**2, axis=1), s)
    factor = strain_prior_factor(trainable_basis(BR2, weights))
    np.testing.assert_allclose(float(jnp.sum((factor @ a) ** 2)), quadrature, rtol=1e-6)

    def prior_cost(w):
        return jnp.sum((strain_prior_factor(trainable_basis(BR2, w)) @ a) ** 2)

    def lift_entry(w):
        return lift_matrix(basis("pwc1", BR2), trainable_basis(BR2, w))[1, 1]

    direction = jnp.asarray(np.random.default_rng(1).normal(size=weights.shape))
    for function in (prior_cost, lift_entry):
        analytic = float(jnp.sum(jax.grad(function)(weights) * direction))
        h = 1e-6
        numeric = float((function(weights + h * direction) - function(weights - h * direction)) / (2 * h))
        assert np.isfinite(analytic) and abs(analytic - numeric) <= 1e-6 * max(abs(numeric), 1e-8)


# --- pwc with knots: segment boundaries in mm -----------------------------------------------------------------


def test_pwc_knots_name_its_segments_and_normalise_the_name():
    b = basis(" pwc: 75.0 , 130", ARM)
    assert (b.family, b.num_functions, b.knots_mm, b.name) == ("pwc", 3, (75.0, 130.0), "pwc:75,130")
    assert b.num_coefficients == 6 and b.piecewise_constant
    assert basis(b.name, ARM).name == b.name  # the normal form reads back as itself
    assert basis("pwc:0.1,12.5", ARM).knots_mm == (0.1, 12.5) and basis("pwc:0.1,12.5", ARM).name == "pwc:0.1,12.5"
    assert basis("pwc:100", ARM).num_functions == 2


@pytest.mark.parametrize("name", ["pwc:130,75", "pwc:75,75", "pwc:0,100", "pwc:-5,100", "pwc:75,287",
                                  "pwc:75,300", "pwc:a,100", "pwc:", "pwc:75,,130", "pwc:nan", "pwc:inf"])
def test_pwc_knots_that_are_not_increasing_numbers_inside_the_arm_are_refused(name):
    with pytest.raises(InputError) as info:
        basis(name, ARM)
    assert info.value.key == "basis"


def test_pwc_knot_functions_switch_at_the_knots_half_open():
    phi = np.asarray(basis("pwc:75,130", ARM).functions(jnp.array([0.0, 74.999, 75.0, 129.999, 130.0, 287.0,
                                                                     -1.0, 300.0])))
    np.testing.assert_array_equal(np.argmax(phi, axis=1), [0, 0, 1, 1, 2, 2, 0, 2])
    np.testing.assert_array_equal(phi.sum(axis=1), 1.0)
    kappa = np.asarray(basis("pwc:75,130", ARM).strain(jnp.array([10.0, 100.0, 200.0]), jnp.arange(1.0, 7.0)))
    np.testing.assert_array_equal(kappa, [[1, 2, 0], [3, 4, 0], [5, 6, 0]])


@pytest.mark.parametrize("segments", [1, 2, 3, 5, 7])
def test_pwc_n_is_pwc_with_equal_knots(segments):
    # pwcN's knots are L j / N; a pwc:... basis at exactly those knots has the same functions, node for node.
    knots = [287.0 * j / segments for j in range(1, segments)]
    s = jnp.asarray(np.union1d(np.linspace(0.0, 287.0, 1001), [0.0, *knots, 287.0]))
    equal = basis(f"pwc{segments}", ARM)
    assert equal.knots_mm == tuple(knots)
    if segments > 1:
        named = basis("pwc:" + ",".join(repr(k) for k in knots), ARM)
        np.testing.assert_array_equal(np.asarray(named.functions(s)), np.asarray(equal.functions(s)))
    # and the nodes L j / N (however they round) start segment j too
    nodes = jnp.asarray([287.0 * j / segments for j in range(segments)] + [287.0])
    np.testing.assert_array_equal(np.argmax(np.asarray(equal.functions(nodes)), axis=1),
                                  [*range(segments), segments - 1])


def test_split_basis_names_keeps_a_pwc_names_knots():
    from softshape_jax.model._bases import split_basis_names

    assert split_basis_names("pwc1, pwc:75,130 ,poly2,,pwc:1.5") == ["pwc1", "pwc:75,130", "poly2", "pwc:1.5"]
    assert split_basis_names("pwc1,pwc2,poly1,poly2,poly3") == ["pwc1", "pwc2", "poly1", "poly2", "poly3"]
