"""The tiny synthetic-cape dataset the adapter tests share: generated once per test session (a
few seconds: few frames, the static clothing layer; `avatarbench.testing.TINY_DATASET`)."""
import pytest


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory):
    """The folder holding the tiny dataset (`check_method` reuses it through ``data_dir``)."""
    return tmp_path_factory.mktemp("method-tiny-data")


@pytest.fixture(scope="session")
def tiny(data_dir):
    from avatarbench.datasets.synthetic import SyntheticCape, synthesize
    from avatarbench.testing import TINY_DATASET

    return SyntheticCape(synthesize("smoke", seed=0, data_dir=data_dir, overrides=TINY_DATASET, progress=False))


@pytest.fixture(scope="session")
def body():
    """Anny on its 1,229-vertex light topology, the body model of the registration tests."""
    from avatarbench.datasets.anny_body import LIGHT_TOPOLOGY, AnnyBody

    return AnnyBody(LIGHT_TOPOLOGY)
