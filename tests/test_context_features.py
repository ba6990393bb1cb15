"""tetherball's context bases (``task.context_features``, rwdr.envs.context_features): shapes,
the standardisation of each block, the batched env's observations and the imitation start."""

import numpy as np
import pytest
import torch

from rwdr.envs.context_features import CONTEXT_FEATURES, RBF_CENTRES, ContextBasis
from rwdr.reducers import Identity, Standardized
from tests.support.tetherball_start import imitation_start


def start_like(n: int, seed: int) -> np.ndarray:
    """[n, 20] contexts of very different scales and offsets, one column constant."""
    rng = np.random.default_rng(seed)
    scales = np.geomspace(1e-2, 50.0, 20)
    sample = rng.normal(size=(n, 20)) * scales + np.linspace(-3.0, 2.0, 20)
    sample[:, 7] = 0.5  # no spread (scale 1)
    return sample


@pytest.mark.parametrize(
    ("kind", "dim", "block"),
    [("linear", 20, None), ("quadratic", 230, "quadratic"), ("rbf", 20 + RBF_CENTRES, "rbf")],
)
def test_basis_shapes_and_blocks(kind, dim, block):
    basis = ContextBasis.from_sample(kind, start_like(500, 0))
    contexts = start_like(7, 1)
    features = basis(contexts)
    assert basis.dim == dim and features.shape == (7, dim)
    assert np.array_equal(features[:, basis.blocks["linear"]], contexts)  # the context itself
    if block is not None:
        assert basis.blocks[block] == slice(20, dim)


@pytest.mark.parametrize("kind", ["quadratic", "rbf"])
def test_nonlinear_blocks_do_not_depend_on_the_contexts_units(kind):
    """Each nonlinear block is built from the standardised context: rescaling and shifting the
    contexts (other units) leaves it unchanged."""
    sample, contexts = start_like(500, 2), start_like(9, 3)
    units = np.geomspace(0.1, 10.0, 20)
    offset = np.linspace(-10.0, 10.0, 20)
    plain = ContextBasis.from_sample(kind, sample)
    other = ContextBasis.from_sample(kind, sample * units + offset)
    extra = slice(20, plain.dim)
    np.testing.assert_allclose(
        other(contexts * units + offset)[:, extra], plain(contexts)[:, extra], atol=1e-8
    )


def test_quadratic_block_is_made_of_standardised_products():
    """On its own sample the squares have mean 1 (mean 0 for the constant column: its z is 0)
    and each product's mean is the correlation; the trainer's task.standardize then puts every
    column of every block at mean 0, std 1."""
    sample = start_like(2000, 4)
    basis = ContextBasis.from_sample("quadratic", sample)
    features = basis(sample)
    i, j = np.triu_indices(20)
    squares = features[:, 20:][:, i == j]
    expected = np.ones(20)
    expected[7] = 0.0
    np.testing.assert_allclose(squares.mean(0), expected, atol=1e-9)
    standardized = Standardized.from_sample(Identity(), torch.as_tensor(features))
    z = standardized(torch.as_tensor(features)).double()
    for name, block in basis.blocks.items():
        spread = z[:, block].std(0, correction=0)
        moving = spread > 0.5  # the constant column and its products stay at 0
        assert torch.allclose(z[:, block].mean(0), torch.zeros(1).double(), atol=1e-4), name
        assert torch.allclose(spread[moving], torch.ones(1).double(), atol=1e-4), name


def test_unknown_basis_raises():
    with pytest.raises(ValueError, match="context features must be one of"):
        ContextBasis.from_sample("cubic", start_like(10, 0))
    assert CONTEXT_FEATURES == ("linear", "quadratic", "rbf")


def test_batched_env_observes_the_basis():
    from rwdr.envs.tetherball.batched import TetherballBatchEnv

    basis = ContextBasis.from_sample("quadratic", start_like(200, 5)[:, :20])
    env = TetherballBatchEnv(3, seed=0, nthread=1, features=basis)
    plain = TetherballBatchEnv(3, seed=0, nthread=1)
    td, reference = env.reset(), plain.reset()
    assert td["observation"].shape == (3, 230)
    assert env.observation_spec["observation"].shape == (3, 230)
    expected = basis(plain._contexts)
    assert torch.equal(td["observation"], torch.as_tensor(expected, dtype=torch.float32))
    assert torch.equal(td["observation"][:, :20], reference["observation"])


def _start_return_rate(kind: str, turns: int = 200) -> float:
    """The imitation start's noise-free return rate on ``turns`` fixed turns (seed 0)."""
    return imitation_start(turns, f"task.context_features={kind}")[1]


@pytest.mark.slow
def test_imitation_start_of_a_richer_basis_returns_as_the_linear_one():
    """~65 s here (three starts, 200 turns each). Fitted on all 230 quadratic columns, the
    20 demonstrations' start returned 0.45 of these turns against the linear start's 0.89; read
    from the linear block only it returns as the linear start does."""
    linear = _start_return_rate("linear")
    for kind in ("quadratic", "rbf"):
        assert abs(_start_return_rate(kind) - linear) <= 0.05, kind
