import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from learner.config import PolicySpec
from learner.networks import PolicyNetwork


def test_genotype_round_trip_and_size():
    net = PolicyNetwork(PolicySpec(hidden_sizes=(64, 64)), obs_size=27, action_size=8)
    params = net.init(jax.random.PRNGKey(0))
    flat, _ = ravel_pytree(params)
    # (27*64 + 64) + (64*64 + 64) + (64*8 + 8): the paper's [64, 64] ant policy.
    assert net.genotype_size == flat.size == 27 * 64 + 64 + 64 * 64 + 64 + 64 * 8 + 8
    rebuilt = net.unravel(flat)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(rebuilt)):
        np.testing.assert_array_equal(a, b)


def test_actions_in_bounds_and_gaussian_head_samples():
    obs = jnp.linspace(-3, 3, 11, dtype=jnp.float32)
    det = PolicyNetwork(PolicySpec(), 11, 3)
    a = det.act(det.init(jax.random.PRNGKey(1)), obs)
    assert a.shape == (3,) and bool(jnp.all(jnp.abs(a) <= 1))

    gauss = PolicyNetwork(PolicySpec(head="gaussian"), 11, 3)
    params = gauss.init(jax.random.PRNGKey(1))
    mean_action = gauss.act(params, obs)
    s1 = gauss.act(params, obs, jax.random.PRNGKey(2))
    s2 = gauss.act(params, obs, jax.random.PRNGKey(3))
    assert gauss.genotype_size == det.genotype_size + 64 * 3 + 3  # the log-std layer
    assert not np.allclose(s1, s2) and bool(jnp.all(jnp.abs(s1) <= 1))
    np.testing.assert_array_equal(mean_action, gauss.act(params, obs))


@pytest.mark.parametrize("head", ["deterministic", "gaussian"])
def test_hidden_layers_are_relu_by_default_for_the_policies_of_every_preset(head):
    """QDax's MLP (the paper's implementation) has relu hidden layers; tanh stays an option."""
    from services.common import config as cfg

    assert {cfg.load_preset(p).policy_spec.activation for p in cfg.preset_names()} == {"relu"}
    net = PolicyNetwork(PolicySpec(head=head), 11, 3)
    params = net.init(jax.random.PRNGKey(4))
    obs = np.random.default_rng(0).normal(size=(5, 11))
    layers = params["params"]
    dense = lambda name, x: x @ np.asarray(layers[name]["kernel"], np.float64) + np.asarray(layers[name]["bias"])  # noqa: E731
    h = np.maximum(dense("Dense_1", np.maximum(dense("Dense_0", obs), 0)), 0)
    expected = np.tanh(dense("Dense_2", h))  # the deterministic head, and the Gaussian head's mean action
    np.testing.assert_allclose(net.act(params, jnp.asarray(obs, jnp.float32)), expected, rtol=1e-5, atol=1e-5)
    tanh_net = PolicyNetwork(PolicySpec(head=head, activation="tanh"), 11, 3)
    assert not np.allclose(tanh_net.act(params, jnp.asarray(obs, jnp.float32)), expected, atol=1e-3)


@pytest.mark.parametrize("kwargs, message", [
    ({"activation": "sigmoid"}, "activation must be one of"),
    ({"head": "beta"}, "head must be"),
    ({"hidden_sizes": (64, 0)}, "hidden_sizes must be positive"),
])
def test_policy_spec_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PolicySpec(**kwargs)


@pytest.mark.parametrize("spec", [PolicySpec(), PolicySpec((32, 16), "tanh", "gaussian"), PolicySpec((8,))])
def test_the_genotype_size_by_arithmetic_is_the_networks(spec):
    """`learner.config.genotype_size` (the archive service's, without JAX) counts what Flax builds."""
    from learner.config import genotype_size

    for obs_size, action_size in ((27, 8), (276, 17), (11, 3)):
        assert genotype_size(spec, obs_size, action_size) == PolicyNetwork(spec, obs_size, action_size).genotype_size
