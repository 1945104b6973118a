"""One torch thread for the hull tests: the 2-core machine is shared, and oversubscribed
OpenMP threads slow small tensor work by an order of magnitude under load."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
