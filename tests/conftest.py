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
