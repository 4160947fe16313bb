import numpy as np
import pytest

from avatarbench.benchmarks.denormals import flush_denormals
from avatarbench.geometry import Mesh

flush_denormals()  # as the CLI and the runner do, before torch starts its threads


@pytest.fixture
def random_mesh() -> Mesh:
    """A small irregular closed mesh: a jittered icosphere (so faces are not congruent)."""
    from avatarbench.geometry import icosphere

    s = icosphere(1.0, 1)
    rng = np.random.default_rng(3)
    return s.with_vertices(s.vertices * rng.uniform(0.8, 1.2, (s.n_vertices, 1)), name="jittered")
