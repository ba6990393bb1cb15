"""Every test starts from random states of its own, seeded from its name: the draws of a test
that does not seed them itself do not depend on which tests ran before it (pytest-xdist
distributes the files over workers in no fixed order)."""

import random
import zlib

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def _random_states_seeded_by_test_name(request):
    seed = zlib.crc32(request.node.nodeid.encode())
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    yield


# The files that take longest go first: pytest-xdist's --dist loadfile hands files to the
# workers in collection order, so a long file collected last would run alone at the end. The
# order only balances the workers; a file missing from the list runs after these, in its usual
# order. The list is the per-file sums of `pytest --junitxml`'s test times, longest first.
LONGEST_FIRST = (
    "test_reliability.py",
    "test_lockstep.py",
    "test_config_catalogue.py",
    "test_train.py",
    "test_ddpg.py",
    "test_sweep.py",
    "test_contextual.py",
    "test_gym.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: keeps the rest
